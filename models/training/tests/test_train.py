"""A tiny training run end to end: train, checkpoint, export ONNX + sidecar, resume."""
from __future__ import annotations

import hashlib
import json
import math
import shutil
import subprocess

import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from trainer_paths import DATA_DIR, server_binary
from touchwalker_train import data, train
from touchwalker_train.export import export_onnx, parity
from touchwalker_train.model import ModelConfig, MotionNet, NormalisedMotionNet, config_for

STEPS, MORE_STEPS, EVERY = 30, 40, 10
LOSS_NAMES = {"rec", "fk", "dir", "ct", "ct_trans"}


def train_args(dataset_dir, run, onnx_path, steps, *extra):
    return ["--data", str(dataset_dir), "--run", str(run), "--steps", str(steps), "--batch", "64",
            "--checkpoint-every", str(EVERY), "--threads", "1", "--export", str(onnx_path), *extra]


@pytest.fixture(scope="module")
def trained(dataset_dir, tmp_path_factory):
    base = tmp_path_factory.mktemp("train")
    run, onnx_path = base / "run", base / "out" / "motionnet.onnx"
    train.main(train_args(dataset_dir, run, onnx_path, STEPS))
    return {"run": run, "onnx": onnx_path, "sidecar": json.loads(onnx_path.with_suffix(".json").read_text())}


def load_checkpoint(run):
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    config = ModelConfig(**state["config"])
    sizes = {k: v.shape for k, v in state["model"].items() if k in ("x_mean", "y_mean")}
    model = NormalisedMotionNet(
        MotionNet(config), torch.zeros(sizes["x_mean"]), torch.ones(sizes["x_mean"]),
        torch.zeros(sizes["y_mean"]), torch.ones(sizes["y_mean"]),
    )
    model.load_state_dict(state["model"])
    return state, model.eval()


def log_steps(run):
    return [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()]


def test_training_writes_checkpoint_log_and_model(trained):
    run = trained["run"]
    state, _ = load_checkpoint(run)
    assert state["step"] == STEPS
    assert state["args"]["batch"] == 64
    assert log_steps(run) == [10, 20, 30]
    for line in (run / "log.jsonl").read_text().splitlines():
        validation = json.loads(line)["validation"]
        assert set(validation) == LOSS_NAMES and all(math.isfinite(v) for v in validation.values())
    assert trained["onnx"].is_file() and trained["onnx"].with_suffix(".json").is_file()


def test_sidecar_carries_manifest_training_licence_and_metrics(trained, dataset, dataset_dir):
    sidecar = trained["sidecar"]
    manifest_bytes = (dataset_dir / "manifest.json").read_bytes()
    assert sidecar["model"] == "touchwalker-motionnet"
    assert sidecar["layout_hash"] == dataset.manifest["layout_hash"] and len(sidecar["layout_hash"]) == 16
    assert sidecar["manifest_sha256"] == hashlib.sha256(manifest_bytes).hexdigest()
    assert sidecar["manifest"]["layout"] == dataset.manifest["layout"]
    assert sidecar["manifest"]["skeleton"] == dataset.manifest["skeleton"]
    assert sidecar["manifest"]["k"] == 5

    training = sidecar["training"]
    assert training["steps"] == STEPS and training["batch"] == 64
    assert training["config"] == config_for(dataset.manifest).to_dict()
    assert set(training["loss_weights"]) == LOSS_NAMES
    assert training["optimiser"]["name"] == "AdamW"
    train_rows, val_rows, held = data.split(dataset)
    assert training["train_samples"] == len(train_rows) and training["validation_samples"] == len(val_rows)
    assert 0 <= training["onnx_parity_max_abs"] < 1e-5

    licence = sidecar["data"]
    assert licence["licence"] == "CC BY-NC 4.0"
    assert "Bandai Namco Research" in licence["attribution"]
    assert "CC BY-NC 4.0" in licence["notice"] and "non-commercial" in licence["notice"]
    assert licence["source_files"] == 4
    assert licence["validation_files"] == held == ["dataset-1_walk_normal_001.bvh.gz"]

    metrics = sidecar["metrics"]["validation_teacher_forced"]
    assert set(metrics) == LOSS_NAMES and all(math.isfinite(v) and v >= 0 for v in metrics.values())


def test_onnx_graph_has_named_io_and_a_dynamic_batch(trained, dataset):
    graph = onnx.load(str(trained["onnx"])).graph
    onnx.checker.check_model(onnx.load(str(trained["onnx"])))
    (inp,), (out,) = graph.input, graph.output
    assert (inp.name, out.name) == ("x", "y")
    in_dims, out_dims = inp.type.tensor_type.shape.dim, out.type.tensor_type.shape.dim
    assert in_dims[0].dim_param and out_dims[0].dim_param, "batch dimension is not dynamic"
    assert in_dims[1].dim_value == dataset.x.shape[1] and out_dims[1].dim_value == dataset.y.shape[1]


def test_the_runtime_loads_the_exported_model_and_eval_records_in_its_sidecar(trained, tmp_path):
    """The sidecar written here is the one the Rust runtime reads (`touchwalker-model` v1)."""
    model = tmp_path / "motionnet.onnx"
    shutil.copy(trained["onnx"], model)
    shutil.copy(trained["onnx"].with_suffix(".json"), model.with_suffix(".json"))
    clip = DATA_DIR / "dataset-1_walk_normal_001.bvh.gz"
    command = [str(server_binary()), "eval", "--model", str(model), "--split", "validation", "--bvh", str(clip), "--record"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    recorded = json.loads(model.with_suffix(".json").read_text())
    assert recorded["metrics"]["autoregressive"]["clips"] == 1
    assert recorded["training"] == trained["sidecar"]["training"], "eval --record keeps the training record"
    assert recorded["format"] == "touchwalker-model" and recorded["format_version"] == 1


@pytest.mark.parametrize("batch", [1, 32])
def test_onnx_matches_pytorch(trained, dataset, batch):
    _, model = load_checkpoint(trained["run"])
    x = np.ascontiguousarray(dataset.x[-batch:])
    session = onnxruntime.InferenceSession(str(trained["onnx"]), providers=["CPUExecutionProvider"])
    got = session.run(["y"], {"x": x})[0]
    with torch.no_grad():
        expected = model(torch.from_numpy(x)).numpy()
    assert got.shape == (batch, dataset.y.shape[1])
    assert np.abs(got - expected).max() < 1e-5
    # The normalisation is inside the graph: raw outputs look like y, not like z-scores.
    assert np.abs(got[:, dataset.segment("output", "h")] - dataset.y[-batch:, dataset.segment("output", "h")]).max() < 0.5


@pytest.mark.parametrize("overrides", [dict(transnet=False), dict(gru=False)], ids=["no-transnet", "no-gru"])
def test_ablations_export_with_parity(dataset, tmp_path, overrides):
    torch.manual_seed(0)
    rows = np.arange(len(dataset.x))
    model = NormalisedMotionNet(
        MotionNet(config_for(dataset.manifest, **overrides)),
        *train.normalisation(dataset.x, rows), *train.normalisation(dataset.y, rows),
    )
    path = tmp_path / "ablation.onnx"
    export_onnx(model, path, dataset.x.shape[1])
    for batch in (1, 32):
        assert parity(model, path, np.ascontiguousarray(dataset.x[:batch])) < 1e-5


def test_resume_continues_from_the_checkpoint(trained, dataset_dir, tmp_path, capsys):
    run = tmp_path / "run"  # a copy, so the other tests keep the 30-step run
    shutil.copytree(trained["run"], run)
    before, _ = load_checkpoint(run)
    onnx_path = tmp_path / "resumed.onnx"
    train.main(train_args(dataset_dir, run, onnx_path, MORE_STEPS, "--resume"))
    assert f"at step {STEPS}" in capsys.readouterr().out
    after, _ = load_checkpoint(run)
    assert after["step"] == MORE_STEPS
    # A restart would have logged 10, 20, 30 again.
    assert log_steps(run) == [10, 20, 30, 40]
    # The optimiser continued too (Adam's per-parameter step counts).
    steps = {float(s["step"]) for s in after["optimiser"]["state"].values()}
    assert steps == {float(MORE_STEPS)}
    assert {float(s["step"]) for s in before["optimiser"]["state"].values()} == {float(STEPS)}
    assert json.loads(onnx_path.with_suffix(".json").read_text())["training"]["steps"] == MORE_STEPS
