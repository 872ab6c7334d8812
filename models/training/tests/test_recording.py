"""A recording read the way a lab reads it: the real server records a lockstep walk by
docs/examples/walk_client.py, `recordings export --format csv` writes it, and pandas loads the CSV
as is (docs/recording.md §6): one row per recorded frame, the documented columns, numbers as
numbers and missing values as NaN.
"""
from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pandas as pd
import pytest

from trainer_paths import REPO, server_binary

STEPS = 45


def _serve(binary: Path, db: Path) -> tuple[subprocess.Popen, str, list[str]]:
    """Starts `serve` recording to `db`; returns it, its ws:// URL and its log lines so far."""
    server = subprocess.Popen(
        [str(binary), "serve", "--listen", "127.0.0.1:0", "--threads", "1", "--record", str(db)],
        cwd=REPO,
        stderr=subprocess.PIPE,
        text=True,
    )
    log: list[str] = []
    for line in server.stderr:
        log.append(line)
        match = re.search(r"address=(\S+)", line)
        if match:
            # Keep draining stderr so the server never blocks on a full pipe.
            threading.Thread(target=lambda: log.extend(server.stderr), daemon=True).start()
            return server, f"ws://{match.group(1)}/ws", log
    pytest.fail(f"the server did not start: {''.join(log)}", pytrace=False)


@pytest.fixture(scope="module")
def recorded_csv(tmp_path_factory) -> tuple[Path, dict]:
    binary = server_binary()
    out = tmp_path_factory.mktemp("recording")
    db = out / "recording.db"
    server, url, log = _serve(binary, db)
    try:
        walk = subprocess.run(
            [sys.executable, str(REPO / "docs" / "examples" / "walk_client.py"), url, "--steps", str(STEPS)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert walk.returncode == 0, walk.stderr
        summary = json.loads(walk.stdout.strip().splitlines()[-1])
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=60)
    assert server.returncode == 0, "".join(log)
    csv = out / "walk.csv"
    export = subprocess.run(
        [str(binary), "recordings", "export", "--db", str(db), "--session", summary["session_id"], "--format", "csv", "--out", str(csv)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert export.returncode == 0, export.stderr
    return csv, summary


def test_pandas_reads_one_row_per_recorded_frame_with_the_documented_columns(recorded_csv):
    csv, summary = recorded_csv
    frames = pd.read_csv(csv)
    assert len(frames) == STEPS == summary["last_tick"], "one row per frame"
    assert list(frames["tick"]) == list(range(1, STEPS + 1))
    documentation = (REPO / "docs" / "recording.md").read_text()
    first_joint_column = list(frames.columns).index("Hips_qx")
    for column in frames.columns[:first_joint_column]:
        assert f"| `{column}`" in documentation or f", `{column}`" in documentation, f"{column} is documented"
    for column in ["time_s", "root_x", "root_y", "root_z", "heading_rad", "foot_height_left", "latency_ms", "Hips_qw"]:
        assert pd.api.types.is_float_dtype(frames[column]), f"{column} is numeric: {frames[column].dtype}"
    assert set(frames["contact_left"].unique()) <= {0, 1}
    assert (frames["reused"] == 0).all(), "lockstep: every frame applied a new input"
    assert frames["frame_tick"].isna().all(), "missing values are NaN"
    assert (frames["time_s"].diff().dropna() >= 0).all()
    # The walk went forward, as the client saw it.
    forward = frames["root_z"].iloc[-1] - frames["root_z"].iloc[0]
    assert forward > 0.5, forward
    # Every joint's rotation is a unit quaternion.
    joints = [c[: -len("_qx")] for c in frames.columns if c.endswith("_qx")]
    assert len(joints) == 21
    for joint in joints:
        norm = sum(frames[f"{joint}_q{a}"] ** 2 for a in "xyzw") ** 0.5
        assert ((norm - 1).abs() < 1e-4).all(), joint
