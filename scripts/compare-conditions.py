#!/usr/bin/env python3
"""Compares the study's two conditions on the same paths: TouchWalker (the bot's synthesized
fingers through TouchWalker-UI into MotionNet) and the virtual-joystick baseline (the bot's
movement stick along the same gait paths into the clip-playing blend space).

It starts `touchwalker-server serve` on a free loopback port, runs `touchwalker-client bot
--lockstep --tracks --json` for every gait in both conditions, and computes per run:

- speed: the avatar's mean speed over the run's second half against the gait's asked speed;
- foot sliding (cm/frame): horizontal motion of a foot point per frame while it is low (below
  0.10 m at both frames, the contact labels' height), so a foot "planted" by either condition's
  own labels and a low skating foot both count; and the same over the frames the condition itself
  labels the foot in contact at both (its labels cap that at 0.8 cm/frame: 0.24 m/s);
- response (frames): after each change of the asked velocity (starting from standing, and every
  segment change of the `mixed` path), frames until the avatar's velocity (avatar frame, centred
  11-frame mean) covers 90 % of the change;
- landing error (cm, TouchWalker only): at each foot landing (its contact turning on), the
  horizontal distance from the stance position the input asked for that foot.

Writes the table as Markdown to stdout, the figures as JSON (--json) and matplotlib SVG plots into
--plots (docs/images by default).

    python3 scripts/compare-conditions.py [--seconds 10] [--json build/compare.json]
"""

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
import urllib.request

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GAITS = ["walk", "run", "side", "back", "turn", "mixed"]
CONDITIONS = ["touchwalker", "joystick"]
FPS = 30.0
LOW_FOOT_M = 0.10
SMOOTH_FRAMES = 11


def start_server(binary):
    child = subprocess.Popen(
        [binary, "serve", "--listen", "127.0.0.1:0", "--threads", "1", "--max-sessions", "16"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    log = ""
    deadline = time.time() + 60
    while time.time() < deadline:
        line = child.stderr.readline()
        if not line:
            raise SystemExit(f"compare-conditions: the server exited:\n{log}")
        log += line
        match = re.search(r"address=(127\.0\.0\.1:\d+)", line)
        if match:
            address = match.group(1)
            for _ in range(100):
                try:
                    urllib.request.urlopen(f"http://{address}/healthz", timeout=1)
                    return child, address
                except OSError:
                    time.sleep(0.1)
    child.kill()
    raise SystemExit(f"compare-conditions: the server did not start:\n{log}")


# Lockstep steps per wall-clock second; the gait's clock is the step count (30 per gait second).
STEP_HZ = 150.0


def run_bot(binary, address, condition, gait, gait_secs):
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        path = f.name
    wall_secs = gait_secs * FPS / STEP_HZ
    args = [binary, "bot", "--url", f"ws://{address}/ws", "--condition", condition, "--gait", gait,
            "--lockstep", "--seconds", f"{wall_secs:.3f}", "--input-hz", str(STEP_HZ), "--json", path, "--tracks"]
    done = subprocess.run(args, cwd=REPO, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"compare-conditions: the bot failed ({condition} {gait}):\n{done.stdout}{done.stderr}")
    with open(path) as f:
        report = json.load(f)
    os.unlink(path)
    session = report["per_session"][0]
    if session["errors"]:
        raise SystemExit(f"compare-conditions: {condition} {gait}: {session['error_messages']}")
    return session["track"]


def local_velocities(poses):
    """Per pose: the avatar's velocity in its own frame (left, front), m/s; centred differences."""
    out = []
    for k in range(len(poses)):
        a, b = poses[max(k - 1, 0)], poses[min(k + 1, len(poses) - 1)]
        frames = max(1, min(k + 1, len(poses) - 1) - max(k - 1, 0))
        dx = (b["avatar_origin_m"][0] - a["avatar_origin_m"][0]) * FPS / frames
        dz = (b["avatar_origin_m"][1] - a["avatar_origin_m"][1]) * FPS / frames
        h = poses[k]["avatar_heading_rad"]
        out.append((dx * math.cos(h) - dz * math.sin(h), dx * math.sin(h) + dz * math.cos(h)))
    return out


def smooth(values, width):
    half = width // 2
    out = []
    for k in range(len(values)):
        window = values[max(0, k - half):k + half + 1]
        out.append(tuple(sum(v[i] for v in window) / len(window) for i in range(2)))
    return out


def analyse(track):
    inputs = {i["seq"]: i for i in track["inputs"]}
    poses = track["poses"]
    asked = [tuple(inputs[p["input_seq"]]["asked_velocity_m_per_s"]) if p["input_seq"] in inputs else (0.0, 0.0)
             for p in poses]
    velocity = smooth(local_velocities(poses), SMOOTH_FRAMES)
    second_half = poses[len(poses) // 2:]
    travelled = sum(math.dist(a["avatar_origin_m"], b["avatar_origin_m"]) for a, b in zip(second_half, second_half[1:]))
    speed = travelled * FPS / max(1, len(second_half) - 1)
    asked_speed = sum(math.hypot(*v) for v in asked[len(asked) // 2:]) / max(1, len(asked) - len(asked) // 2)
    # Foot sliding while low.
    slides, planted = [], []
    for a, b in zip(poses, poses[1:]):
        for s in range(2):
            pa, pb = a["foot_points_m"][s], b["foot_points_m"][s]
            moved = math.hypot(pb[0] - pa[0], pb[2] - pa[2]) * 100
            if pa[1] < LOW_FOOT_M and pb[1] < LOW_FOOT_M:
                slides.append(moved)
            if a["contacts"][s] and b["contacts"][s]:
                planted.append(moved)
    # Response to each change of the asked velocity (the first input counts as one from standing).
    responses = []
    changes = [k for k in range(len(asked)) if k == 0 or asked[k] != asked[k - 1]]
    for n, k0 in enumerate(changes):
        old = (0.0, 0.0) if k0 == 0 else asked[k0 - 1]
        new = asked[k0]
        delta = (new[0] - old[0], new[1] - old[1])
        size = delta[0] ** 2 + delta[1] ** 2
        if size < 0.01:
            continue
        end = changes[n + 1] if n + 1 < len(changes) else len(poses)
        frames = None
        for k in range(k0, end):
            v = velocity[k]
            progress = ((v[0] - old[0]) * delta[0] + (v[1] - old[1]) * delta[1]) / size
            if progress >= 0.9:
                frames = k - k0
                break
        responses.append({"at_tick": poses[k0]["tick"], "from": old, "to": new, "frames": frames})
    # Landing error (TouchWalker): the asked stance position of the input applied at landing.
    landings = []
    for a, b in zip(poses, poses[1:]):
        asked_input = inputs.get(b["input_seq"])
        if not asked_input:
            continue
        for s in range(2):
            target = asked_input["feet_world_m"][s]
            if target is not None and b["contacts"][s] and not a["contacts"][s]:
                p = b["foot_points_m"][s]
                landings.append(math.hypot(p[0] - target[0], p[2] - target[1]) * 100)
    return {
        "frames": len(poses),
        "asked_speed_m_per_s": asked_speed,
        "speed_m_per_s": speed,
        "sliding_cm_per_frame": sum(slides) / len(slides) if slides else None,
        "low_foot_frames": len(slides),
        "contact_sliding_cm_per_frame": sum(planted) / len(planted) if planted else None,
        "contact_share": len(planted) / max(1, 2 * (len(poses) - 1)),
        "responses": responses,
        "landing_error_cm": sum(landings) / len(landings) if landings else None,
        "landings": len(landings),
        "series": {"asked": asked, "velocity": velocity, "ticks": [p["tick"] for p in poses],
                   "origins": [p["avatar_origin_m"] for p in poses]},
    }


def fmt(value, digits=2, unit=""):
    return "–" if value is None else f"{value:.{digits}f}{unit}"


def median(values):
    values = sorted(v for v in values if v is not None)
    if not values:
        return None
    mid = len(values) // 2
    return values[mid] if len(values) % 2 else 0.5 * (values[mid - 1] + values[mid])


def table(results):
    lines = [
        "| path | condition | asked m/s | speed m/s | sliding, low foot cm/frame | sliding, own contacts cm/frame (share of foot-frames) | frames to 90 % | landing error cm |",
        "|---|---|---:|---:|---:|---:|---|---:|",
    ]
    for gait in GAITS:
        for condition in CONDITIONS:
            r = results[gait][condition]
            frames = [x["frames"] for x in r["responses"]]
            if gait == "mixed":
                reached = [f for f in frames if f is not None]
                response = f"median {fmt(median(frames), 0)}, max {max(reached) if reached else '–'}, not reached {frames.count(None)} of {len(frames)}"
            else:
                response = "not reached" if frames[0] is None else f"{frames[0]} (from standing)"
            lines.append(
                f"| {gait} | {condition} | {r['asked_speed_m_per_s']:.2f} | {r['speed_m_per_s']:.2f} | "
                f"{fmt(r['sliding_cm_per_frame'])} | {fmt(r['contact_sliding_cm_per_frame'])} ({r['contact_share']:.0%}) | "
                f"{response} | {fmt(r['landing_error_cm'], 1) if condition == 'touchwalker' else 'n/a'} |"
            )
    lines += ["", "The mixed path, change by change (frames to 90 % of the change; – not reached before the next):", "",
              "| at tick | asked from -> to (left, front m/s) | touchwalker | joystick |", "|---:|---|---:|---:|"]
    tw, vj = results["mixed"]["touchwalker"]["responses"], results["mixed"]["joystick"]["responses"]
    for a, b in zip(tw, vj):
        change = f"({a['from'][0]:.1f}, {a['from'][1]:.1f}) -> ({a['to'][0]:.1f}, {a['to'][1]:.1f})"
        lines.append(f"| {a['at_tick']} | {change} | {fmt(a['frames'], 0)} | {fmt(b['frames'], 0)} |")
    return "\n".join(lines)


def plots(results, out_dir):
    import matplotlib

    matplotlib.use("svg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    colours = {"touchwalker": "tab:blue", "joystick": "tab:orange"}
    # 1. The mixed path: asked and achieved velocity, front and left components.
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for i, (axis, name) in enumerate(zip(axes, ["front (m/s)", "left (m/s)"])):
        component = 1 - i
        tw = results["mixed"]["touchwalker"]["series"]
        axis.plot([t / FPS for t in tw["ticks"]], [v[component] for v in tw["asked"]], color="k", lw=1.2,
                  ls="--", label="asked")
        for condition in CONDITIONS:
            s = results["mixed"][condition]["series"]
            axis.plot([t / FPS for t in s["ticks"]], [v[component] for v in s["velocity"]], color=colours[condition],
                      lw=1.2, label=condition)
        axis.set_ylabel(name)
        axis.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time (s)")
    fig.suptitle("The mixed path: asked velocity and the avatar's (avatar frame, centred 11-frame mean)")
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "conditions-mixed-velocity.svg"))
    plt.close(fig)
    # 2. Foot sliding per path.
    fig, axis = plt.subplots(figsize=(8, 3.5))
    width = 0.38
    for j, condition in enumerate(CONDITIONS):
        values = [results[g][condition]["sliding_cm_per_frame"] or 0 for g in GAITS]
        axis.bar([i + (j - 0.5) * width for i in range(len(GAITS))], values, width, color=colours[condition],
                 label=condition)
    axis.set_xticks(range(len(GAITS)), GAITS)
    axis.set_ylabel("foot sliding (cm/frame)")
    axis.set_title("Horizontal motion of a low foot (below 0.10 m) per frame")
    axis.legend(fontsize=8)
    axis.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "conditions-foot-sliding.svg"))
    plt.close(fig)
    # 3. Top-down paths of the turning and mixed gaits.
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
    for axis, gait in zip(axes, ["turn", "mixed"]):
        for condition in CONDITIONS:
            o = results[gait][condition]["series"]["origins"]
            axis.plot([p[0] for p in o], [p[1] for p in o], color=colours[condition], lw=1.2, label=condition)
        axis.set_aspect("equal")
        axis.set_title(f"{gait}: the avatar's path (world x, z; m)")
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "conditions-paths.svg"))
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--server", default=os.path.join(REPO, "target/release/touchwalker-server"))
    parser.add_argument("--client", default=os.path.join(REPO, "target/release/touchwalker-client"))
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds per steady path (mixed: 27)")
    parser.add_argument("--json", help="write the figures (without the series) here")
    parser.add_argument("--plots", default=os.path.join(REPO, "docs/images"))
    args = parser.parse_args()
    server, address = start_server(args.server)
    results = {}
    try:
        runs = [(g, c) for g in GAITS for c in CONDITIONS]
        for n, (gait, condition) in enumerate(runs, 1):
            seconds = 27.0 if gait == "mixed" else args.seconds
            print(f"[{n}/{len(runs)}] {condition} {gait} ({seconds:.0f} s)", file=sys.stderr)
            track = run_bot(args.client, address, condition, gait, seconds)
            results.setdefault(gait, {})[condition] = analyse(track)
    finally:
        server.terminate()
        server.wait(timeout=30)
    print(table(results))
    plots(results, args.plots)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        slim = {g: {c: {k: v for k, v in r.items() if k != "series"} for c, r in rs.items()} for g, rs in results.items()}
        with open(args.json, "w") as f:
            json.dump(slim, f, indent=2)
    print(f"compare-conditions: {len(GAITS) * len(CONDITIONS)} runs; plots in {args.plots}", file=sys.stderr)


if __name__ == "__main__":
    main()
