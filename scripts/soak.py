#!/usr/bin/env python3
"""The soak test: the real server with the shipped model recording to SQLite, many realtime bot
sessions walking for a long time, then three checks:
- every pose each bot session received is in the recording (every tick of its received runs,
  and the same root positions, bit for bit: the bot's sum of their f32 bit patterns), and no
  session counts frames lost;
- the server's resident memory stayed flat: the median of the last tenth of the run is within
  --max-growth (5 %) of the median of the tenth after the warm-up;
- tick timing held: over the run, p99 tick duration within one period (33.3 ms), and at most
  --max-skipped (0.1 %) of ticks skipped and of poses missed by clients (a shared machine can
  delay a tick for reasons of its own; the exact counts are reported).
Prints a progress line every --every seconds, a summary, and writes build/soak/soak.json (and a
memory plot with --plot).

    python3 scripts/soak.py --sessions 100 --minutes 30 --plot docs/images/soak-100x30min.png
    python3 scripts/soak.py --sessions 10 --minutes 1      # the short one (tests/reliability)

Needs the release binaries (`cargo build --release -p touchwalker-server -p touchwalker-client`)
and ONNX Runtime in .ort/lib (scripts/setup.sh). Exits 1 when a check fails.
"""

import argparse
import json
import os
import re
import signal
import sqlite3
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release"
SERVER = Path(os.environ.get("TOUCHWALKER_SERVER", TARGET / "touchwalker-server"))
BOT = SERVER.parent / "touchwalker-client"
PERIOD_MS = 1000.0 / 30.0


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


def scrape(address: str) -> dict:
    """Tick histogram (bound -> cumulative count), skipped ticks, from /metrics."""
    text = urllib.request.urlopen(f"http://{address}/metrics", timeout=10).read().decode()
    buckets = {}
    for bound, count in re.findall(r'touchwalker_tick_duration_seconds_bucket\{le="([^"]+)"\} (\d+)', text):
        buckets[float("inf") if bound == "+Inf" else float(bound)] = int(count)
    skipped = re.search(r"touchwalker_ticks_skipped_total (\d+)", text)
    return {"buckets": buckets, "skipped": int(skipped.group(1)) if skipped else 0}


def p99_bound_ms(before: dict, after: dict):
    """The histogram bound (ms) the 99th percentile tick of the interval lies under."""
    bounds = sorted(after["buckets"])
    counts = [after["buckets"][b] - before["buckets"].get(b, 0) for b in bounds]
    total = counts[-1] if counts else 0
    if total == 0:
        return None
    for bound, count in zip(bounds, counts):
        if count >= 0.99 * total:
            return bound * 1e3
    return None


def f32_bits(value: float) -> int:
    return struct.unpack("<I", struct.pack("<f", value))[0]


def check_recording(db: Path, report: dict) -> dict:
    """Every received tick of every session in the recording, the same root x, nothing lost."""
    connection = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    missing, mismatched, received, recorded = 0, 0, 0, 0
    problems = []
    for session in report["per_session"]:
        sid = session["session_id"]
        if not sid:
            problems.append(f"session {session['index']} never opened: {session['error_messages'][:1]}")
            continue
        rows = dict(connection.execute("SELECT tick, root_x FROM frames WHERE session_id = ?", (sid,)))
        recorded += len(rows)
        bits = 0
        for first, last in session["tick_ranges"]:
            for tick in range(first, last + 1):
                received += 1
                if tick not in rows:
                    missing += 1
                else:
                    bits = (bits + f32_bits(rows[tick])) % (1 << 64)
        if bits != session["root_x_bits_sum"]:
            mismatched += 1
            problems.append(f"session {sid}: recorded root positions differ from those received")
    lost = connection.execute("SELECT COALESCE(SUM(frames_lost), 0), COALESCE(SUM(events_lost), 0) FROM sessions")
    frames_lost, events_lost = lost.fetchone()
    integrity = connection.execute("PRAGMA integrity_check").fetchone()[0]
    connection.close()
    return {"poses_received": received, "frames_recorded": recorded, "received_not_recorded": missing,
            "sessions_mismatched": mismatched, "frames_lost": frames_lost, "events_lost": events_lost,
            "integrity_check": integrity, "problems": problems[:10]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=100)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--warmup-secs", type=float, default=None, help="default: a tenth of the run, 10 to 120 s")
    ap.add_argument("--max-growth", type=float, default=0.05, help="largest allowed RSS growth (fraction)")
    ap.add_argument("--max-skipped", type=float, default=0.001,
                    help="largest allowed fraction of ticks skipped (and of poses clients missed); the machine "
                         "may be shared")
    ap.add_argument("--every", type=float, default=5.0, help="seconds between memory samples")
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "soak")
    ap.add_argument("--plot", type=Path, help="write the memory and tick plot here (PNG)")
    args = ap.parse_args()
    for binary in (SERVER, BOT):
        if not binary.exists():
            print(f"soak: {binary} is missing: cargo build --release -p touchwalker-server -p touchwalker-client",
                  file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    seconds = args.minutes * 60.0
    ramp = min(5.0, args.sessions / 20.0)
    warmup = args.warmup_secs if args.warmup_secs is not None else min(120.0, max(10.0, seconds / 10.0))
    work = Path(tempfile.mkdtemp(prefix="touchwalker-soak-"))
    db = work / "soak.db"
    log_path = args.out / "server.log"
    log = open(log_path, "w")
    server = subprocess.Popen(
        [str(SERVER), "serve", "--listen", "127.0.0.1:0", "--record", str(db),
         "--max-sessions", str(args.sessions + 8), "--log-level", "info"],
        cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env={**os.environ, "NO_COLOR": "1"})
    address = None
    for line in server.stderr:
        log.write(line)
        match = re.search(r"address=(\S+)", line)
        if match:
            address = match.group(1)
            break
    if address is None:
        print(f"soak: the server exited before listening; log in {log_path}", file=sys.stderr)
        return 2
    threading.Thread(target=lambda: [log.write(l) for l in server.stderr], daemon=True).start()

    samples = []  # (seconds since start, rss kB, p99 ms of the interval, skipped so far)
    stop = threading.Event()
    start = time.monotonic()

    def sample():
        last = scrape(address)
        while not stop.wait(args.every):
            try:
                now = scrape(address)
                samples.append((time.monotonic() - start, rss_kb(server.pid), p99_bound_ms(last, now), now["skipped"]))
                last = now
            except Exception as e:  # the server went away: the checks will say so
                print(f"soak: sample failed: {e}", file=sys.stderr)
                return

    first = scrape(address)
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    report_path = args.out / "bot.json"
    print(f"soak: {args.sessions} realtime sessions for {args.minutes:g} min against {address}, recording to {db}",
          flush=True)
    bot = subprocess.Popen(
        [str(BOT), "bot", "--url", f"ws://{address}/ws", "--gait", "mixed", "--sessions", str(args.sessions),
         "--seconds", str(seconds), "--ramp-secs", str(ramp), "--json", str(report_path)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    next_line = 60.0
    while bot.poll() is None:
        time.sleep(1.0)
        elapsed = time.monotonic() - start
        if elapsed >= next_line and samples:
            _, rss, p99, skipped = samples[-1]
            print(f"soak: {elapsed / 60:5.1f}/{args.minutes:g} min  server RSS {rss / 1024:.1f} MiB  "
                  f"tick p99 <= {p99} ms  skipped {skipped}", flush=True)
            next_line += 60.0
    last = scrape(address)
    stop.set()
    sampler.join()
    server.send_signal(signal.SIGTERM)
    server.wait(60)
    log.close()
    if bot.returncode != 0 or not report_path.exists():
        print(f"soak: the bot failed (exit {bot.returncode})", file=sys.stderr)
        return 1
    report = json.loads(report_path.read_text())

    recording = check_recording(db, report)
    steady = [s for s in samples if s[0] >= warmup + ramp]
    tenth = max(1, len(steady) // 10)
    base_rss = statistics.median(s[1] for s in steady[:tenth]) if steady else None
    end_rss = statistics.median(s[1] for s in steady[-tenth:]) if steady else None
    growth = (end_rss - base_rss) / base_rss if steady else None
    worst_window_p99 = max((s[2] for s in samples if s[2] is not None), default=None)
    summary = {
        "machine": f"{os.cpu_count()} cores, "
                   + next((l.split(":", 1)[1].strip() for l in Path("/proc/cpuinfo").read_text().splitlines()
                           if l.startswith("model name")), "?") + ", shared with other jobs",
        "sessions": args.sessions, "minutes": args.minutes, "sessions_opened": sum(1 for s in report["per_session"]
                                                                                 if s["session_id"]),
        "recording": recording,
        "memory": {"baseline_rss_mib": base_rss and base_rss / 1024, "end_rss_mib": end_rss and end_rss / 1024,
                   "growth": growth, "peak_rss_mib": max((s[1] for s in samples), default=0) / 1024,
                   "warmup_secs": warmup + ramp},
        "ticks": {"run": last["buckets"].get(float("inf"), 0) - first["buckets"].get(float("inf"), 0),
                  "p99_ms_at_most": p99_bound_ms(first, last), "worst_interval_p99_ms_at_most": worst_window_p99,
                  "skipped": last["skipped"] - first["skipped"], "client_missed_ticks": report["missed_ticks"],
                  "pose_ratio": report["pose_ratio"], "errors": report["errors"],
                  "reconnects": report["reconnects"], "latency_ms": report["latency_ms"]},
        "samples": samples,
    }
    failures = []
    if recording["received_not_recorded"] or recording["sessions_mismatched"] or recording["frames_lost"]:
        failures.append(f"recording: {recording['received_not_recorded']} received poses not recorded, "
                        f"{recording['sessions_mismatched']} sessions differ, {recording['frames_lost']} frames lost")
    if recording["integrity_check"] != "ok":
        failures.append(f"recording integrity_check: {recording['integrity_check']}")
    if summary["sessions_opened"] != args.sessions:
        failures.append(f"only {summary['sessions_opened']} of {args.sessions} sessions opened")
    if growth is None or growth > args.max_growth:
        failures.append(f"memory grew {growth if growth is None else f'{100 * growth:.1f} %'} "
                        f"(limit {100 * args.max_growth:g} %)")
    p99 = summary["ticks"]["p99_ms_at_most"]
    if p99 is None or p99 > PERIOD_MS:
        failures.append(f"tick p99 <= {p99} ms, over one period")
    ticks = summary["ticks"]["run"]
    poses = sum(s["poses"] for s in report["per_session"])
    if summary["ticks"]["skipped"] > args.max_skipped * ticks or report["missed_ticks"] > args.max_skipped * poses:
        failures.append(f"{summary['ticks']['skipped']} of {ticks} ticks skipped, {report['missed_ticks']} of "
                        f"{poses} poses missed by clients (limit {100 * args.max_skipped:g} %)")
    summary["failures"] = failures
    (args.out / "soak.json").write_text(json.dumps(summary, indent=1))
    if args.plot:
        plot(samples, args, warmup + ramp)
    print(f"soak: {summary['sessions_opened']} sessions x {args.minutes:g} min on {summary['machine']}")
    print(f"soak: recording: {recording['poses_received']} poses received, {recording['frames_recorded']} frames "
          f"recorded, {recording['received_not_recorded']} received but not recorded, "
          f"{recording['frames_lost']} counted lost, integrity {recording['integrity_check']}")
    if steady:
        print(f"soak: memory: {base_rss / 1024:.1f} MiB after warm-up, {end_rss / 1024:.1f} MiB at the end "
              f"({100 * growth:+.2f} %), peak {summary['memory']['peak_rss_mib']:.1f} MiB")
    print(f"soak: ticks: {ticks} run, p99 <= {p99} ms (worst {args.every:g} s window <= {worst_window_p99} ms), "
          f"{summary['ticks']['skipped']} skipped, {report['missed_ticks']} missed by clients, "
          f"pose ratio {report['pose_ratio']:.4f}, {report['errors']} errors, {report['reconnects']} reconnects")
    for failure in failures:
        print(f"soak: FAILED: {failure}", file=sys.stderr)
    print(f"soak: {'FAILED' if failures else 'passed'}; report in {args.out / 'soak.json'}")
    return 1 if failures else 0


def plot(samples, args, warmup_secs):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    minutes = [s[0] / 60 for s in samples]
    axes[0].plot(minutes, [s[1] / 1024 for s in samples])
    axes[0].axvline(warmup_secs / 60, color="grey", linestyle=":", label="end of warm-up")
    axes[0].set(ylabel="server RSS (MiB)", title=f"Soak: {args.sessions} realtime sessions, recording on")
    axes[0].set_ylim(bottom=0)
    axes[0].legend()
    axes[1].step(minutes, [s[2] if s[2] is not None else float("nan") for s in samples], where="post")
    axes[1].axhline(PERIOD_MS, color="red", linestyle=":", label="one tick (33.3 ms)")
    axes[1].set(xlabel="minutes", ylabel=f"tick p99 per {args.every:g} s (ms, bound)")
    axes[1].set_yscale("log")
    axes[1].legend()
    figure.tight_layout()
    args.plot.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.plot, dpi=110)
    print(f"soak: plot in {args.plot}")


if __name__ == "__main__":
    sys.exit(main())
