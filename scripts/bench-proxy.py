#!/usr/bin/env python3
"""What the reverse proxy costs: the finger-walking bot's input-to-pose latency and pose rate at
several session counts, on a direct connection to one server instance and through nginx in front
of it (the loopback topology of tests/scale, the locations Compose uses). Lockstep sessions (one
step per input, answered at once) show the latency the proxy adds; realtime ones (a pose every
30 Hz tick, the input waiting for its tick) show what a tablet sees. Prints a table with the
machine and writes the bot reports as JSON.

    python3 scripts/bench-proxy.py [--seconds 10] [--counts 1 10 50] [--out build/bench-proxy]
        [--cluster]

`--cluster` runs the instance with PostgreSQL for recordings and session state (state saved every
0.5 s), as behind the proxy in Compose; without it the instance records nothing, so the figures
isolate the proxy. Needs the release binaries, ONNX Runtime in .ort/lib, nginx and (for
`--cluster`) PostgreSQL (scripts/setup.sh installs all).
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "scale"))
import topology  # noqa: E402


def run_bot(url, sessions, seconds, out, lockstep):
    extra = ["--gait", "walk", "--ramp-secs", "1"] + (["--lockstep"] if lockstep else [])
    process = topology.bot(url, out, sessions, seconds, extra)
    return topology.bot_report(process, out, seconds + 60)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--counts", type=int, nargs="+", default=[1, 10, 50])
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "bench-proxy")
    ap.add_argument("--cluster", action="store_true", help="PostgreSQL recording and session state on")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    logs = Path(tempfile.mkdtemp(prefix="touchwalker-bench-proxy."))
    postgres = topology.Postgres().start() if args.cluster else None
    instance = nginx = None
    rows, machine = [], ""
    try:
        # Room for a run's sessions while the last run's are still closing.
        extra = {"TOUCHWALKER_MAX_SESSIONS": str(2 * max(args.counts))}
        instance = topology.Instance("bench", postgres.url if postgres else None, logs, extra)
        instance.wait_listening()
        nginx = topology.Nginx([instance.port], logs)
        for mode in ("lockstep", "realtime"):
            for count in args.counts:
                for path, url in (("direct", f"ws://127.0.0.1:{instance.port}/ws"), ("nginx", nginx.url)):
                    out = args.out / f"{mode}-{path}-{count}.json"
                    report = run_bot(url, count, args.seconds, out, mode == "lockstep")
                    machine = report["machine"]
                    latency = report["latency_ms"]
                    rows.append((mode, count, path, latency["p50"], latency["p95"], latency["p99"],
                                 report["pose_ratio"], report["errors"]))
                    print(f"bench-proxy: {mode} {count} {path}: p50 {latency['p50']:.1f} ms", file=sys.stderr)
    finally:
        if nginx:
            nginx.stop()
        if instance:
            instance.stop()
        if postgres:
            postgres.remove()
    print(f"machine: {machine}")
    print(f"server: one instance, {'PostgreSQL recording + session state' if args.cluster else 'no recording'}; "
          f"nginx {topology.nginx_version()} on loopback; {args.seconds:g} s per run, walk gait, msgpack")
    print(f"{'mode':>8} {'sessions':>8} {'path':>7} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8} {'poses':>7} {'errors':>6}")
    for mode, count, path, p50, p95, p99, ratio, errors in rows:
        print(f"{mode:>8} {count:>8} {path:>7} {p50:>8.2f} {p95:>8.2f} {p99:>8.2f} {ratio:>7.3f} {errors:>6}")
    by = {(m, c, p): (p50, p99) for m, c, p, p50, _, p99, _, _ in rows}
    for mode in ("lockstep", "realtime"):
        for count in args.counts:
            (d50, d99), (n50, n99) = by[(mode, count, "direct")], by[(mode, count, "nginx")]
            print(f"{mode} {count} sessions: the proxy adds {n50 - d50:+.2f} ms at p50, {n99 - d99:+.2f} ms at p99")
    columns = ["mode", "sessions", "path", "p50_ms", "p95_ms", "p99_ms", "pose_ratio", "errors"]
    summary = {"machine": machine, "cluster": args.cluster, "rows": [dict(zip(columns, r)) for r in rows]}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
