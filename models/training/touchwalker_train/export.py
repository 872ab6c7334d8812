"""ONNX export (normalisation inside, dynamic batch, input `x`, output `y`), the parity check
against onnxruntime, and re-exporting a checkpoint with its sidecar (`contract`)."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

from . import contract
from .model import NormalisedMotionNet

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


def export_with_sidecar(model: NormalisedMotionNet, path: str | Path, ds, *, args: dict, config: dict, steps: int,
                        duration_secs: float, train_rows, val_rows, held_files: list[str],
                        validation: dict[str, float]) -> float:
    """Writes the ONNX model at `path` and its sidecar beside it; returns the parity with PyTorch."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(model, path, ds.x.shape[1])
    worst = max(parity(model, path, ds.x[val_rows[:n]]) for n in (1, 32))
    training = contract.training_record(
        args=args, config=config, steps=steps, duration_secs=duration_secs, manifest=ds.manifest,
        train_samples=len(train_rows), validation_samples=len(val_rows), onnx_parity_max_abs=worst,
    )
    document = contract.sidecar(ds.manifest, ds.manifest_sha256, training, held_files, validation)
    contract.write_sidecar(path.with_suffix(".json"), document)
    return worst


def main(argv=None) -> None:
    """Re-exports a checkpoint against a dataset's current manifest:

    python -m touchwalker_train.export --data build/dataset --run runs/main --out ../motionnet.onnx
    """
    import argparse

    from . import data as data_module
    from .fk import ForwardKinematics
    from .losses import Layout, evaluate
    from .model import ModelConfig, MotionNet

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--data", required=True)
    p.add_argument("--run", required=True, help="run directory holding checkpoint.pt")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    state = torch.load(Path(args.run) / "checkpoint.pt", weights_only=False)
    ds = data_module.load(args.data)
    train_rows, val_rows, held = data_module.split(ds)
    config = ModelConfig(**state["config"])
    dx, dy = ds.x.shape[1], ds.y.shape[1]
    model = NormalisedMotionNet(MotionNet(config), np.zeros(dx), np.ones(dx), np.zeros(dy), np.ones(dy))
    model.load_state_dict(state["model"])
    validation = evaluate(model, Layout.from_manifest(ds.manifest), ForwardKinematics(ds.manifest["skeleton"]), ds.x, ds.y, val_rows, model.y_std)
    out = Path(args.out)
    worst = export_with_sidecar(
        model, out, ds, args=state["args"], config=state["config"], steps=state["step"],
        duration_secs=state["elapsed_secs"], train_rows=train_rows, val_rows=val_rows, held_files=held,
        validation=validation,
    )
    print(f"exported {out} from step {state['step']} (parity {worst:.2e}); validation {json.dumps(validation)}")


if __name__ == "__main__":
    main()
