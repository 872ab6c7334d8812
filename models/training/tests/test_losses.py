"""The five losses on real dataset rows, modified by hand so the expected values are known."""
from __future__ import annotations

import math

import pytest
import torch

from touchwalker_train.losses import losses, wrap
from touchwalker_train.train import normalisation

SHIFT_M = 0.05


@pytest.fixture(scope="module")
def y_std(dataset):
    import numpy as np

    return torch.from_numpy(normalisation(dataset.y, np.arange(len(dataset.y)))[1])


def rows(dataset, layout, wanted):
    """x, y of the samples where `wanted(feet)` holds (feet: [B, history, 2, 5])."""
    x = torch.from_numpy(dataset.x)
    keep = wanted(layout.feet(x))
    assert keep.sum() >= 5, "the tiny dataset has too few rows of this kind"
    return x[keep].clone(), torch.from_numpy(dataset.y)[keep].clone()


def shifted(layout, y, dx=SHIFT_M, dz=0.0):
    out = y.clone()
    out[:, layout.r_out.start] += dx
    out[:, layout.r_out.start + 1] += dz
    return out


def yawed_root(layout, y, angle):
    """y with the root rotation turned by `angle` about the vertical axis of {t}."""
    out = y.clone()
    c, s = math.cos(angle), math.sin(angle)
    yaw = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    root = out[:, layout.o.start : layout.o.start + 6].reshape(-1, 2, 3)
    out[:, layout.o.start : layout.o.start + 6] = (root @ yaw.T).reshape(-1, 6)
    return out


def planted_left_only(feet):
    """Left foot in contact at t and t+1, right foot in contact at neither."""
    now, nxt = feet[:, -2, :, 4], feet[:, -1, :, 4]
    return (now[:, 0] * nxt[:, 0] == 1) & (now[:, 1] == 0) & (nxt[:, 1] == 0)


def test_identical_outputs_give_zero_rec_and_fk(dataset, layout, fk, y_std):
    x, y = torch.from_numpy(dataset.x[:200]), torch.from_numpy(dataset.y[:200])
    parts = losses(layout, fk, x, y.clone(), y, y_std)
    assert set(parts) == {"rec", "fk", "dir", "ct", "ct_trans"}
    assert parts["rec"].item() == 0.0
    assert parts["fk"].item() == 0.0


def test_rec_and_fk_of_a_shifted_root(dataset, layout, fk, y_std):
    x, y = torch.from_numpy(dataset.x[:200]), torch.from_numpy(dataset.y[:200])
    parts = losses(layout, fk, x, shifted(layout, y), y, y_std)
    expected_rec = (SHIFT_M / y_std[layout.r_out.start]) ** 2 / y.shape[1]
    assert parts["rec"].item() == pytest.approx(expected_rec.item(), rel=1e-3)
    # Every joint moves by the root's 5 cm.
    assert parts["fk"].item() == pytest.approx(SHIFT_M**2, rel=1e-3)
    # A turned root moves the joints too.
    assert losses(layout, fk, x, yawed_root(layout, y, 0.2), y, y_std)["fk"] > 1e-4


def test_ct_is_zero_for_a_foot_that_stays_put_and_positive_when_it_slides(dataset, layout, fk, y_std):
    x, y = rows(dataset, layout, planted_left_only)
    # Move each predicted root so the planted left foot lands exactly where it stood at t.
    now_foot = fk.foot_points(layout.current_positions(x))[:, 0][:, [0, 2]]
    next_foot = fk.foot_points(layout.pose(fk, y))[:, 0][:, [0, 2]]
    still = y.clone()
    still[:, layout.r_out.start : layout.r_out.start + 2] += now_foot - next_foot
    assert losses(layout, fk, x, still, y, y_std)["ct"].item() < 1e-10
    # The captured motion slides a little (contact allows < 0.24 m/s), far less than 5 cm.
    assert losses(layout, fk, x, y, y, y_std)["ct"].item() < (0.24 / 30) ** 2
    sliding = losses(layout, fk, x, shifted(layout, still, 0.0, SHIFT_M), y, y_std)["ct"].item()
    assert sliding == pytest.approx(SHIFT_M**2, rel=1e-3)
    # A foot not in contact may move freely.
    lifted = x.clone()
    f = lifted[:, layout.f].reshape(-1, layout.history, 2, 5)
    f[:, -1, 0] = 0.0
    lifted[:, layout.f] = f.reshape(len(x), -1)
    assert losses(layout, fk, lifted, shifted(layout, still), y, y_std)["ct"].item() == 0.0


@pytest.mark.parametrize("phase", ["landing", "lifting"])
def test_ct_ignores_a_foot_in_contact_on_only_one_of_t_and_t1(dataset, layout, fk, y_std, phase):
    def one_frame_only(feet):
        now, nxt = feet[:, -2, :, 4], feet[:, -1, :, 4]
        first, second = (nxt, now) if phase == "landing" else (now, nxt)
        return (first[:, 0] == 1) & (second[:, 0] == 0) & (now[:, 1] == 0) & (nxt[:, 1] == 0)

    x, y = rows(dataset, layout, one_frame_only)
    assert losses(layout, fk, x, shifted(layout, y, 0.3, 0.3), y, y_std)["ct"].item() == 0.0


def test_ct_trans_is_zero_on_the_stance_position_and_positive_off_it(dataset, layout, fk, y_std):
    x, y = rows(dataset, layout, lambda feet: feet[:, -1, :, 4].sum(-1) >= 1)
    # The true pose's contacting feet are exactly on the input stance positions.
    assert losses(layout, fk, x, y.clone(), y, y_std)["ct_trans"].item() < 1e-10
    missed = losses(layout, fk, x, shifted(layout, y, SHIFT_M * 0.6, SHIFT_M * 0.8), y, y_std)["ct_trans"].item()
    assert missed == pytest.approx(SHIFT_M**2, rel=1e-3)


def test_dir_is_zero_when_the_hips_face_d_and_positive_otherwise(dataset, layout, fk, y_std):
    x, y = torch.from_numpy(dataset.x), torch.from_numpy(dataset.y)
    # In the data, d is the turn the next pose's hips make.
    assert losses(layout, fk, x, y.clone(), y, y_std)["dir"].item() < 1e-8
    # Hips turned 0.3 rad away from d.
    turned = losses(layout, fk, x, yawed_root(layout, y, 0.3), y, y_std)["dir"].item()
    assert turned == pytest.approx(0.09, rel=1e-3)
    # Or d asking for 0.3 rad more than the hips do.
    wanted = torch.atan2(x[:, layout.d.start], x[:, layout.d.start + 1]) - 0.3
    asked = x.clone()
    asked[:, layout.d] = torch.stack([torch.sin(wanted), torch.cos(wanted)], dim=-1)
    assert losses(layout, fk, asked, y.clone(), y, y_std)["dir"].item() == pytest.approx(0.09, rel=1e-3)
    # A root shift does not change the heading.
    assert losses(layout, fk, x, shifted(layout, y), y, y_std)["dir"].item() < 1e-8


def test_wrap_takes_the_short_way_round():
    angles = torch.tensor([0.1, math.pi - 0.1 + 2 * math.pi, -2 * math.pi + 0.2, 3 * math.pi / 2])
    expected = torch.tensor([0.1, math.pi - 0.1, 0.2, -math.pi / 2])
    assert torch.allclose(wrap(angles), expected, atol=1e-5)


def test_every_loss_has_a_gradient(dataset, layout, fk, y_std):
    x, y = rows(dataset, layout, lambda feet: (feet[:, -1, :, 4] * feet[:, -2, :, 4]).sum(-1) >= 1)
    y_pred = yawed_root(layout, shifted(layout, y), 0.1).requires_grad_(True)
    for name, value in losses(layout, fk, x, y_pred, y, y_std).items():
        (grad,) = torch.autograd.grad(value, y_pred, retain_graph=True)
        assert torch.isfinite(grad).all() and grad.abs().sum() > 0, f"L_{name} has no gradient"
