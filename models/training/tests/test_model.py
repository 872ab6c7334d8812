"""MotionNet and its ablations construct, run and map x to something shaped like y."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from touchwalker_train.model import MixtureLayer, MotionNet, NormalisedMotionNet, config_for
from touchwalker_train.train import normalisation

VARIANTS = [
    pytest.param(dict(), id="full"),
    pytest.param(dict(transnet=False), id="no-transnet"),
    pytest.param(dict(gru=False), id="no-gru"),
    pytest.param(dict(transnet=False, gru=False), id="neither"),
]


def test_config_reads_the_manifest(dataset):
    config = config_for(dataset.manifest)
    assert config.history == dataset.manifest["k"] + 1 == 6
    assert config.foot_values == 10 and config.root_values == 4
    assert config.pose_size == dataset.segment("input", "c").stop - dataset.segment("input", "c").start
    assert config.output_size == dataset.y.shape[1]
    # The model slices x as f, d, r, c in this order.
    names = [s["name"] for s in dataset.manifest["layout"]["input"]]
    assert names == ["f", "d", "r", "c"]
    assert dataset.segment("output", "r") == slice(0, config.root_output)


@pytest.mark.parametrize("overrides", VARIANTS)
def test_variant_forward_matches_y(dataset, overrides):
    torch.manual_seed(0)
    config = config_for(dataset.manifest, experts=4, expert_hidden=32, **overrides)
    net = MotionNet(config)
    assert (hasattr(net, "transnet")) == config.transnet
    x = torch.from_numpy(dataset.x[:16])
    out = net(x)
    assert out.shape == (16, dataset.y.shape[1])
    assert torch.isfinite(out).all()
    # Rows are independent: one row alone gives the same output as in the batch.
    assert torch.allclose(net(x[3:4]), out[3:4], atol=1e-5)
    # Every parameter takes part.
    out.square().sum().backward()
    unused = [n for n, p in net.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not unused, f"parameters without gradient: {unused}"


def test_normalised_model_denormalises(dataset):
    rows = np.arange(len(dataset.x))
    x_mean, x_std = normalisation(dataset.x, rows)
    y_mean, y_std = normalisation(dataset.y, rows)
    assert (x_std > 0).all() and (y_std > 0).all()
    net = MotionNet(config_for(dataset.manifest, experts=2, expert_hidden=16))
    with torch.no_grad():
        for p in net.layer3.parameters():
            p.zero_()  # the net outputs zeros: the wrapped model outputs y's mean
        model = NormalisedMotionNet(net, x_mean, x_std, y_mean, y_std)
        out = model(torch.from_numpy(dataset.x[:4]))
    assert torch.allclose(out[:, 4:], torch.from_numpy(y_mean)[4:].expand(4, -1), atol=1e-6)


def test_mixture_layer_equals_blending_the_expert_weights():
    torch.manual_seed(1)
    layer = MixtureLayer(experts=3, inputs=5, outputs=4)
    with torch.no_grad():
        layer.bias.normal_()
    x = torch.randn(7, 5)
    gate = torch.softmax(torch.randn(7, 3), dim=-1)
    weights = layer.weight.view(5, 3, 4)  # [in, expert, out]
    blended_w = torch.einsum("be,ieo->bio", gate, weights)
    blended_b = gate @ layer.bias
    expected = torch.einsum("bi,bio->bo", x, blended_w) + blended_b
    assert torch.allclose(layer(x, gate), expected, atol=1e-5)
