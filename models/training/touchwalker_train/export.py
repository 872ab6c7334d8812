"""ONNX export (normalisation inside, dynamic batch, input `x`, output `y`), the parity check
against onnxruntime, and the JSON sidecar the runtime reads."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

from .model import NormalisedMotionNet

SIDECAR_MANIFEST_KEYS = ["format", "format_version", "layout", "layout_hash", "fps", "k", "skeleton", "contact", "turn_rad_per_frame", "mirror", "seed"]


def export_onnx(model: NormalisedMotionNet, path: str | Path, input_size: int) -> None:
    model = model.eval()
    example = torch.zeros(2, input_size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (example,),
            str(path),
            input_names=["x"],
            output_names=["y"],
            dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}},
            opset_version=17,
            dynamo=False,
        )


def parity(model: NormalisedMotionNet, path: str | Path, x: np.ndarray) -> float:
    """Max abs difference between PyTorch and onnxruntime on `x`."""
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        expected = model.eval()(torch.from_numpy(x)).numpy()
    got = session.run(["y"], {"x": x})[0]
    return float(np.abs(expected - got).max())


def write_sidecar(path: str | Path, manifest: dict, manifest_sha256: str, training: dict, validation: dict) -> None:
    sidecar = {
        "model": "touchwalker-motionnet",
        "layout_hash": manifest["layout_hash"],
        "manifest_sha256": manifest_sha256,
        "manifest": {k: manifest[k] for k in SIDECAR_MANIFEST_KEYS if k in manifest},
        "training": training,
        "data": {
            "attribution": manifest["sources"]["attribution"],
            "licence": manifest["sources"]["licence"],
            "notice": "Trained on motion data licensed " + manifest["sources"]["licence"]
            + "; attribution required, non-commercial use only.",
            "source_files": len(manifest["sources"]["files"]),
            "validation_files": validation["files"],
        },
        "metrics": {"validation_teacher_forced": validation["losses"]},
    }
    Path(path).write_text(json.dumps(sidecar, indent=2) + "\n")


def main(argv=None) -> None:
    """Re-exports a checkpoint against a dataset's current manifest:

    python -m touchwalker_train.export --data build/dataset --run runs/main --out ../motionnet.onnx
    """
    import argparse

    from . import data as data_module
    from .fk import ForwardKinematics
    from .losses import Layout
    from .model import MotionNet, ModelConfig
    from .train import evaluate

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--data", required=True)
    p.add_argument("--run", required=True, help="run directory holding checkpoint.pt")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    state = torch.load(Path(args.run) / "checkpoint.pt", weights_only=False)
    ds = data_module.load(args.data)
    _, val_rows, held = data_module.split(ds)
    config = ModelConfig(**state["config"])
    dx, dy = ds.x.shape[1], ds.y.shape[1]
    model = NormalisedMotionNet(MotionNet(config), np.zeros(dx), np.ones(dx), np.zeros(dy), np.ones(dy))
    model.load_state_dict(state["model"])
    validation = evaluate(model, Layout.from_manifest(ds.manifest), ForwardKinematics(ds.manifest["skeleton"]), ds.x, ds.y, val_rows, model.y_std)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(model, out, dx)
    worst = max(parity(model, out, ds.x[val_rows[:n]]) for n in (1, 32))
    a = state["args"]
    training = {
        "config": state["config"],
        "steps": state["step"],
        "batch": a["batch"],
        "optimiser": {"name": "AdamW", "lr": a["lr"], "lr_min": a.get("lr_min"), "schedule": "cosine", "weight_decay": a["weight_decay"]},
        "loss_weights": {k: a[f"w_{k}"] for k in ("rec", "fk", "dir", "ct", "ct_trans")},
        "input_noise": a["input_noise"],
        "seed": a["seed"],
        "duration_secs": round(state["elapsed_secs"], 1),
        "onnx_parity_max_abs": worst,
    }
    write_sidecar(out.with_suffix(".json"), ds.manifest, ds.manifest_sha256, training, {"files": held, "losses": validation})
    print(f"exported {out} from step {state['step']} (parity {worst:.2e}); validation {json.dumps(validation)}")


if __name__ == "__main__":
    main()
