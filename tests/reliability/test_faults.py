"""Fault tests (issue 20): the real server with the shipped model, as a process, under what goes
wrong in a lab — a model file missing or corrupt, SIGKILL mid-recording, clients dropping and
resuming by the hundred, a reader that never reads, a client that floods, a full disk and a
read-only recording, PostgreSQL going away and coming back, and the process clock jumping (the
server stopped and continued). Each says what the promise is (docs/reliability.md).
"""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402
from harness import Client, Server, run_bot, start_bot, stop_leftover_servers, wait_for  # noqa: E402,F401


@pytest.fixture
def tmp(tmp_path):
    return tmp_path


def assert_walked(report):
    """The bot's sessions walked on through the fault: no errors, no dropped connection, and their
    poses kept coming. The bounds leave room for this machine being shared (other builds and
    browsers delay ticks: these walks measured pose ratios of 0.91 to 0.99 here at load averages
    of 10 to 16 on 2 cores); a session stalled for two seconds of a 14 s walk would miss them."""
    poses = sum(s["poses"] for s in report["per_session"])
    assert report["errors"] == 0, [s["error_messages"] for s in report["per_session"] if s["errors"]][:2]
    assert report["reconnects"] == 0, "a session lost its connection"
    assert report["pose_ratio"] > 0.85, f"pose ratio {report['pose_ratio']}"
    assert report["missed_ticks"] <= 0.05 * poses, f"{report['missed_ticks']} ticks missed of {poses}"


def test_a_missing_or_corrupt_model_is_a_clear_error_before_listening(tmp):
    missing = tmp / "nowhere" / "motionnet.onnx"
    corrupt = tmp / "motionnet.onnx"
    sidecar = harness.ROOT / "models" / "motionnet.json"
    corrupt.write_bytes(b"\x08\x07 this is not an ONNX model " * 40)
    (tmp / "motionnet.json").write_text(sidecar.read_text())
    for model, named in [(missing, "nowhere"), (corrupt, str(corrupt))]:
        started = time.monotonic()
        result = subprocess.run([str(harness.SERVER), "serve", "--listen", "127.0.0.1:0", "--no-record",
                                 "--model", str(model)], cwd=harness.ROOT, capture_output=True, text=True,
                                timeout=60, env={**os.environ, "NO_COLOR": "1"})
        assert result.returncode != 0, f"{model}: the server started"
        assert "listening" not in result.stderr, f"{model}: it listened before failing:\n{result.stderr}"
        assert named in result.stderr, f"the error does not name {named}:\n{result.stderr}"
        assert time.monotonic() - started < 30


def test_sigkill_mid_recording_loses_at_most_a_second_and_the_file_opens(tmp):
    db = tmp / "killed.db"
    server = Server(tmp, "--record", str(db))
    bot, report_path = start_bot(server.url(), 20, 30.0, tmp, "--ramp-secs", "1")
    time.sleep(8.0)
    killed_at = time.monotonic()
    server.process.send_signal(signal.SIGKILL)
    server.process.wait(10)
    # The bot's sessions try to resume, give up, and write their report.
    bot.wait(120)
    report = json.loads(report_path.read_text())
    connection = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    assert connection.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    lost_per_session = []
    for session in report["per_session"]:
        assert session["session_id"], session["error_messages"]
        recorded = {t for (t,) in connection.execute("SELECT tick FROM frames WHERE session_id = ?",
                                                     (session["session_id"],))}
        received = [t for first, last in session["tick_ranges"] for t in range(first, last + 1)]
        assert received, "every session walked before the kill"
        newest = max(received)
        missing = [t for t in received if t not in recorded]
        # At 30 Hz, a second is 30 ticks: only poses of the last second may be missing.
        assert all(t > newest - 30 for t in missing), f"{session['session_id']}: lost {missing[:5]}... of {newest}"
        lost_per_session.append(len(missing))
    print(f"SIGKILL after {killed_at:.0f}: {len(lost_per_session)} sessions, poses received but not recorded: "
          f"max {max(lost_per_session)}, total {sum(lost_per_session)}")


def test_a_hundred_clients_drop_and_resume_three_times(tmp):
    server = Server(tmp, "--no-record", "--max-sessions", "120")
    clients = []
    for i in range(100):
        client = Client(server.url())
        hello = client.hello(participant=f"drop-{i}")
        assert hello["type"] == "hello", hello
        clients.append((client, hello["session_id"], hello["resume_token"], hello["pose"]["tick"]))
    for round_ in range(3):
        for client, *_ in clients:
            client.abort()
        time.sleep(0.5)
        resumed = []
        for client, session_id, token, tick in clients:
            again = Client(server.url())
            hello = again.hello(resume_token=token)
            assert hello["type"] == "hello" and hello["resumed"], f"round {round_}: {hello}"
            assert hello["session_id"] == session_id
            assert hello["pose"]["tick"] >= tick, "the session went on from where it was"
            resumed.append((again, session_id, hello["resume_token"], hello["pose"]["tick"]))
        clients = resumed
    counts = server.health()
    assert counts["sessions"] == 100 and counts["status"] == "ok", counts
    # After all that, one of them still walks: poses keep coming and inputs are applied.
    client, *_ = clients[0]
    client.send_json({"type": "input", "seq": 1_000, "client_time_ms": 1.0, "left": [0.1, 0.2], "right": None})
    poses = [m for m in (client.next_json() for _ in range(60)) if m["type"] == "pose"]
    assert any(p.get("input_seq") == 1_000 for p in poses), "the resumed session applies inputs"
    for client, *_ in clients:
        client.abort()
    assert server.stop() == 0


def test_a_reader_that_never_reads_costs_bounded_memory_and_slows_no_one(tmp):
    server = Server(tmp, "--no-record", env={"TOUCHWALKER_HEARTBEAT_SECS": "1", "TOUCHWALKER_IDLE_TIMEOUT_SECS": "4"})
    stalled = Client(server.url(), rcvbuf=4096)
    hello = stalled.hello(participant="never-reads")
    assert hello["type"] == "hello"
    # It walks (so the server steps it and has poses for it) but never reads one.
    stop = threading.Event()

    def walk():
        frame = 0
        while not stop.wait(1 / 30):
            frame += 1
            left, right = harness.finger_walk(frame)
            stalled.send_json({"type": "input", "seq": frame, "client_time_ms": frame * 33.3, "left": left,
                               "right": right})

    walker = threading.Thread(target=walk, daemon=True)
    walker.start()
    time.sleep(2.0)
    before = server.rss_kb()
    report = run_bot(server.url(), 4, 8.0, tmp)
    grown_kb = server.rss_kb() - before
    dropped = server.metric("touchwalker_dropped_poses_total")
    stop.set()
    walker.join(5)
    assert_walked(report)
    assert dropped > 100, f"only {dropped} poses replaced: the stalled reader's are not being dropped"
    assert grown_kb < 20 * 1024, f"the server grew {grown_kb} kB beside a reader that never reads"
    # Now silent too (it never answers pings): the idle timeout ends its connection.
    wait_for(lambda: server.metric('touchwalker_sessions{state="connected"}') == 0
             and server.metric('touchwalker_sessions{state="detached"}') == 1, 30,
             "the idle timeout to close the stalled connection (its session kept for resume)")
    stalled.abort()
    print(f"never reads: {dropped:.0f} of its poses replaced; the server grew {grown_kb} kB while 4 bots walked")


def test_a_flooding_client_gets_refusals_and_slows_no_one(tmp):
    server = Server(tmp, "--no-record")
    flooder = Client(server.url())
    assert flooder.hello(participant="flood")["type"] == "hello"
    stop = threading.Event()
    sent = [0]

    def flood():
        seq = 0
        junk = ["{not json", json.dumps({"type": "input", "seq": 1, "client_time_ms": "x"}),
                json.dumps({"type": "mark", "label": "x" * 200}), "[" * 10_000]
        try:
            while not stop.is_set():
                seq += 1
                flooder.send_json({"type": "input", "seq": seq, "client_time_ms": seq, "left": [0.1, 0.3],
                                   "right": None})
                if seq % 50 == 0:
                    flooder.send_text(junk[seq // 50 % len(junk)])
                sent[0] += 1
        except OSError:
            pass

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    before = server.rss_kb()
    report = run_bot(server.url(), 4, 8.0, tmp)
    stop.set()
    thread.join(10)
    assert sent[0] > 5_000, f"the flood sent only {sent[0]} messages"
    assert_walked(report)
    grown_kb = server.rss_kb() - before
    assert grown_kb < 20 * 1024, f"the server grew {grown_kb} kB under a flood of {sent[0]} messages"
    assert server.health()["status"] == "ok"
    flooder.abort()
    print(f"flood: {sent[0]} messages sent while 4 bots walked; server grew {grown_kb} kB")


@pytest.fixture
def small_disk(tmp):
    """A 16 MiB tmpfs (needs root, as the lab machine's CI has); unmounted after."""
    mount = tmp / "disk"
    mount.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mount)], capture_output=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {result.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)])


def recording_recovers(server, bot, report_path, fault, heal):
    """Walks 4 bots; `fault()` the disk after 3 s; checks health degrades while every session goes
    on; `heal()`; checks recording works again. The bot report."""
    time.sleep(3.0)
    fault()
    degraded = wait_for(lambda: (h := server.health())["status"] == "degraded" and h, 15, "health to say degraded")
    assert "recording write failed" in degraded["recording"], degraded
    time.sleep(2.0)
    heal()
    wait_for(lambda: server.health()["status"] == "ok", 20, "the recording to work again")
    bot.wait(60)
    report = json.loads(report_path.read_text())
    assert_walked(report)
    return report, degraded


def frames_lost(db: Path) -> tuple[int, int]:
    connection = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    lost = connection.execute("SELECT SUM(frames_lost) FROM sessions").fetchone()[0] or 0
    frames = connection.execute("SELECT COUNT(*) FROM frames").fetchone()[0]
    return frames, lost


def test_a_full_disk_degrades_the_recording_and_sessions_go_on(tmp, small_disk):
    db = small_disk / "full.db"
    server = Server(tmp, "--record", str(db))
    bot, report_path = start_bot(server.url(), 4, 14.0, tmp)
    filler = small_disk / "filler"

    def fill():
        # Unbuffered: a buffered file keeps what a short write left over and raises ENOSPC again
        # when it is closed, after the disk is already full.
        with open(filler, "wb", buffering=0) as f:
            try:
                while True:
                    f.write(b"\0" * 65536)
            except OSError:
                pass

    report, degraded = recording_recovers(server, bot, report_path, fill, filler.unlink)
    assert server.stop() == 0
    frames, lost = frames_lost(db)
    assert lost > 0 and frames > 0, (frames, lost)
    assert server.log_text().count("recording write failed") == 1, "the error is logged once"
    print(f"full disk: {frames} frames recorded, {lost} counted lost; health said: {degraded['recording']}")


def test_a_read_only_recording_degrades_and_recovers(tmp):
    """The recording files turned immutable mid-run (`chattr +i`, which holds even for root and for
    files already open), then writable again."""
    db = tmp / "ro.db"
    server = Server(tmp, "--record", str(db))
    files = [str(db), f"{db}-wal"]
    probe = subprocess.run(["chattr", "+i", str(db)], capture_output=True, text=True)
    if probe.returncode != 0:
        server.stop()
        pytest.skip(f"chattr +i does not work here: {probe.stderr.strip()}")
    subprocess.run(["chattr", "-i", str(db)], check=True)
    bot, report_path = start_bot(server.url(), 4, 14.0, tmp)

    def attribute(flag):
        return lambda: subprocess.run(["chattr", flag, *files], check=True)

    try:
        report, degraded = recording_recovers(server, bot, report_path, attribute("+i"), attribute("-i"))
    finally:
        subprocess.run(["chattr", "-i", *files], capture_output=True)
    assert server.stop() == 0
    frames, lost = frames_lost(db)
    assert lost > 0 and frames > 0, (frames, lost)
    print(f"read-only: {frames} frames recorded, {lost} counted lost; health said: {degraded['recording']}")


def test_postgres_unreachable_at_start_is_a_clear_error(tmp):
    url = f"postgres://touchwalker@127.0.0.1:{harness.free_port()}/postgres"
    result = subprocess.run([str(harness.SERVER), "serve", "--listen", "127.0.0.1:0", "--record", url],
                            cwd=harness.ROOT, capture_output=True, text=True, timeout=60,
                            env={**os.environ, "NO_COLOR": "1"})
    assert result.returncode != 0 and "listening" not in result.stderr
    assert "cannot open the recording" in result.stderr and "127.0.0.1" in result.stderr, result.stderr


def test_postgres_going_away_and_coming_back(tmp, postgres):
    server = Server(tmp, "--record", postgres.url)
    bot, report_path = start_bot(server.url(), 4, 16.0, tmp)
    report, degraded = recording_recovers(server, bot, report_path, lambda: postgres.stop("immediate"),
                                           postgres.start)
    assert server.stop() == 0
    frames = int(postgres.query("SELECT COUNT(*) FROM frames"))
    lost = int(postgres.query("SELECT COALESCE(SUM(frames_lost), 0) FROM sessions"))
    ended = postgres.query("SELECT COUNT(*) FROM sessions WHERE ended_ms IS NOT NULL")
    assert frames > 0 and lost > 0, (frames, lost)
    assert ended == "4", "every session's end was written after the database came back"
    print(f"PostgreSQL away and back: {frames} frames recorded, {lost} counted lost; health said: "
          f"{degraded['recording']}")


def test_a_clock_jump_neither_bursts_nor_stalls_the_ticks(tmp):
    """SIGSTOP for 3 s then SIGCONT: the process's monotonic clock jumps 3 s ahead at once (as
    after a VM pause). The tick loop must not run the missed 90 ticks in a burst, nor stall."""
    server = Server(tmp, "--no-record")
    client = Client(server.url())
    assert client.hello(participant="clock")["type"] == "hello"
    arrivals = []
    done = threading.Event()

    def read():
        while not done.is_set():
            try:
                message = client.next_json()
            except OSError:
                if done.is_set():
                    return  # the test closed the socket under it
                raise
            if message["type"] == "pose":
                arrivals.append((time.monotonic(), message["tick"]))

    def walk():
        frame = 0
        while not done.wait(1 / 30):
            frame += 1
            left, right = harness.finger_walk(frame)
            client.send_json({"type": "input", "seq": frame, "client_time_ms": frame * 33.3, "left": left,
                              "right": right})

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    threading.Thread(target=walk, daemon=True).start()
    time.sleep(2.0)
    server.process.send_signal(signal.SIGSTOP)
    time.sleep(3.0)
    resumed_at = time.monotonic()
    server.process.send_signal(signal.SIGCONT)
    time.sleep(3.0)
    done.set()
    after = [(t, tick) for t, tick in arrivals if t >= resumed_at]
    first_second = [a for a in after if a[0] < resumed_at + 1.0]
    last_two = [a for a in after if a[0] >= resumed_at + 1.0]
    assert len(first_second) <= 40, f"{len(first_second)} poses in the second after the jump: a burst"
    assert len(first_second) >= 15, f"{len(first_second)} poses in the second after the jump: a stall"
    assert 50 <= len(last_two) <= 70, f"{len(last_two)} poses in the 2 s after: not back at 30 Hz"
    ticks = [tick for _, tick in after]
    assert ticks == sorted(ticks), "ticks still increase"
    assert server.metric("touchwalker_ticks_skipped_total") > 0, "the missed ticks are counted as skipped"
    client.abort()
    print(f"clock jump: {len(first_second)} poses in the first second after a 3 s stop, {len(last_two)} in the 2 s "
          f"after; {server.metric('touchwalker_ticks_skipped_total'):.0f} ticks counted skipped")


def test_short_soak_records_every_frame_with_flat_memory_and_steady_ticks(tmp):
    """The soak (scripts/soak.py) for one minute at 10 sessions; the long one is documented."""
    out = tmp / "soak"
    result = subprocess.run([sys.executable, str(harness.ROOT / "scripts" / "soak.py"), "--sessions", "10",
                             "--minutes", "1", "--warmup-secs", "15", "--max-growth", "0.10", "--out", str(out)],
                            cwd=harness.ROOT, capture_output=True, text=True, timeout=300)
    print(result.stdout)
    summary = json.loads((out / "soak.json").read_text())
    assert summary["recording"]["received_not_recorded"] == 0, summary["recording"]
    assert summary["recording"]["frames_lost"] == 0 and summary["recording"]["sessions_mismatched"] == 0
    assert summary["recording"]["poses_received"] > 10 * 55 * 30 * 0.5, "the sessions walked"
    assert summary["recording"]["integrity_check"] == "ok"
    assert summary["sessions_opened"] == 10
    assert summary["memory"]["growth"] < 0.10, summary["memory"]
    # Timing on a shared machine: held within a tolerance here; the long soak's figures are in
    # docs/reliability.md with their exact counts.
    ticks = summary["ticks"]
    assert ticks["skipped"] <= 0.05 * ticks["run"] and ticks["errors"] == 0, ticks
