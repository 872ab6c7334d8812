"""The files shared with the Rust side, in the shapes `motion/src/contract.rs` types: the dataset
manifest `dataset build` writes (read here) and the model sidecar written here (read by the
runtime and rewritten by `eval --record`). Each opens with a format name and version; any other
is refused with a message that says what differs.
"""
from __future__ import annotations

import json
import platform
from pathlib import Path

DATASET_FORMAT = "touchwalker-dataset"
DATASET_FORMAT_VERSION = 2
SIDECAR_FORMAT = "touchwalker-model"
SIDECAR_FORMAT_VERSION = 1
MODEL_FAMILY = "touchwalker-motionnet"

# The dataset manifest's fields a model carries in its sidecar (`ModelManifest` in Rust).
SIDECAR_MANIFEST_KEYS = ["format", "format_version", "layout", "layout_hash", "fps", "k", "skeleton", "contact",
                         "turn_rad_per_frame", "mirror", "seed"]


def check_format(document: dict, expected: str, version: int, where: str) -> None:
    """Raises ValueError naming `where` and what differs unless `document` is `expected` v`version`."""
    found = document.get("format") if isinstance(document, dict) else None
    if found != expected:
        shown = "missing" if found is None else f"`{found}`"
        raise ValueError(f"{where}: format is {shown}, expected `{expected}`")
    found_version = document.get("format_version")
    if found_version != version:
        raise ValueError(f"{where}: `{expected}` version {found_version}, this trainer reads version {version}")


def training_record(*, args: dict, config: dict, steps: int, duration_secs: float, manifest: dict,
                    train_samples: int, validation_samples: int, onnx_parity_max_abs: float) -> dict:
    """How a model was trained (`TrainingRecord` in Rust), from the training run's arguments."""
    import torch

    return {
        "config": config,
        "steps": steps,
        "batch": args["batch"],
        "optimiser": {"name": "AdamW", "lr": args["lr"], "lr_min": args.get("lr_min"), "schedule": "cosine",
                      "weight_decay": args["weight_decay"]},
        "loss_weights": {k[len("w_"):]: v for k, v in args.items() if k.startswith("w_")},
        "input_noise": args["input_noise"],
        "seed": args["seed"],
        "initialised_from": args.get("init"),
        "rollout": manifest.get("rollout"),
        "train_samples": int(train_samples),
        "validation_samples": int(validation_samples),
        "duration_secs": round(duration_secs, 1),
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}",
        "onnx_parity_max_abs": onnx_parity_max_abs,
    }


def sidecar(manifest: dict, manifest_sha256: str, training: dict, validation_files: list[str],
            validation_losses: dict[str, float]) -> dict:
    """The model sidecar (`ModelSidecar` in Rust) for a model trained on `manifest`."""
    check_format(manifest, DATASET_FORMAT, DATASET_FORMAT_VERSION, "the dataset manifest")
    licence = manifest["sources"]["licence"]
    return {
        "format": SIDECAR_FORMAT,
        "format_version": SIDECAR_FORMAT_VERSION,
        "model": MODEL_FAMILY,
        "layout_hash": manifest["layout_hash"],
        "manifest_sha256": manifest_sha256,
        "manifest": {k: manifest[k] for k in SIDECAR_MANIFEST_KEYS},
        "training": training,
        "data": {
            "attribution": manifest["sources"]["attribution"],
            "licence": licence,
            "notice": f"Trained on motion data licensed {licence}; attribution required, non-commercial use only.",
            "source_files": len(manifest["sources"]["files"]),
            "validation_files": validation_files,
        },
        "metrics": {"validation_teacher_forced": validation_losses},
    }


def write_sidecar(path: str | Path, document: dict) -> None:
    check_format(document, SIDECAR_FORMAT, SIDECAR_FORMAT_VERSION, str(path))
    Path(path).write_text(json.dumps(document, indent=2) + "\n")
