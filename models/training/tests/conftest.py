"""Shared fixtures: a tiny dataset built by the real Rust `dataset build` from four Bandai clips.

The server binary comes from $TOUCHWALKER_SERVER or <repo>/target/release/touchwalker-server and
the clips from <repo>/../shared/data/bandai-namco-locomotion; either missing fails the tests that
need them with a message saying what to do.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from trainer_paths import DATA_DIR, REPO, TRAINING_DIR, server_binary  # noqa: E402,F401

# Two files of one content (so the split holds one out and trains on the other), one run, one
# turning clip; every clip is also mirrored.
CLIPS = [
    "dataset-1_walk_normal_001",
    "dataset-2_walk_normal_001",
    "dataset-2_run_active_001",
    "dataset-2_walk-turn-left_normal_001",
]

if str(TRAINING_DIR) not in sys.path:
    sys.path.insert(0, str(TRAINING_DIR))

import torch  # noqa: E402

# One thread: the tensors are small, and two threads spin against each other (and against any
# training running beside the tests) on a 2-core machine.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def dataset_dir(tmp_path_factory) -> Path:
    """A mirrored dataset of CLIPS (8 clips, ~1000 samples) written by the real binary."""
    binary = server_binary()
    files = [DATA_DIR / f"{name}.bvh.gz" for name in CLIPS]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        pytest.fail(f"Bandai-Namco clips missing (expected beside the repo in ../shared/data): {missing}", pytrace=False)
    out = tmp_path_factory.mktemp("dataset")
    command = [str(binary), "dataset", "build", "--bvh", *map(str, files), "--profile", "bandai", "--out", str(out), "--mirror"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120)
    if result.returncode != 0:
        pytest.fail(f"`{' '.join(command)}` failed ({result.returncode}):\n{result.stdout}\n{result.stderr}", pytrace=False)
    for name in ("manifest.json", "dataset.safetensors"):
        assert (out / name).is_file(), f"dataset build wrote no {name}"
    return out


@pytest.fixture(scope="session")
def dataset(dataset_dir):
    from touchwalker_train import data

    return data.load(dataset_dir)


@pytest.fixture(scope="session")
def frames(dataset_dir) -> np.ndarray:
    """Frame t of each sample (the `frame` tensor, which the trainer does not read)."""
    from safetensors.numpy import load_file

    return load_file(str(dataset_dir / "dataset.safetensors"))["frame"]


@pytest.fixture(scope="session")
def layout(dataset):
    from touchwalker_train.losses import Layout

    return Layout.from_manifest(dataset.manifest)


@pytest.fixture(scope="session")
def fk(dataset):
    from touchwalker_train.fk import ForwardKinematics

    return ForwardKinematics(dataset.manifest["skeleton"])
