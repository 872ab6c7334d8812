"""Scale-out (issue 21): three server instances behind nginx, sharing one PostgreSQL for
recordings and live sessions' motion states; realtime bots walking through the proxy. One
instance is killed with SIGKILL, another is drained: every bot's session must resume on another
instance within 2 s of its last pose with at most 1 s of motion lost (a killed instance's sessions
continue from their last save, a drained one's from their very last step), and the recording of
every session in PostgreSQL must be complete — every pose a bot received from a surviving or
drained instance is a recorded frame, a killed instance lost at most its unflushed batch, and
every session ended with the bot's bye. A session saved by another model is refused.
"""

import json
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "docs" / "examples"))
import topology  # noqa: E402
from walk_client import WebSocket  # noqa: E402

FPS = 30
SESSIONS = 6
SECONDS = 16
# record_batch_ms is 200: a killed instance loses at most that (plus the batch being written).
MAX_UNFLUSHED_FRAMES = 15


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if not topology.SERVER.exists() or not topology.BOT.exists():
        pytest.fail(f"{topology.SERVER} or {topology.BOT} missing: cargo build --release")
    logs = tmp_path_factory.mktemp("scale")
    postgres = topology.Postgres().start()
    instances, nginx = [], None
    try:
        instances = [topology.Instance(f"i{n}", postgres.url, logs) for n in range(3)]
        for instance in instances:
            instance.wait_listening()
        nginx = topology.Nginx([i.port for i in instances], logs)
        yield postgres, instances, nginx, logs
    finally:
        if nginx:
            nginx.stop()
        for instance in instances:
            instance.stop()
        postgres.remove()


def holders(postgres):
    """Saved sessions per instance."""
    rows = postgres.sql("SELECT instance_id, session_id FROM cluster_session_states")
    found = {}
    for instance, session in rows:
        found.setdefault(instance, set()).add(session)
    return found


def test_a_session_saved_by_another_model_is_refused_with_the_reason(cluster):
    postgres, instances, nginx, logs = cluster
    owner, other = instances[0], instances[1]
    ws = WebSocket(f"ws://127.0.0.1:{owner.port}/ws", "touchwalker.json")
    ws.send_text(json.dumps({"type": "hello", "protocol": 1, "client": "test_failover", "mode": "realtime"}))
    kind, text = ws.recv()
    hello = json.loads(text)
    assert hello["type"] == "hello", hello
    topology.wait_for(lambda: postgres.sql(
        f"SELECT 1 FROM cluster_session_states WHERE session_id = '{hello['session_id']}'"), 5, "the session saved")
    postgres.sql(f"UPDATE cluster_session_states SET model_hash = 'an-older-model' WHERE session_id = '{hello['session_id']}'")
    again = WebSocket(f"ws://127.0.0.1:{other.port}/ws", "touchwalker.json")
    again.send_text(json.dumps({"type": "hello", "protocol": 1, "client": "test_failover", "mode": "realtime",
                                "resume_token": hello["resume_token"]}))
    kind, text = again.recv()
    refusal = json.loads(text)
    assert refusal["type"] == "event" and refusal["code"] == "unknown_resume_token", refusal
    assert "an-older-model" in refusal["message"] and hello["model"]["hash"] in refusal["message"], refusal
    kind, (code, _) = again.recv()
    assert kind == "close" and code == 4004
    # The owner still has it: its client says bye, so the session ends (and its saved state goes).
    ws.send_text(json.dumps({"type": "bye", "reason": "done"}))
    topology.wait_for(lambda: not postgres.sql(
        f"SELECT 1 FROM cluster_session_states WHERE session_id = '{hello['session_id']}'"), 5, "the ended session forgotten")


def test_a_session_resumed_on_another_instance_while_its_own_still_holds_it_moves_there(cluster):
    postgres, instances, nginx, logs = cluster
    first, second = instances[1], instances[2]
    ws = WebSocket(f"ws://127.0.0.1:{first.port}/ws", "touchwalker.json")
    ws.send_text(json.dumps({"type": "hello", "protocol": 1, "client": "test_failover", "mode": "realtime"}))
    hello = json.loads(ws.recv()[1])
    session_id = hello["session_id"]
    topology.wait_for(lambda: postgres.sql(
        f"SELECT 1 FROM cluster_session_states WHERE session_id = '{session_id}'"), 5, "the session saved")
    # A client that lost its network reconnects through the proxy, and lands elsewhere.
    again = WebSocket(f"ws://127.0.0.1:{second.port}/ws", "touchwalker.json")
    again.send_text(json.dumps({"type": "hello", "protocol": 1, "client": "test_failover", "mode": "realtime",
                                "resume_token": hello["resume_token"]}))
    resumed = json.loads(again.recv()[1])
    assert resumed["type"] == "hello" and resumed["resumed"] and resumed["session_id"] == session_id, resumed
    # The first instance learns at its next save that the session went, and lets it go.
    ws.sock.settimeout(3)
    deadline = time.monotonic() + 4
    while (message := ws.recv())[0] != "close":
        assert time.monotonic() < deadline, "the first instance still holds the session"
    assert message[1][0] == 4010, message
    again.send_text(json.dumps({"type": "bye", "reason": "done"}))
    ended = topology.wait_for(lambda: postgres.sql(
        f"SELECT end_reason FROM sessions WHERE session_id = '{session_id}' AND ended_ms IS NOT NULL"), 5, "its end")
    assert ended == [["bye"]], ended
    moved = postgres.sql(f"SELECT message FROM events WHERE session_id = '{session_id}' AND kind = 'moved'")
    assert moved == [["another server resumed it"]], moved


def test_sessions_survive_a_killed_and_a_drained_instance_and_their_recordings_are_complete(cluster):
    postgres, instances, nginx, logs = cluster
    out = logs / "bots.json"
    bots = topology.bot(nginx.url, out, SESSIONS, SECONDS, ["--gait", "mixed", "--ramp-secs", "1"])
    # Every session saved, spread over the instances by the proxy.
    spread = topology.wait_for(
        lambda: (h := holders(postgres)) and sum(map(len, h.values())) == SESSIONS and h, 20, "every session saved")
    assert len(spread) == 3, f"the proxy spreads sessions over all three instances: {spread}"
    by_name = {i.name: i for i in instances}
    killed, drained, survivor = sorted(spread, key=lambda name: -len(spread[name]))
    time.sleep(3)
    killed_sessions = holders(postgres)[killed]
    killed_pid = by_name[killed].process.pid
    by_name[killed].kill()
    # The cluster view (any live instance) shows the sessions moving off the killed one.
    topology.wait_for(lambda: killed not in holders(postgres), 5, "the killed instance's sessions claimed elsewhere")
    status, body = by_name[survivor].http("/admin/cluster")
    view = json.loads(body)
    assert status == 200 and {s["instance"] for s in view["sessions"]} <= {drained, survivor}, view
    # It restarts (as a container's restart policy would) once its sessions' new servers have
    # recorded them: their recordings stay open, not marked interrupted with the dead run. (One it
    # marked before its resume was written would be opened again by the resume.)
    on_dead_run = (f"SELECT s.session_id FROM sessions s JOIN runs r ON r.run_id = s.run_id "
                   f"WHERE r.pid = {killed_pid} AND s.ended_ms IS NULL")
    topology.wait_for(lambda: not postgres.sql(on_dead_run), 5, "the killed instance's sessions recorded elsewhere")
    restarted = topology.Instance(killed, postgres.url, logs, port=by_name[killed].port)
    instances.append(restarted)
    restarted.wait_listening()
    time.sleep(2)
    drained_sessions = holders(postgres)[drained]
    status, body = by_name[drained].http("/admin/drain", method="POST")
    assert status == 202 and json.loads(body)["sessions"] == len(drained_sessions), body
    assert by_name[drained].process.wait(15) == 0, "a drained instance exits cleanly"
    report = topology.bot_report(bots, out, SECONDS + 30)
    # Registrations: the killed instance is back, the drained one stopped.
    status, body = by_name[survivor].http("/admin/cluster")
    alive = {i["instance"]: (i["alive"], i["stopped_ms"] is not None) for i in json.loads(body)["instances"]}
    assert alive == {killed: (True, False), drained: (False, True), survivor: (True, False)}, alive

    per_session = {s["session_id"]: s for s in report["per_session"]}
    assert len(per_session) == SESSIONS, report["per_session"]
    restored = {}
    rows = postgres.sql("SELECT session_id, message FROM events WHERE kind = 'restored' ORDER BY time_ms, event_id")
    for session_id, message in rows:
        restored.setdefault(session_id, []).append(json.loads(message))
    moved = {killed: 0, drained: 0}
    for session_id, session in per_session.items():
        resumes, saves = session["resumes"], restored.get(session_id, [])
        # A session of the killed instance may land on the one drained later and move twice.
        assert len(resumes) == len(saves), f"{session_id}: every reconnection resumed a save: {resumes} {saves}"
        if session_id not in killed_sessions | drained_sessions:
            assert resumes == [] and session["errors"] == 0, session
        for resume, saved in zip(resumes, saves):
            came_from = saved["from_instance"]
            assert came_from in moved and resume["resumed"], f"{session_id}: {resume} {saved}"
            moved[came_from] += 1
            assert resume["gap_ms"] <= 2000, f"{session_id} resumed {resume['gap_ms']:.0f} ms after its last pose"
            lost_ticks = resume["last_tick"] - saved["saved_steps"]
            assert lost_ticks <= FPS, f"{session_id} lost {lost_ticks} ticks of motion (at most 1 s)"
            if came_from == drained:
                assert resume["close_code"] == 4011, resume
                assert lost_ticks <= 0, f"a drained session loses no motion: {resume}, {saved}"
            print(f"{session_id} from {came_from}: resumed {resume['gap_ms']:.0f} ms after its last pose, "
                  f"{max(lost_ticks, 0)} ticks of motion lost")
    assert moved[killed] == len(killed_sessions) and moved[drained] == len(drained_sessions), moved

    # The recordings: every session ended with the bot's bye, and holds the frames the bot saw.
    # (The survivor writes its last batch within record_batch_ms of the bots' byes.)
    ended = topology.wait_for(lambda: (e := dict(postgres.sql("SELECT session_id, end_reason FROM sessions")))
                              and all(e.get(i) for i in per_session) and e, 5, "every session's end recorded")
    for session_id, session in per_session.items():
        assert ended.get(session_id) == "bye", f"{session_id} ended {ended.get(session_id)!r}"
        recorded = {int(t) for (t,) in postgres.sql(f"SELECT tick FROM frames WHERE session_id = '{session_id}'")}
        received = {t for first, last in session["tick_ranges"] for t in range(first, last + 1)}
        missing = received - recorded
        allowed = MAX_UNFLUSHED_FRAMES if session_id in killed_sessions else 0
        assert len(missing) <= allowed, f"{session_id}: {len(missing)} received poses not recorded: {sorted(missing)[:20]}"
    assert postgres.sql("SELECT count(*) FROM cluster_session_states") == [["0"]], "ended sessions are forgotten"
