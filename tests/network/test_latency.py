"""Realtime walking over a slow, jittery network (issue 12): the real server with the shipped
model, clients behind an in-process delay proxy (0-100 ms one way, +-30 ms jitter), compared with
the same walk unharmed by the network: the same client's lockstep walk. Two kinds of client:
- the project's bot, whose fingers slide under the body as in TouchWalker-UI;
- an independent Python client whose feet stay put in the world and are sent in the frame of the
  newest pose it has received, with that pose's `frame_tick` (tests/network/world_walker.py).
Each walk behind the proxy must cover that distance within 10 % and keep its heading within 0.1 rad.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import BOT, Server  # noqa: E402
from delay_proxy import DelayProxy  # noqa: E402
import world_walker  # noqa: E402

NETWORKS = [(40, 30), (100, 30)]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    if not BOT.exists():
        pytest.fail(f"{BOT} missing: cargo build --release")
    server = Server(tmp_path_factory.mktemp("latency"), "--no-record")
    host, port = server.address.rsplit(":", 1)
    yield host, int(port)
    server.stop(10)


def behind(server, one_way_ms, jitter_ms, seed):
    proxy = DelayProxy(server, one_way_ms, jitter_ms, seed=seed)
    return proxy, proxy.start()


def bot(url, gait, lockstep, seconds, tmp_path):
    out = tmp_path / f"bot-{gait}-{'l' if lockstep else 'r'}.json"
    command = [str(BOT), "bot", "--url", url, "--gait", gait, "--seconds", str(seconds), "--json", str(out)]
    subprocess.run(command + (["--lockstep"] if lockstep else []), check=True, stdout=subprocess.DEVNULL)
    session = json.loads(out.read_text())["per_session"][0]
    assert session["errors"] == 0, session
    # Distance per stepped tick: the walk's pace, whatever the network did to its first and last poses.
    return [v / (session["poses"] / 30.0) for v in session["displacement_m"]], session["turned_rad"] / session["poses"]


@pytest.mark.parametrize("gait", ["walk", "side"])
def test_the_bots_finger_walk_keeps_its_lockstep_pace_over_a_jittery_network(server, gait, tmp_path):
    host, port = server
    (want_x, want_z), want_turn = bot(f"ws://{host}:{port}/ws", gait, True, 8, tmp_path)
    want = math.hypot(want_x, want_z)
    for i, (one_way, jitter) in enumerate(NETWORKS):
        tries = []
        # Realtime on a shared 2-core machine: a second walk when the first is off, not a wider bound.
        for attempt in range(2):
            proxy, proxy_port = behind(server, one_way, jitter, seed=i + 100 * attempt)
            try:
                (x, z), turn = bot(f"ws://127.0.0.1:{proxy_port}/ws", gait, False, 8, tmp_path)
            finally:
                proxy.stop()
            along = (x * want_x + z * want_z) / want  # progress in the lockstep walk's direction
            tries.append((round(along, 3), round((turn - want_turn) * 240, 3)))
            if abs(along / want - 1.0) <= 0.10 and abs(turn - want_turn) * 240 <= 0.1:
                break
        else:
            pytest.fail(f"{gait} at {one_way}+-{jitter} ms: (pace m/s, heading error rad) {tries}, lockstep {want:.3f} m/s")


def test_feet_that_stay_put_in_the_world_walk_as_in_lockstep_over_a_jittery_network(server):
    host, port = server
    lockstep = world_walker.walk_world_feet(f"ws://{host}:{port}/ws", "lockstep", 8)
    assert not lockstep["errors"], lockstep["errors"][:3]
    want = lockstep["forward_m"]
    assert want > 5.0, lockstep
    for i, (one_way, jitter) in enumerate(NETWORKS):
        tries = []
        for attempt in range(2):
            proxy, proxy_port = behind(server, one_way, jitter, seed=10 + i + 100 * attempt)
            try:
                got = world_walker.walk_world_feet(f"ws://127.0.0.1:{proxy_port}/ws", "realtime", 8)
            finally:
                proxy.stop()
            heading_error = got["turned_rad"] - lockstep["turned_rad"]
            tries.append((round(got["forward_m"], 2), round(heading_error, 3), got["errors"][:2]))
            if not got["errors"] and abs(got["forward_m"] / want - 1.0) <= 0.10 and abs(heading_error) <= 0.1:
                break
        else:
            pytest.fail(f"{one_way}+-{jitter} ms: (forward m, heading error rad, errors) {tries}, lockstep {want:.2f} m")
