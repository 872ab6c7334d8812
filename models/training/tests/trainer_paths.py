"""Where the trainer tests find the repository, the Bandai clips and the server binary. A module of
its own (not conftest) so test modules can import it: tests/conftest.py is the `conftest` module
when pytest runs both suites together.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

TRAINING_DIR = Path(__file__).resolve().parents[1]
REPO = TRAINING_DIR.parents[1]
DATA_DIR = REPO.parent / "shared" / "data" / "bandai-namco-locomotion"


def server_binary() -> Path:
    path = Path(os.environ.get("TOUCHWALKER_SERVER") or REPO / "target" / "release" / "touchwalker-server")
    if not path.is_file() or not os.access(path, os.X_OK):
        pytest.fail(
            f"touchwalker-server binary not found at {path}: build it with `cargo build --release -p "
            "touchwalker-server` or point $TOUCHWALKER_SERVER at it",
            pytrace=False,
        )
    return path
