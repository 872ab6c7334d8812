"""Lab Streaming Layer end to end (docs/lsl.md): the real server with `lsl` on, the bot walking
and playing a task, and an independent inlet (pylsl from PyPI, `inlet.py`) recording like
LabRecorder. Every process runs under strace, and every packet they send must go to 127.0.0.1:
the server by its default discovery configuration, the inlet by lsl/lsl_api.cfg. The inlet must
see the streams with their layouts, the poses at the tick rate on the recording's LSL clock
readings, the task's markers, and the streams again, in the same inlets, after the server
restarts. Then the session's XDF export, read with pyxdf, must hold what the recording holds.
"""

import json
import os
import re
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "reliability"))
import harness  # noqa: E402
from harness import BOT, ROOT, SERVER, Server, run_bot, stop_leftover_servers  # noqa: E402,F401

CONFIG = ROOT / "lsl" / "lsl_api.cfg"
INLET = Path(__file__).with_name("inlet.py")
STRACE = shutil.which("strace")
RECOVERY_SECS = 3
TRACED = ["connect", "sendto", "sendmsg", "sendmmsg"]
POSE_HEAD = ["tick", "root_x", "root_y", "root_z", "avatar_x", "avatar_z", "heading", "contact_left",
             "contact_right", "foot_height_left", "foot_height_right"]


def traced(command: list[str], log: Path) -> list[str]:
    """`command` under strace, logging the syscalls that send or connect (if strace is here)."""
    if not STRACE:
        return command
    return [STRACE, "-f", "--seccomp-bpf", "-qq", "-e", f"trace={','.join(TRACED)}", "-o", str(log), *command]


def destinations(log: Path) -> list[tuple[str, str]]:
    """(address, port) of every IP destination in an strace log."""
    found = []
    for line in log.read_text().splitlines():
        for match in re.finditer(r'sin6?_port=htons\((\d+)\), (?:sin_addr=inet_addr\("([^"]+)"\)|'
                                 r'[^)]*inet_pton\(AF_INET6, "([^"]+)")', line):
            found.append((match.group(2) or match.group(3), match.group(1)))
    return found


def frames_of(db: Path, session_id: str) -> list[dict]:
    with sqlite3.connect(db) as c:
        c.row_factory = sqlite3.Row
        return [dict(r) for r in c.execute("SELECT * FROM frames WHERE session_id = ? ORDER BY tick", (session_id,))]


def sessions_of(db: Path, participant: str) -> list[str]:
    with sqlite3.connect(db) as c:
        return [r[0] for r in c.execute(
            "SELECT session_id FROM sessions WHERE participant = ? ORDER BY started_ms", (participant,))]


def marks_of(db: Path, session_id: str) -> list[tuple[str, object]]:
    with sqlite3.connect(db) as c:
        rows = c.execute("SELECT label, data FROM events WHERE session_id = ? AND kind = 'mark' ORDER BY event_id",
                         (session_id,))
        return [(label, json.loads(data) if data else None) for label, data in rows]


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """Two server runs with LSL on, the bot in both, one inlet across both; what each recorded."""
    tmp = tmp_path_factory.mktemp("lsl")
    instance = f"lsl-test-{os.getpid()}"
    player = f"lsl-task-{os.getpid()}"
    walker = "bot-0"  # the walking bot's participant label
    db = tmp / "recording.db"
    sources = {
        "markers": f"touchwalker/{instance}/markers",
        "pose": f"touchwalker/participant/{walker}/pose",
        "input": f"touchwalker/participant/{walker}/input",
        "task_pose": f"touchwalker/participant/{player}/pose",
    }
    stop = tmp / "stop"
    inlet_out = tmp / "inlet.json"
    inlet_env = {**os.environ, "LSLAPICFG": str(CONFIG)}
    inlet = subprocess.Popen(traced([sys.executable, str(INLET), str(inlet_out), str(stop), *sources.values()],
                                    tmp / "inlet.strace"), env=inlet_env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    # ONNX Runtime's own telemetry looks up mobile.events.data.microsoft.com unless told not to
    # (the server turns its events off, but Microsoft's build uploads regardless; docs/lsl.md).
    server_env = {"TOUCHWALKER_LSL": "true", "TOUCHWALKER_INSTANCE": instance, "TOUCHWALKER_RECORD": str(db),
                  "ORT_DISABLE_TELEMETRY": "1"}
    os.environ.pop("LSLAPICFG", None)  # the server's own default: this machine only
    runs = []
    try:
        for run in range(2):
            server = TracedServer(tmp, tmp / f"server{run}.strace", env=server_env)
            if run == 1:
                # LabRecorder's inlets reconnect on their own: give the marker inlet the time it
                # takes to find the restarted server's stream (liblsl's recovery, about a second).
                time.sleep(RECOVERY_SECS)
            seconds = 4
            run_bot(server.url(), 1, seconds, tmp)
            if run == 0:
                report = tmp / "task.json"
                subprocess.run([str(BOT), "bot", "--url", server.url(), "--task", "s1", "--participant", player,
                                "--max-stage-secs", "60", "--json", str(report)], cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120, check=True)
            assert server.stop() == 0, server.log_text()
            runs.append(server.log_text())
        stop.touch()
        inlet.wait(60)
    finally:
        if inlet.poll() is None:
            inlet.kill()
    got = json.loads(inlet_out.read_text())
    return {"tmp": tmp, "db": db, "got": got, "sources": sources, "walker": walker, "player": player,
            "logs": runs}


def test_every_packet_stays_on_loopback(lab):
    if not STRACE:
        # Without strace, at least the server said it kept discovery on this machine.
        assert all("discovery=MachineOnly" in log for log in lab["logs"])
        pytest.skip("strace is not installed: only the configuration was checked")
    for name in ["inlet", "server0", "server1"]:
        seen = destinations(lab["tmp"] / f"{name}.strace")
        assert seen, f"{name}: strace saw nothing (the check would pass vacuously)"
        away = sorted({a for a, _ in seen} - {"127.0.0.1", "::1"})
        assert not away, f"{name} sent to {away}"
    # LSL's discovery did run, on loopback: the inlet's queries to port 16571 (multicast, here the
    # loopback address) and its connections to the outlets.
    assert ("127.0.0.1", "16571") in destinations(lab["tmp"] / "inlet.strace")


def test_the_inlet_resolves_the_streams_with_their_layouts(lab):
    got = lab["got"]
    for name, sid in lab["sources"].items():
        assert got[sid]["resolved_at"] is not None, f"{name} ({sid}) was never resolved"
    pose_header = got[lab["sources"]["pose"]]["headers"][0]
    labels = re.findall(r"<label>([^<]+)</label>", pose_header)
    joints = re.findall(r"<joint>\s*<name>([^<]+)</name>", pose_header)
    assert labels[:len(POSE_HEAD)] == POSE_HEAD
    assert len(joints) > 10 and labels[len(POSE_HEAD):] == [f"{j}_{a}" for j in joints for a in ["qx", "qy", "qz", "qw"]]
    assert "<type>MoCap</type>" in pose_header and "<channel_format>float32</channel_format>" in pose_header
    assert "<unit>metres</unit>" in pose_header
    input_header = got[lab["sources"]["input"]]["headers"][0]
    assert re.findall(r"<label>([^<]+)</label>", input_header)[:3] == ["input_seq", "fresh", "left_x"]
    assert "<type>Markers</type>" in got[lab["sources"]["markers"]]["headers"][0]


def test_poses_arrive_at_the_tick_rate_stamped_as_the_recording_says(lab):
    db, got = lab["db"], lab["got"][lab["sources"]["pose"]]
    sessions = sessions_of(db, lab["walker"])
    assert len(sessions) == 2, "one walking session per server run"
    stamps = np.array(got["timestamps"])
    samples = np.array(got["samples"], dtype=np.float32)
    for s in sessions:
        frames = frames_of(db, s)
        assert all(f["lsl_time_s"] is not None for f in frames), "every frame has its LSL clock reading"
        lsl = np.array([f["lsl_time_s"] for f in frames])
        # An inlet gets the samples pushed after it connected (or reconnected, after the restart):
        # from its first one on, every recorded frame, stamped with the recorded LSL reading.
        inside = np.flatnonzero((stamps >= lsl[0] - 1e-3) & (stamps <= lsl[-1] + 1e-3))
        assert len(inside) >= 15, f"session {s}: {len(inside)} of {len(frames)} poses"
        expected = [f for f in frames if f["lsl_time_s"] >= stamps[inside[0]] - 1e-3]
        missing = sorted({f["tick"] for f in expected} - {int(samples[i][0]) for i in inside})
        assert not missing, f"session {s}: poses of ticks {missing} went missing after the inlet connected"
        for i, frame in zip(inside, expected):
            assert abs(stamps[i] - frame["lsl_time_s"]) < 1e-3
            assert samples[i][0] == frame["tick"]
            assert samples[i][1] == np.float32(frame["root_x"]) and samples[i][3] == np.float32(frame["root_z"])
        print(f"session {s}: inlet from tick {expected[0]['tick']} ({expected[0]['lsl_time_s'] - lsl[0]:.2f} s "
              f"after the session's first pose), {len(inside)} poses")
        # The tick rate: 30 Hz (a realtime session's poses come one per tick; a loaded machine's
        # ticks run late by a few ms).
        assert abs(np.median(np.diff(stamps[inside])) - 1 / 30) < 0.005, np.median(np.diff(stamps[inside]))
        # Stamped when the server stepped the pose: a constant offset from its recorded server time
        # (integer ms, so within 1 ms plus the step's own time).
        offset = lsl - np.array([f["server_time_ms"] for f in frames]) / 1e3
        assert offset.max() - offset.min() < 2e-3, offset.max() - offset.min()


def test_markers_carry_the_task_and_the_streams_come_back_after_a_restart(lab):
    db, got = lab["db"], lab["got"]
    markers = [json.loads(s[0]) for s in got[lab["sources"]["markers"]]["samples"]]
    walks = sessions_of(db, lab["walker"])
    (task,) = sessions_of(db, lab["player"])
    starts = [m["session"] for m in markers if m["event"] == "session_start"]
    # The marker inlet opened on the first server got the second server's markers too.
    assert walks[0] in starts and walks[1] in starts and task in starts
    ends = {m["session"]: m["reason"] for m in markers if m["event"] == "session_end"}
    assert set(ends) >= {*walks, task}
    marks = [(m["label"], m["data"]) for m in markers if m["event"] == "mark" and m["session"] == task]
    assert marks == marks_of(db, task)
    labels = [label for label, _ in marks]
    assert "task:stage_start" in labels and "task:stage_end" in labels
    stage_end = dict(marks)["task:stage_end"]
    assert stage_end["stage"] == "s1" and stage_end, stage_end
    # (The pose inlet's recovery onto the restarted server's session is checked with the poses.)
    assert f"<session_id>{walks[0]}</session_id>" in got[lab["sources"]["pose"]]["headers"][0]
    assert got[lab["sources"]["task_pose"]]["timestamps"], "the task session's poses"


def test_the_xdf_export_holds_what_the_recording_holds(lab):
    import pyxdf

    db, tmp = lab["db"], lab["tmp"]
    (task,) = sessions_of(db, lab["player"])
    out = tmp / "task.xdf"
    subprocess.run([str(SERVER), "recordings", "export", "--db", str(db), "--session", task, "--format", "xdf",
                    "--out", str(out)], check=True, capture_output=True, timeout=60)
    streams, header = pyxdf.load_xdf(str(out), dejitter_timestamps=False)
    assert header["info"]["version"] == ["1.0"]
    by_type = {s["info"]["type"][0]: s for s in streams}
    frames = frames_of(db, task)
    pose, inputs, markers = by_type["MoCap"], by_type["TouchWalkerInput"], by_type["Markers"]
    assert len(pose["time_stamps"]) == len(frames) == len(inputs["time_stamps"])
    assert np.array_equal(pose["time_stamps"], [f["lsl_time_s"] for f in frames])
    assert np.array_equal(pose["time_series"][:, 0], [f["tick"] for f in frames])
    assert np.array_equal(pose["time_series"][:, 1], np.float32([f["root_x"] for f in frames]))
    assert np.array_equal(pose["time_series"][:, 6], np.float32([f["heading_rad"] for f in frames]))
    assert int(pose["footer"]["info"]["sample_count"][0]) == len(frames)
    seq = inputs["time_series"][:, 0]
    fresh = [not f["reused"] for f in frames]
    assert np.array_equal(np.isnan(seq), np.logical_not(fresh))
    live = lab["got"][lab["sources"]["task_pose"]]
    # The live inlet saw the same poses with the same timestamps (from when it connected).
    assert len(live["timestamps"]) >= 30
    assert np.array_equal(live["timestamps"], pose["time_stamps"][-len(live["timestamps"]):])
    marks = [json.loads(m[0]) for m in markers["time_series"]]
    assert [(m["label"], m["data"]) for m in marks if m["event"] == "mark"] == marks_of(db, task)
    assert marks[0]["event"] == "session_start" and marks[-1]["event"] == "session_end"


def test_the_xdf_export_loads_into_mne_with_the_marks_as_annotations(lab):
    """pyxdf -> mne.io.RawArray of the pose channels (labels from the stream's description) and
    the markers as mne.Annotations: the values are the recording's, each mark's onset is its
    recorded server time on the lab clock, from the first pose."""
    import mne
    import pyxdf

    db, tmp = lab["db"], lab["tmp"]
    (task,) = sessions_of(db, lab["player"])
    out = tmp / "task-mne.xdf"
    subprocess.run([str(SERVER), "recordings", "export", "--db", str(db), "--session", task, "--format", "xdf",
                    "--out", str(out)], check=True, capture_output=True, timeout=60)
    streams, _ = pyxdf.load_xdf(str(out), dejitter_timestamps=False)
    by_type = {s["info"]["type"][0]: s for s in streams}
    pose, markers = by_type["MoCap"], by_type["Markers"]
    labels = [c["label"][0] for c in pose["info"]["desc"][0]["channels"][0]["channel"]]
    stamps = pose["time_stamps"]
    # MNE wants a regular rate: a lockstep session's is its mean step rate (a realtime one's 30 Hz).
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    raw = mne.io.RawArray(pose["time_series"].T.astype(np.float64),
                          mne.create_info(labels, rate, ch_types="misc"), verbose="error")
    texts = [json.loads(m[0]) for m in markers["time_series"]]
    annotations = mne.Annotations(markers["time_stamps"] - stamps[0], 0.0, [m.get("label") or m["event"] for m in texts])

    frames = frames_of(db, task)
    assert raw.ch_names[:len(POSE_HEAD)] == POSE_HEAD and len(raw.ch_names) == pose["time_series"].shape[1]
    assert np.array_equal(raw.get_data(picks=["tick"])[0], [f["tick"] for f in frames])
    assert np.array_equal(raw.get_data(picks=["root_x"])[0], np.float32([f["root_x"] for f in frames]))
    # Each mark's onset is its recorded time (server ms) on the LSL clock, from the first pose
    # (the export's offset from server to LSL clock: the upper median over the frames).
    differences = sorted(f["lsl_time_s"] - f["server_time_ms"] / 1e3 for f in frames)
    lsl_from_server = differences[len(differences) // 2]
    with sqlite3.connect(db) as c:
        marks = c.execute("SELECT label, time_ms FROM events WHERE session_id = ? AND kind = 'mark' "
                          "ORDER BY time_ms, event_id", (task,)).fetchall()
    expected = [(label, t / 1e3 + lsl_from_server - frames[0]["lsl_time_s"]) for label, t in marks]
    got = [(a["description"], a["onset"]) for a in annotations if a["description"].startswith("task:")]
    assert [g[0] for g in got] == [e[0] for e in expected] and "task:stage_start" in [g[0] for g in got]
    assert np.allclose([g[1] for g in got], [e[1] for e in expected], atol=1e-6)
    # On the Raw, MNE keeps the annotations within the data, at their onsets (a lockstep stage's
    # start mark comes a few ms before its first step, its end mark a few after its last).
    raw.set_annotations(annotations, verbose="error")
    onset_of = dict(zip(annotations.description, annotations.onset))
    inside = [d for o, d in zip(annotations.onset, annotations.description) if 0 <= o <= stamps[-1] - stamps[0]]
    assert set(inside) <= set(raw.annotations.description)
    # MNE keeps an onset past the last sample (within the Raw's last sample period) rounded to
    # the microsecond: equal to that.
    assert all(0 <= o and abs(o - onset_of[d]) <= 1e-6 for o, d in zip(raw.annotations.onset, raw.annotations.description))


def test_touches_are_on_the_lab_clock_by_the_recorded_clock_offsets(lab):
    """The walking bot answered clock probes: its session has clock estimates (a loopback round
    trip), the live marker stream carried them, and the XDF export's touch stream, mapped by pyxdf
    through its clock offsets, puts every input on the lab clock just before the pose that
    applied it."""
    import pyxdf

    db, tmp = lab["db"], lab["tmp"]
    walk = sessions_of(db, lab["walker"])[0]
    with sqlite3.connect(db) as c:
        clocks = c.execute("SELECT offset_ms, uncertainty_ms, probes FROM clock_offsets WHERE session_id = ? "
                           "ORDER BY server_time_ms", (walk,)).fetchall()
    assert clocks, "the walking bot's session has clock estimates"
    assert all(u < 5 and n >= 1 for _, u, n in clocks), clocks
    markers = [json.loads(s[0]) for s in lab["got"][lab["sources"]["markers"]]["samples"]]
    live = [m for m in markers if m["event"] == "clock_offset" and m["session"] == walk]
    assert [round(m["offset_ms"], 6) for m in live] == [round(o, 6) for o, _, _ in clocks]
    listed = json.loads(subprocess.run([str(SERVER), "recordings", "list", "--db", str(db), "--json"], check=True,
                                       capture_output=True, timeout=60).stdout)
    (row,) = [s for s in listed if s["session_id"] == walk]
    assert row["clock_uncertainty_ms"] == min(u for _, u, _ in clocks)

    out = tmp / "walk.xdf"
    subprocess.run([str(SERVER), "recordings", "export", "--db", str(db), "--session", walk, "--format", "xdf",
                    "--out", str(out)], check=True, capture_output=True, timeout=60)
    streams, _ = pyxdf.load_xdf(str(out), dejitter_timestamps=False)
    by_type = {s["info"]["type"][0]: s for s in streams}
    touches = by_type["TouchWalkerTouch"]
    frames = frames_of(db, walk)
    applied = {}
    for f in frames:
        if not f["reused"] and f["input_seq"] is not None:
            applied.setdefault(f["input_seq"], f)
    seqs = touches["time_series"][:, 0].astype(int)
    assert len(seqs) == len(applied) and set(seqs) == set(applied)
    # On the lab clock: each input was sampled before the step that applied it, and not long before
    # (the realtime playout buffer holds it a few ticks).
    lead = np.array([applied[s]["lsl_time_s"] - t for s, t in zip(seqs, touches["time_stamps"])])
    assert lead.min() > -0.005 and lead.max() < 0.5, (lead.min(), lead.max())
    raw = np.array([applied[s]["client_time_ms"] / 1e3 for s in seqs])
    assert not np.allclose(raw, touches["time_stamps"]), "the tablet's own clock was mapped"


def test_study_steps_are_markers_with_participant_and_condition(tmp_path):
    """With a study and LSL on, the experimenter's start and advance put each step's start and end
    on the marker stream, with the participant, the step's kind and condition, at the times the
    recording's study_steps has."""
    import urllib.request

    instance = f"lsl-study-{os.getpid()}"
    db = tmp_path / "study.db"
    source = f"touchwalker/{instance}/markers"
    stop, got_path = tmp_path / "stop", tmp_path / "inlet.json"
    inlet = subprocess.Popen([sys.executable, str(INLET), str(got_path), str(stop), source],
                             env={**os.environ, "LSLAPICFG": str(CONFIG)}, stdout=subprocess.PIPE, text=True)
    server = Server(tmp_path, env={"TOUCHWALKER_LSL": "true", "TOUCHWALKER_INSTANCE": instance,
                                   "TOUCHWALKER_RECORD": str(db), "TOUCHWALKER_STUDY": "studies/example.toml",
                                   "ORT_DISABLE_TELEMETRY": "1"})
    try:
        assert inlet.stdout.readline().strip() == f"subscribed {source}"
        label = f"P-lsl-{os.getpid()}"

        def post(path, body=None):
            data = json.dumps(body).encode() if body is not None else b""
            request = urllib.request.Request(f"http://{server.address}/study/api/{path}", data=data, method="POST",
                                             headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(request, timeout=10) as response:
                return json.loads(response.read())

        post("participants", {"label": label})
        post(f"participants/{label}/start")
        post(f"participants/{label}/advance")
        time.sleep(0.5)
        stop.touch()
        inlet.wait(30)
    finally:
        if inlet.poll() is None:
            inlet.kill()
        assert server.stop() == 0, server.log_text()
    markers = [json.loads(s[0]) for s in json.loads(got_path.read_text())[source]["samples"]]
    steps = [m for m in markers if m["event"].startswith("study_step")]
    assert [(m["event"], m["step_index"]) for m in steps] == [
        ("study_step_start", 0), ("study_step_end", 0), ("study_step_start", 1)], steps
    with sqlite3.connect(db) as c:
        rows = c.execute("SELECT step_index, kind, condition, started_ms, ended_ms FROM study_steps "
                         "WHERE participant = ? ORDER BY step_index", (label,)).fetchall()
    assert all(m["participant"] == label and m["session"] is None for m in steps)
    assert (steps[0]["kind"], steps[0]["condition"], steps[0]["server_time_ms"]) == (rows[0][1], rows[0][2], rows[0][3])
    assert steps[1]["server_time_ms"] == rows[0][4] and steps[2]["server_time_ms"] == rows[1][3]
    assert steps[2]["kind"] == rows[1][1] and len(steps[0]["order"]) == 2


def test_lsl_on_without_the_library_is_refused_at_start(tmp_path):
    server = Server(tmp_path, env={"TOUCHWALKER_LSL": "true", "TOUCHWALKER_LSL_LIB": str(tmp_path / "nope.so"),
                                   "TOUCHWALKER_RECORD": "off"}, wait=False)
    code = server.process.wait(60)
    server.reader.join(5)
    assert code != 0
    assert f"liblsl was not found (looked in {tmp_path / 'nope.so'})" in server.log_text(), server.log_text()


class TracedServer(Server):
    """The harness's server, run under strace (see `traced`); stopping it stops the server itself
    (strace would only detach on SIGTERM), and strace exits with the server's status."""

    def __init__(self, tmp: Path, log: Path, env: dict):
        wrapper = tmp / f"traced-{log.stem}.sh"
        command = " ".join(f"'{part}'" for part in traced([str(SERVER)], log))
        wrapper.write_text(f'#!/bin/sh\nexec {command} "$@"\n')
        wrapper.chmod(0o755)
        harness.SERVER = wrapper
        try:
            super().__init__(tmp, env=env)
        finally:
            harness.SERVER = SERVER

    def stop(self, timeout=20) -> int:
        children = Path(f"/proc/{self.process.pid}/task/{self.process.pid}/children")
        if STRACE and self.process.poll() is None and children.exists():
            for pid in children.read_text().split():
                os.kill(int(pid), 15)
        return super().stop(timeout)
