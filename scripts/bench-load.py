#!/usr/bin/env python3
"""The load benchmark: the real server with the shipped model and the finger-walking bot on one
machine. It measures input-to-pose latency at 1, 10 and 100 realtime sessions, then ramps the
session count to find the most sessions the server holds at 30 Hz with p99 tick duration under
one period (33.3 ms) and no missed ticks. Every run also reports the server's own CPU time per
session-tick (from /proc, over the run) and the bot's (its rusage), so the server's cost does not
depend on the bot sharing the machine. Prints a table, writes JSON reports and plots.

    python3 scripts/bench-load.py [--seconds 10] [--out build/bench-load] [--plots docs/images]

Needs the release binaries (`cargo build --release -p touchwalker-server -p touchwalker-client`)
and ONNX Runtime in .ort/lib (scripts/setup.sh).
"""

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release"
PERIOD_MS = 1000.0 / 30.0


def launch_server(max_sessions: int):
    server = subprocess.Popen(
        [str(TARGET / "touchwalker-server"), "serve", "--listen", "127.0.0.1:0", "--no-record",
         "--max-sessions", str(max_sessions), "--log-level", "info"],
        cwd=ROOT, stderr=subprocess.PIPE, text=True, env={**os.environ, "NO_COLOR": "1"})
    for line in server.stderr:
        match = re.search(r"address=(\S+)", line)
        if match:
            # Keep draining the log so the server never blocks on a full pipe.
            threading.Thread(target=lambda: [None for _ in server.stderr], daemon=True).start()
            return server, match.group(1)
    raise SystemExit("bench-load: the server exited before listening (is .ort/lib set up?)")


def process_cpu_secs(pid: int) -> float:
    """User + system CPU seconds of a running process, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def realtime_steps(address: str) -> int:
    text = urllib.request.urlopen(f"http://{address}/metrics", timeout=10).read().decode()
    return int(re.search(r'touchwalker_steps_total\{mode="realtime"\} (\d+)', text).group(1))


def children_cpu_secs() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_bot(url: str, sessions: int, seconds: float, out: Path, samples: bool, server=None) -> dict:
    json_path = out / f"bot-{sessions}.json"
    command = [str(TARGET / "touchwalker-client"), "bot", "--url", url, "--gait", "mixed",
               "--sessions", str(sessions), "--seconds", str(seconds),
               "--ramp-secs", str(min(3.0, sessions / 100.0)), "--json", str(json_path)]
    if samples:
        command.append("--samples")
    print(f"\n--- {sessions} session(s), {seconds:g} s", flush=True)
    address = url.split("//", 1)[1].split("/", 1)[0]
    before = (process_cpu_secs(server.pid), realtime_steps(address), children_cpu_secs()) if server else None
    result = subprocess.run(command, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    lines = result.stdout.splitlines()
    print("\n".join(line for line in lines if line.startswith(("overall", "server"))), flush=True)
    if result.returncode != 0:
        raise SystemExit(f"bench-load: the bot failed at {sessions} sessions")
    report = json.loads(json_path.read_text())
    if before:
        steps = max(1, realtime_steps(address) - before[1])
        report["server_cpu_us_per_session_tick"] = 1e6 * (process_cpu_secs(server.pid) - before[0]) / steps
        report["bot_cpu_us_per_session_tick"] = 1e6 * (children_cpu_secs() - before[2]) / steps
        print(f"CPU per session-tick: server {report['server_cpu_us_per_session_tick']:.1f} µs, "
              f"bot {report['bot_cpu_us_per_session_tick']:.1f} µs ({steps} steps)", flush=True)
    return report


def bound(ms) -> str:
    return "> 1000" if ms is None else f"{ms:g}" if ms >= 10 else f"{ms:.2g}"


def holds(report: dict) -> tuple[bool, str]:
    server = report.get("server") or {}
    p99 = server.get("tick_p99_ms_at_most")
    reasons = []
    if p99 is None or p99 > PERIOD_MS:
        reasons.append(f"tick p99 <= {p99} ms")
    if server.get("ticks_skipped", 1) > 0:
        reasons.append(f"{server.get('ticks_skipped')} ticks skipped")
    if report["missed_ticks"] > 0:
        reasons.append(f"clients missed {report['missed_ticks']} ticks")
    if report["errors"] > 0:
        reasons.append(f"{report['errors']} errors")
    return not reasons, ", ".join(reasons) or "holds"


def plot(latency_runs: dict, ramp: list, plots: Path, label: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(11, 4))
    for sessions, report in latency_runs.items():
        values = sorted(report.get("latency_samples_ms") or [])
        if values:
            axes[0].plot(values, [(i + 1) / len(values) for i in range(len(values))], label=f"{sessions} sessions")
    axes[0].set(xlabel="input-to-pose latency (ms)", ylabel="fraction of inputs", title="Latency (CDF)")
    axes[0].axvline(PERIOD_MS, color="grey", linestyle=":", label="one tick")
    axes[0].legend()
    runs = sorted({**dict(ramp), **latency_runs}.items())
    counts = [n for n, _ in runs]
    axes[1].plot(counts, [r["server"]["tick_p99_ms_at_most"] or 1000 for _, r in runs], "o-", label="tick p99 (bucket bound)")
    axes[1].plot(counts, [r["server"]["tick_p50_ms_at_most"] or 1000 for _, r in runs], "s--", label="tick p50 (bucket bound)")
    axes[1].axhline(PERIOD_MS, color="red", linestyle=":", label="33.3 ms period")
    axes[1].set_xscale("log")
    axes[1].set(xlabel="realtime sessions", ylabel="tick duration (ms)", title="Server tick vs sessions")
    axes[1].legend()
    figure.suptitle(f"Load benchmark, bot and server on one machine: {label}", fontsize=9)
    figure.tight_layout()
    plots.mkdir(parents=True, exist_ok=True)
    figure.savefig(plots / "load-latency.svg")
    print(f"plot: {plots / 'load-latency.svg'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds per run")
    parser.add_argument("--out", type=Path, default=ROOT / "build/bench-load", help="JSON reports")
    parser.add_argument("--plots", type=Path, default=None, help="where to write the plot (default: --out)")
    parser.add_argument("--max", type=int, default=2000, help="largest session count tried")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for binary in ("touchwalker-server", "touchwalker-client"):
        if not (TARGET / binary).exists():
            raise SystemExit(f"bench-load: {TARGET / binary} missing: cargo build --release -p {binary}")
    # Each session is a socket on both sides: let the children open enough files.
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    server, address = launch_server(args.max)
    url = f"ws://{address}/ws"
    try:
        latency_runs = {n: run_bot(url, n, args.seconds, args.out, samples=True, server=server) for n in (1, 10, 100)}
        label = latency_runs[1]["machine"]  # the bot's report names the machine it ran on
        ramp = [(100, latency_runs[100])]
        low, high = 100, None
        if not holds(latency_runs[100])[0]:
            low, high = 0, 100
        n = 200
        while high is None and n <= args.max:
            report = run_bot(url, n, args.seconds, args.out, samples=False, server=server)
            ramp.append((n, report))
            ok, why = holds(report)
            print(f"{n} sessions: {why}")
            if ok:
                low, n = n, n * 2 if n < 800 else n + 400
            else:
                high = n
        # Narrow the bracket to about 10 %.
        while high is not None and high - low > max(10, low // 10):
            n = (low + high) // 2
            report = run_bot(url, n, args.seconds, args.out, samples=False, server=server)
            ramp.append((n, report))
            ok, why = holds(report)
            print(f"{n} sessions: {why}")
            low, high = (n, high) if ok else (low, n)
    finally:
        server.terminate()
        server.wait()
    ramp.sort(key=lambda r: r[0])
    print(f"\nLoad benchmark on {label} (bot and server sharing it), {args.seconds:g} s per run, gait `mixed`")
    print("\n| sessions | latency p50 (ms) | p95 | p99 | poses received | server tick p50 / p99 (ms, bucket bound) | ticks skipped | clients missed | server CPU µs/session-tick | bot CPU µs/session-tick |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    rows = sorted({**{n: r for n, r in ramp}, **latency_runs}.items())
    for n, r in rows:
        s = r.get("server") or {}
        print(f"| {n} | {r['latency_ms']['p50']:.1f} | {r['latency_ms']['p95']:.1f} | {r['latency_ms']['p99']:.1f} "
              f"| {100 * r['pose_ratio']:.1f} % | {bound(s.get('tick_p50_ms_at_most'))} / {bound(s.get('tick_p99_ms_at_most'))} "
              f"| {s.get('ticks_skipped')} | {r['missed_ticks']} "
              f"| {r.get('server_cpu_us_per_session_tick', float('nan')):.1f} | {r.get('bot_cpu_us_per_session_tick', float('nan')):.1f} |")
    limit = f"at least {low}" if high is None else f"{low} (fails at {high}: {holds(dict(ramp)[high])[1]})"
    print(f"\nMost realtime sessions held at 30 Hz (p99 tick < 33.3 ms, no missed ticks): {limit}")
    summary = {"machine": label, "seconds": args.seconds, "max_sessions_held": low, "first_failing": high,
               "runs": {str(n): {k: v for k, v in r.items() if k not in ("per_session", "latency_samples_ms")}
                        for n, r in rows}}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot(latency_runs, ramp, args.plots or args.out, label)


if __name__ == "__main__":
    sys.exit(main())
