#!/usr/bin/env python3
"""The load benchmark: the real server with the shipped model and the finger-walking bot on one
machine. It measures input-to-pose latency at 1, 10 and 100 realtime sessions, then ramps the
session count to find the most sessions the server holds at 30 Hz with p99 tick duration under
one period (33.3 ms) and no missed ticks. Every run also reports the server's own CPU time per
session-tick and the bot's (from /proc), so the server's cost does not depend on the bot sharing
the machine: over the part of the run when every session is live, and over the whole run with
the sessions' connecting and closing; beside it the stepper thread's share and the time a row
spends in the model in the server (its inference histogram), to tell inference from the rest.
Prints a table, writes JSON reports and plots.

Latency is measured for clients that send at random moments (`--send-at random`: once per tick
period at a uniformly random moment, as fingers do) and for clients that send just in time (a
lead before the deadline each pose names in `next_input_by_ms`); `interval` is the bot's fixed
30 Hz of its own, phase-locked to the server's ticks (one session's latency then depends only on
the phase the run happened to start in). Beside the server's CPU per session-tick it measures, in
the same run, this machine's floors: one WebSocket frame in and one out per session over
loopback (`touchwalker-client floor`: blocking sockets, no model) and the model's own matrix
products at the same batch (ONNX Runtime single-node graphs of its three expert shapes, int8 and
float, one thread, scaled to all of its multiply-adds), and reports the server's model CPU a row
and everything else a session-tick as multiples of them, raw numbers beside.

    python3 scripts/bench-load.py [--seconds 10] [--out build/bench-load] [--plots docs/images]
        [--model models/motionnet.onnx] [--threads 2] [--network-threads 1] [--network-coalesce-us 0]
        [--bot-nice 10] [--bot-cpus 1] [--counts 1 10 100 1000]
        [--alternate "--model OLD.onnx" "" --rounds 3 --counts 200]
        [--alternate "@/tmp/old-touchwalker-server" "" --rounds 3 --counts 200]
        [--keep-awake-sessions 0] [--alternate "TOUCHWALKER_KEEP_AWAKE_SESSIONS=0" "" --counts 200]
        [--send-at random just-in-time] [--no-floors]

Before the ramp it measures the server's CPU with one connected session that sends nothing (as
a share of one core). `--alternate "A" "B"` instead compares two sets of server flags (e.g.
`--model models/motionnet.onnx` against none): each round runs every `--counts` count on a
fresh server with A, then with B, for `--rounds` rounds, and prints every run and the medians.
A set that starts with `@PATH` runs the server binary at PATH (an older build, to measure a code
change the same way), and a set's `NAME=VALUE` words are the server's environment (any
`TOUCHWALKER_*` setting). Every run says whether the server kept the processors awake
(`keep_awake_sessions`, on from 64 sessions a tick by default where /dev/cpu_dma_latency is
writable): compare only runs that agree on it, or alternate it on purpose.
On a shared virtual machine the host's own load moves all figures from minute to minute (the
bot's CPU too), so only runs taken in turn compare fairly. `--bot-nice` runs the bot at a lower
priority and `--bot-cpus` pins it to those CPUs (taskset), to keep it from taking the server's
time when both share the machine; `--counts` runs exactly those session counts instead of the
ramp.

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
SERVER_BINARY = TARGET / "touchwalker-server"
PERIOD_MS = 1000.0 / 30.0
# The fewest rows a batch is split across the inference threads at (`runtime::model`).
SPLIT_ROWS = 96
# The server's inference threads (its `--threads`, default 2): a split batch's share each.
INFERENCE_THREADS = 2


# What the bot runs under (set from --bot-nice / --bot-cpus).
BOT_PREFIX: list[str] = []


def launch_server(max_sessions: int, extra: list[str] = (), binary: Path = SERVER_BINARY, env: dict = None):
    server = subprocess.Popen(
        [str(binary), "serve", "--listen", "127.0.0.1:0", "--no-record",
         "--max-sessions", str(max_sessions), "--log-level", "info", *extra],
        cwd=ROOT, stderr=subprocess.PIPE, text=True, env={**os.environ, "NO_COLOR": "1", **(env or {})})
    for line in server.stderr:
        match = re.search(r"address=(\S+)", line)
        if match:
            # Keep draining the log so the server never blocks on a full pipe.
            threading.Thread(target=lambda: [None for _ in server.stderr], daemon=True).start()
            return server, match.group(1)
    raise SystemExit("bench-load: the server exited before listening (is .ort/lib set up?)")


def stat_cpu_secs(stat: str) -> float:
    """User + system CPU seconds from a /proc `stat` line (a process's or a thread's)."""
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def process_cpu_secs(pid: int) -> float:
    """User + system CPU seconds of a running process, from /proc."""
    return stat_cpu_secs(Path(f"/proc/{pid}/stat").read_text())


def thread_files(pid: int, name: str):
    """The text of /proc/<pid>/task/*/<name> for each of a process's threads still alive."""
    for path in Path(f"/proc/{pid}/task").glob(f"*/{name}"):
        try:
            yield path.read_text()
        except OSError:  # the thread ended
            continue


def context_switches(pid: int) -> int:
    """Context switches (voluntary + involuntary) of all a process's threads, from /proc: each is a
    wake-up or a preemption, the cost the network path pays per message when it sleeps between them."""
    return sum(int(n) for text in thread_files(pid, "status") for n in re.findall(r"ctxt_switches:\s+(\d+)", text))


def metrics(address: str) -> str:
    """The server's /metrics text."""
    return urllib.request.urlopen(f"http://{address}/metrics", timeout=10).read().decode()


def children_cpu_secs() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def connected_sessions(address: str) -> int:
    return int(re.search(r'touchwalker_sessions\{state="connected"\} (\d+)', metrics(address)).group(1))


def live_threads_cpu_secs(pid: int) -> float:
    """CPU seconds of a process's threads still alive (the process's figure less this is what its
    ended threads spent: the inference threads a split batch starts each tick)."""
    return sum(stat_cpu_secs(text) for text in thread_files(pid, "stat"))


def stepper_cpu_secs(pid: int) -> float:
    """CPU seconds of the server's stepper thread (features, inference, decoding), from /proc."""
    return next((stat_cpu_secs(text) for text in thread_files(pid, "stat") if "(touchwalker-ste" in text), 0.0)


def usage(server, address: str, bot_secs: float) -> dict:
    """The server's CPU seconds (all threads, and the stepper's), realtime steps and seconds in the
    model (one reading of /metrics: its inference histogram's sum) and context switches now,
    beside the bot's CPU seconds `bot_secs`."""
    text = metrics(address)
    return {"server": process_cpu_secs(server.pid), "stepper": stepper_cpu_secs(server.pid),
            "live_threads": live_threads_cpu_secs(server.pid),
            "steps": int(re.search(r'touchwalker_steps_total\{mode="realtime"\} (\d+)', text).group(1)),
            "inference": float(re.search(r"touchwalker_inference_duration_seconds_sum (\S+)", text).group(1)),
            "awake": re.search(r"^touchwalker_processors_kept_awake (\d+)", text, re.M).group(1) == "1",
            "bot": bot_secs, "switches": context_switches(server.pid)}


def per_session_tick(report: dict, key: str, start: dict, end: dict, sessions: int) -> None:
    steps = max(1, end["steps"] - start["steps"])
    report[f"server_cpu_us_per_session_tick{key}"] = 1e6 * (end["server"] - start["server"]) / steps
    report[f"stepper_cpu_us_per_session_tick{key}"] = 1e6 * (end["stepper"] - start["stepper"]) / steps
    report[f"inference_us_per_row{key}"] = 1e6 * (end["inference"] - start["inference"]) / steps
    # The model a row. Unsplit batches: its wall time on the stepper thread (its CPU time there as
    # long as the host does not take the processor away meanwhile; on a loaded host an upper
    # bound). Split batches (every batch of this many rows, on a host where a row takes long):
    # what the split's inference threads (ended by now) spent, times the threads, each thread
    # running an equal share of the rows. The rest of the server's CPU is everything else.
    ended = max(0.0, (end["server"] - start["server"]) - (end["live_threads"] - start["live_threads"]))
    if sessions < SPLIT_ROWS:  # no batch was split: whatever else ended is not the model's
        ended = 0.0
    report[f"split_threads_cpu_us_per_session_tick{key}"] = 1e6 * ended / steps
    model = INFERENCE_THREADS * 1e6 * ended / steps if ended > 0 else report[f"inference_us_per_row{key}"]
    report[f"model_cpu_us_per_row{key}"] = model
    report[f"rest_cpu_us_per_session_tick{key}"] = report[f"server_cpu_us_per_session_tick{key}"] - model
    report[f"bot_cpu_us_per_session_tick{key}"] = 1e6 * (end["bot"] - start["bot"]) / steps
    report[f"server_switches_per_session_tick{key}"] = (end["switches"] - start["switches"]) / steps
    report[f"steps{key}"] = steps
    report[f"kept_awake{key}"] = end["awake"]


def steady_window(address: str, bot, sessions: int, seconds: float, ramp: float):
    """Waits until every session is connected, then samples over the part of the run when all are
    live (the connections' own work, handshakes and hellos, falls outside it); None if too short
    or if not every session connected in time."""
    deadline = time.monotonic() + ramp + 10.0
    while bot.poll() is None and time.monotonic() < deadline and connected_sessions(address) < sessions:
        time.sleep(0.05)
    window = seconds - ramp - 1.5
    if bot.poll() is not None or window < 2.0 or connected_sessions(address) < sessions:
        return None
    time.sleep(0.5)
    return window


def run_bot(url: str, sessions: int, seconds: float, out: Path, samples: bool, server=None,
            send_at: str = "random") -> dict:
    """One bot run. With `server`, the server's (and bot's) CPU per session-tick twice: over the
    steady part of the run, all sessions live (`server_cpu_us_per_session_tick`, the figure the
    tables show), and over the whole run, connecting and closing included (`..._whole_run`)."""
    json_path = out / f"bot-{sessions}-{send_at}.json"
    ramp = min(3.0, sessions / 100.0)
    command = [*BOT_PREFIX, str(TARGET / "touchwalker-client"), "bot", "--url", url, "--gait", "mixed",
               "--sessions", str(sessions), "--seconds", str(seconds),
               "--ramp-secs", str(ramp), "--send-at", send_at, "--json", str(json_path)]
    if samples:
        command.append("--samples")
    print(f"\n--- {sessions} session(s), {seconds:g} s, inputs sent: {send_at}; load average {load_average()}", flush=True)
    address = url.split("//", 1)[1].split("/", 1)[0]
    before = usage(server, address, children_cpu_secs()) if server else None
    bot = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    steady = None
    if server:
        window = steady_window(address, bot, sessions, seconds, ramp)
        if window is not None:
            start = usage(server, address, process_cpu_secs(bot.pid))
            time.sleep(window)
            steady = (start, usage(server, address, process_cpu_secs(bot.pid))) if bot.poll() is None else None
    stdout, _ = bot.communicate()
    lines = stdout.splitlines()
    print("\n".join(line for line in lines if line.startswith(("overall", "server", "just in time"))), flush=True)
    if bot.returncode != 0:
        raise SystemExit(f"bench-load: the bot failed at {sessions} sessions")
    report = json.loads(json_path.read_text())
    report["load_average"] = os.getloadavg()
    if before:
        per_session_tick(report, "_whole_run", before, usage(server, address, children_cpu_secs()), sessions)
        if steady:
            per_session_tick(report, "", *steady, sessions)
        else:  # too short a run for a steady window: the whole run stands in
            for key in ("server_cpu_us_per_session_tick", "stepper_cpu_us_per_session_tick", "inference_us_per_row",
                        "bot_cpu_us_per_session_tick", "server_switches_per_session_tick", "kept_awake",
                        "split_threads_cpu_us_per_session_tick", "model_cpu_us_per_row",
                        "rest_cpu_us_per_session_tick"):
                report[key] = report[f"{key}_whole_run"]
        print(f"CPU per session-tick, all sessions live: server {report['server_cpu_us_per_session_tick']:.1f} µs "
              f"(stepper thread {report['stepper_cpu_us_per_session_tick']:.1f}, inference "
              f"{report['inference_us_per_row']:.1f} µs a row; model CPU {report['model_cpu_us_per_row']:.1f} µs a row, "
              f"everything else {report['rest_cpu_us_per_session_tick']:.1f} µs), "
              f"bot {report['bot_cpu_us_per_session_tick']:.1f} µs ({report.get('steps', report['steps_whole_run'])} steps); "
              f"server context switches per session-tick {report['server_switches_per_session_tick']:.2f}; "
              f"processors kept awake: {'yes' if report['kept_awake'] else 'no'}; "
              f"whole run (connecting and closing included): server "
              f"{report['server_cpu_us_per_session_tick_whole_run']:.1f} µs", flush=True)
    return report


def load_average() -> str:
    """The 1, 5 and 15 minute load averages (`uptime`), for the record beside each figure."""
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


# The model's multiply-adds a row (`touchwalker_train.model.multiply_adds_per_row`, docs/performance.md)
# and its three expert products (K x N: 8 experts' outputs side by side), 94 % of them.
MODEL_MACS_PER_ROW = 1_591_168
EXPERT_SHAPES = ((1150, 1024), (128, 1024), (128, 1520))


def frame_floor(sessions: int) -> dict:
    """This machine's floor for one WebSocket frame in and one out per session (`touchwalker-client
    floor`, loopback, no model), at `sessions` connections."""
    rounds = max(200, 400_000 // sessions)
    output = subprocess.run([str(TARGET / "touchwalker-client"), "floor", "--sessions", str(sessions),
                             "--rounds", str(rounds)], cwd=ROOT, capture_output=True, text=True, check=True)
    return json.loads(output.stdout)


def gemm_floor(batch: int, repeats: int = 30) -> dict:
    """The model's multiply-add floor a row at `batch` rows: its three expert products as single-node
    ONNX Runtime graphs (float `MatMul`, int8 `MatMulInteger` as the int8 model's kernels), one
    thread, best of `repeats`, scaled from the products' multiply-adds to all of the model's."""
    import numpy as np
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    rng = np.random.default_rng(1)
    result = {"batch": batch}
    for kind in ("float", "int8"):
        seconds = 0.0
        for k, n in EXPERT_SHAPES:
            if kind == "float":
                weight = numpy_helper.from_array(rng.standard_normal((k, n)).astype(np.float32), "w")
                node = helper.make_node("MatMul", ["a", "w"], ["y"])
                inputs = [helper.make_tensor_value_info("a", TensorProto.FLOAT, [batch, k])]
                output = helper.make_tensor_value_info("y", TensorProto.FLOAT, [batch, n])
                feed = {"a": rng.standard_normal((batch, k)).astype(np.float32)}
            else:
                weight = numpy_helper.from_array(rng.integers(-63, 64, (k, n)).astype(np.int8), "w")
                node = helper.make_node("MatMulInteger", ["a", "w"], ["y"])
                inputs = [helper.make_tensor_value_info("a", TensorProto.UINT8, [batch, k])]
                output = helper.make_tensor_value_info("y", TensorProto.INT32, [batch, n])
                feed = {"a": rng.integers(0, 256, (batch, k)).astype(np.uint8)}
            graph = helper.make_graph([node], "product", inputs, [output], [weight])
            model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
            session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
            for _ in range(3):
                session.run(None, feed)
            best = float("inf")
            for _ in range(repeats):
                started = time.perf_counter()
                session.run(None, feed)
                best = min(best, time.perf_counter() - started)
            seconds += best
        products_macs = sum(k * n for k, n in EXPERT_SHAPES)
        per_row = 1e6 * seconds / batch
        result[f"{kind}_products_us_per_row"] = per_row
        result[f"{kind}_gmac_per_s"] = products_macs * batch / seconds / 1e9
        result[f"{kind}_floor_us_per_row"] = per_row * MODEL_MACS_PER_ROW / products_macs
    result["floor_us_per_row"] = min(result["int8_floor_us_per_row"], result["float_floor_us_per_row"])
    return result


def floors(sessions: int) -> dict:
    """Both floors at `sessions`, printed."""
    frame = frame_floor(sessions)
    gemm = gemm_floor(sessions)
    print(f"floors at {sessions} sessions: one frame in and out {frame['serving_cpu_us_per_session_round']:.2f} µs "
          f"a session (serving side; client side {frame['client_cpu_us_per_session_round']:.2f}); model products "
          f"int8 {gemm['int8_products_us_per_row']:.1f} µs a row ({gemm['int8_gmac_per_s']:.1f} GMAC/s), float "
          f"{gemm['float_products_us_per_row']:.1f} ({gemm['float_gmac_per_s']:.1f} GMAC/s); the model's floor "
          f"{gemm['floor_us_per_row']:.1f} µs a row", flush=True)
    return {"frame": frame, "gemm": gemm}


def with_ratios(report: dict, floor: dict) -> None:
    """The server's model CPU a row and the rest a session-tick as multiples of their floors."""
    report["floors"] = floor
    frame = floor["frame"]["serving_cpu_us_per_session_round"]
    model = floor["gemm"]["floor_us_per_row"]
    if "model_cpu_us_per_row" in report:
        report["model_over_floor"] = report["model_cpu_us_per_row"] / model
        report["rest_over_frame_floor"] = report["rest_cpu_us_per_session_tick"] / frame if frame > 0 else None


def idle_session_cpu(address: str, server, seconds: float) -> float:
    """The server's CPU, in % of one core, while one session is connected and sends nothing."""
    sys.path.insert(0, str(ROOT / "docs" / "examples"))
    from walk_client import WebSocket

    ws = WebSocket(f"ws://{address}/ws", "touchwalker.json")
    ws.send_text(json.dumps({"type": "hello", "protocol": 1, "client": "bench-load idle", "mode": "realtime"}))
    kind, reply = ws.recv()
    if kind == "close" or json.loads(reply)["type"] != "hello":
        raise SystemExit(f"bench-load: the idle session was refused: {reply}")
    time.sleep(1.0)
    before, started = process_cpu_secs(server.pid), time.monotonic()
    time.sleep(seconds)
    share = 100 * (process_cpu_secs(server.pid) - before) / (time.monotonic() - started)
    ws.send_text(json.dumps({"type": "bye", "reason": "bench-load idle done"}))
    print(f"\n--- one idle connected session, {seconds:g} s: server CPU {share:.2f} % of a core", flush=True)
    return share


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


ALTERNATE_FIGURES = (("server", "server_cpu_us_per_session_tick"), ("stepper", "stepper_cpu_us_per_session_tick"),
                     ("inference a row", "inference_us_per_row"), ("model CPU a row", "model_cpu_us_per_row"),
                     ("everything else", "rest_cpu_us_per_session_tick"), ("bot", "bot_cpu_us_per_session_tick"),
                     ("latency p50 ms", ("latency_ms", "p50")), ("latency p99 ms", ("latency_ms", "p99")))


def figure(report: dict, key):
    """`report[key]`, or the nested value for a (key, subkey) pair."""
    return report[key[0]][key[1]] if isinstance(key, tuple) else report[key]


def alternate(args, extra: list[str]) -> None:
    """`--alternate`: the two flag sets in turn, `--rounds` times, each on a fresh server."""
    import shlex
    import statistics

    # A set's NAME=VALUE words are the server's environment (TOUCHWALKER_* settings), the rest flags.
    settings = [([w for w in shlex.split(a) if "=" not in w],
                 dict(w.split("=", 1) for w in shlex.split(a) if "=" in w)) for a in args.alternate]
    names = [a or "(none)" for a in args.alternate]
    results: dict = {}
    for round_number in range(1, args.rounds + 1):
        for name, (flags, env) in zip(names, settings):
            print(f"\n=== round {round_number}/{args.rounds}: {name}", flush=True)
            binary = SERVER_BINARY
            if flags and flags[0].startswith("@"):
                binary, flags = Path(flags[0][1:]), flags[1:]
            server, address = launch_server(max(args.counts), [*extra, *flags], binary, env)
            try:
                for n in args.counts:
                    for mode in args.send_at:
                        report = run_bot(f"ws://{address}/ws", n, args.seconds, args.out, samples=False,
                                         server=server, send_at=mode)
                        results.setdefault((n, name, mode), []).append(report)
            finally:
                server.terminate()
                server.wait()
    print(f"\nAlternated runs, {args.rounds} rounds, {args.seconds:g} s each; µs per session-tick (inference: a row)")
    print("\n| sessions | inputs | flags | " + " | ".join(f"{label}: runs / median" for label, _ in ALTERNATE_FIGURES)
          + " | ticks skipped | load average |")
    print("|---:|---|---|" + "---:|" * (len(ALTERNATE_FIGURES) + 1) + "---|")
    summary = {}
    order = lambda item: (item[0][0], args.send_at.index(item[0][2]), names.index(item[0][1]))  # noqa: E731
    for (n, name, mode), reports in sorted(results.items(), key=order):
        cells, figures = [], {}
        for label, key in ALTERNATE_FIGURES:
            values = [figure(r, key) for r in reports]
            figures[label] = {"runs": values, "median": statistics.median(values)}
            cells.append(" / ".join(f"{v:.1f}" for v in values) + f" — **{statistics.median(values):.1f}**")
        skipped = [(r.get("server") or {}).get("ticks_skipped") for r in reports]
        loads = " / ".join(f"{r['load_average'][0]:.1f}" for r in reports)
        print(f"| {n} | {mode} | `{name}` | " + " | ".join(cells) + f" | {' / '.join(str(k) for k in skipped)} | {loads} |")
        summary[f"{n} {mode} {name}"] = {**figures, "ticks_skipped": skipped, "load_average": [r["load_average"] for r in reports]}
    (args.out / "alternate.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"\nwrote {args.out / 'alternate.json'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds per run")
    parser.add_argument("--out", type=Path, default=ROOT / "build/bench-load", help="JSON reports")
    parser.add_argument("--plots", type=Path, default=None, help="where to write the plot (default: --out)")
    parser.add_argument("--max", type=int, default=2000, help="largest session count tried")
    parser.add_argument("--counts", type=int, nargs="+", help="run exactly these session counts (no ramp)")
    parser.add_argument("--model", help="the server's model (default: its own, models/motionnet-int8.onnx)")
    parser.add_argument("--threads", type=int, help="the server's inference threads")
    parser.add_argument("--network-threads", type=int, help="the server's network threads")
    parser.add_argument("--network-coalesce-us", type=int,
                        help="the server's network_coalesce_us (TOUCHWALKER_NETWORK_COALESCE_US; 0: off)")
    parser.add_argument("--keep-awake-sessions", type=int,
                        help="the server's keep_awake_sessions (TOUCHWALKER_KEEP_AWAKE_SESSIONS; 0: never)")
    parser.add_argument("--bot-nice", type=int, default=0, help="run the bot at this niceness")
    parser.add_argument("--bot-cpus", help="pin the bot to these CPUs (taskset list, e.g. 1)")
    parser.add_argument("--alternate", nargs=2, metavar=("A", "B"),
                        help="compare two sets of extra server flags, run in turn (needs --counts); "
                             "a set starting with @PATH runs the server binary at PATH, and its NAME=VALUE "
                             "words are the server's environment (e.g. TOUCHWALKER_KEEP_AWAKE_SESSIONS=0)")
    parser.add_argument("--rounds", type=int, default=3, help="with --alternate: rounds of A then B")
    parser.add_argument("--send-at", nargs="+", default=["random", "just-in-time"],
                        choices=["random", "just-in-time", "interval"],
                        help="how the bot times its inputs; each count runs once per timing (the ramp: the first)")
    parser.add_argument("--no-floors", action="store_true",
                        help="skip the floors (the frame and matrix-product microbenchmarks)")
    args = parser.parse_args()
    if args.network_coalesce_us is not None:
        os.environ["TOUCHWALKER_NETWORK_COALESCE_US"] = str(args.network_coalesce_us)
    if args.keep_awake_sessions is not None:
        os.environ["TOUCHWALKER_KEEP_AWAKE_SESSIONS"] = str(args.keep_awake_sessions)
    global INFERENCE_THREADS
    INFERENCE_THREADS = args.threads or INFERENCE_THREADS
    if args.bot_nice:
        BOT_PREFIX.extend(["nice", "-n", str(args.bot_nice)])
    if args.bot_cpus:
        BOT_PREFIX.extend(["taskset", "-c", args.bot_cpus])
    extra = [*(["--model", args.model] if args.model else []),
             *(["--threads", str(args.threads)] if args.threads else []),
             *(["--network-threads", str(args.network_threads)] if args.network_threads else [])]
    args.out.mkdir(parents=True, exist_ok=True)
    for binary in ("touchwalker-server", "touchwalker-client"):
        if not (TARGET / binary).exists():
            raise SystemExit(f"bench-load: {TARGET / binary} missing: cargo build --release -p {binary}")
    # Each session is a socket on both sides: let the children open enough files.
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    if args.alternate:
        if not args.counts:
            raise SystemExit("bench-load: --alternate needs --counts")
        alternate(args, extra)
        return
    server, address = launch_server(max(args.max, *(args.counts or [0])), extra)
    url = f"ws://{address}/ws"
    modes = args.send_at
    measured_floors: dict = {}

    def floor_at(n: int):
        if args.no_floors:
            return None
        if n not in measured_floors:
            measured_floors[n] = floors(n)
        return measured_floors[n]

    def one_run(n: int, mode: str, samples: bool) -> dict:
        floor = floor_at(n)
        report = run_bot(url, n, args.seconds, args.out, samples=samples, server=server, send_at=mode)
        if floor:
            with_ratios(report, floor)
        return report

    by_mode: dict = {mode: {} for mode in modes}
    try:
        idle_share = idle_session_cpu(address, server, args.seconds)
        first = args.counts or [1, 10, 100]
        for n in first:
            for mode in modes:
                by_mode[mode][n] = one_run(n, mode, samples=n <= 100)
        latency_runs = by_mode[modes[0]]
        label = latency_runs[first[0]]["machine"]  # the bot's report names the machine it ran on
        ramp = [(n, r) for n, r in latency_runs.items() if n >= 100]
        ok_counts = [n for n, r in latency_runs.items() if holds(r)[0]]
        low = max(ok_counts, default=0)
        high = min((n for n in latency_runs if n > low), default=None)
        n = 200
        while not args.counts and high is None and n <= args.max:
            report = one_run(n, modes[0], samples=False)
            ramp.append((n, report))
            ok, why = holds(report)
            print(f"{n} sessions: {why}")
            if ok:
                low, n = n, n * 2 if n < 800 else n + 400
            else:
                high = n
        # Narrow the bracket to about 10 %.
        while not args.counts and high is not None and high - low > max(10, low // 10):
            n = (low + high) // 2
            report = one_run(n, modes[0], samples=False)
            ramp.append((n, report))
            ok, why = holds(report)
            print(f"{n} sessions: {why}")
            low, high = (n, high) if ok else (low, n)
    finally:
        server.terminate()
        server.wait()
    ramp.sort(key=lambda r: r[0])
    by_mode[modes[0]].update(dict(ramp))
    setting = " ".join([*extra, *([f"network_coalesce_us={args.network_coalesce_us}"]
                                  if args.network_coalesce_us is not None else []),
                        *([f"keep_awake_sessions={args.keep_awake_sessions}"]
                          if args.keep_awake_sessions is not None else [])]) or "default settings"
    bot = " ".join(BOT_PREFIX) or "the bot at normal priority"
    print(f"\nLoad benchmark on {label} (bot and server sharing it), {args.seconds:g} s per run, gait `mixed`;"
          f" server: {setting}; {bot}")
    print(f"One idle connected session: server CPU {idle_share:.2f} % of a core")
    print("\n| sessions | inputs sent | latency p50 / p95 / p99 (ms) | poses received | server tick p50 / p99 (ms, bucket bound) "
          "| ticks skipped | clients missed | server CPU µs/session-tick | model CPU µs a row (floor; ×) "
          "| everything else µs/session-tick (frame floor; ×) | bot CPU µs/session-tick | load average |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    nan = float("nan")
    rows = sorted(((n, mode, r) for mode, runs in by_mode.items() for n, r in runs.items()),
                  key=lambda row: (row[0], modes.index(row[1])))
    for n, mode, r in rows:
        s = r.get("server") or {}
        lat = r["latency_ms"]
        floor = r.get("floors")
        model = f"{r.get('model_cpu_us_per_row', nan):.1f}"
        rest = f"{r.get('rest_cpu_us_per_session_tick', nan):.1f}"
        if floor:
            model += f" ({floor['gemm']['floor_us_per_row']:.1f}; {r['model_over_floor']:.2f}x)"
            rest += f" ({floor['frame']['serving_cpu_us_per_session_round']:.2f}; {r['rest_over_frame_floor']:.1f}x)"
        if mode == "just-in-time":
            made, missed = r.get("inputs_on_time", 0), r.get("inputs_missed_tick", 0)
            mode += f" ({100 * missed / max(1, made + missed):.1f} % missed their tick)"
        print(f"| {n} | {mode} | {lat['p50']:.1f} / {lat['p95']:.1f} / {lat['p99']:.1f} "
              f"| {100 * r['pose_ratio']:.1f} % | {bound(s.get('tick_p50_ms_at_most'))} / {bound(s.get('tick_p99_ms_at_most'))} "
              f"| {s.get('ticks_skipped')} | {r['missed_ticks']} "
              f"| {r.get('server_cpu_us_per_session_tick', nan):.1f} | {model} | {rest} "
              f"| {r.get('bot_cpu_us_per_session_tick', nan):.1f} | {' '.join(f'{v:.2f}' for v in r['load_average'])} |")
    runs = {**dict(ramp), **latency_runs}
    limit = f"at least {low}" if high is None else f"{low} (fails at {high}: {holds(runs[high])[1]})"
    print(f"\nMost realtime sessions held at 30 Hz (p99 tick < 33.3 ms, no missed ticks; inputs sent {modes[0]}): {limit}")
    summary = {"machine": label, "seconds": args.seconds, "server_settings": setting, "bot": bot,
               "idle_session_cpu_percent": idle_share, "max_sessions_held": low, "first_failing": high,
               "floors": {str(n): f for n, f in measured_floors.items()},
               "runs": {f"{n} {mode}": {k: v for k, v in r.items() if k not in ("per_session", "latency_samples_ms")}
                        for n, mode, r in rows}}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot({n: r for n, r in latency_runs.items() if n <= 100}, ramp, args.plots or args.out, label)


if __name__ == "__main__":
    sys.exit(main())
