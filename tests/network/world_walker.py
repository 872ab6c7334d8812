"""An independent TouchWalker client written from docs/protocol.md: it walks by putting each foot
down at a point of the WORLD and keeping it there through the stance (as a foot tracker or a
replay of world positions does), sending the feet in the avatar frame of the newest pose it has
received together with that pose's `frame_tick`. Standard library only; the WebSocket framing is
the documented example client's.

    python3 tests/network/world_walker.py ws://127.0.0.1:8620/ws --mode realtime --seconds 8

Prints one JSON line: distance along the start heading and sideways (m), turn (rad), poses,
inputs, and errors.
"""

import argparse
import json
import math
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "docs" / "examples"))
from walk_client import WebSocket  # noqa: E402

FPS = 30.0
STANCE, SWING = 17, 13
CYCLE = STANCE + SWING


def local_from_world(avatar, point):
    """A world ground point (x, z) in the avatar frame {t} (x = the avatar's left, z = facing)."""
    h = avatar["heading_rad"]
    dx, dz = point[0] - avatar["origin_m"][0], point[1] - avatar["origin_m"][1]
    return [math.cos(h) * dx - math.sin(h) * dz, math.sin(h) * dx + math.cos(h) * dz]


def world_from_local(avatar, local):
    h = avatar["heading_rad"]
    x, z = local
    return [avatar["origin_m"][0] + x * math.cos(h) + z * math.sin(h),
            avatar["origin_m"][1] - x * math.sin(h) + z * math.cos(h)]


class Planner:
    """Footfalls along a straight line in the world: the walk a body at `speed` would make from
    the start pose. Each foot lands `ahead_m` in front of where that body is at the landing (and
    `half_width_m` to its side), stays put through the stance, swings, and lands again."""

    def __init__(self, start_avatar, speed=1.2, half_width_m=0.1):
        self.start = start_avatar
        self.speed = speed
        self.ahead_m = speed / FPS * STANCE / 2.0
        self.half_width_m = half_width_m
        self.planted = [None, None]

    def feet(self, frame):
        out = []
        for side in (0, 1):
            phase = (frame + side * (CYCLE // 2)) % CYCLE
            if phase >= STANCE:
                self.planted[side] = None
                out.append(None)
                continue
            if self.planted[side] is None:
                x = self.half_width_m if side == 0 else -self.half_width_m
                landed = frame - phase  # the frame this stance began (before the walk, for the first)
                self.planted[side] = world_from_local(self.start, [x, self.speed * landed / FPS + self.ahead_m])
            out.append(self.planted[side])
        return out


def summary(start, end, turned, poses, inputs, errors):
    h = start["heading_rad"]
    dx, dz = end["origin_m"][0] - start["origin_m"][0], end["origin_m"][1] - start["origin_m"][1]
    return {"forward_m": math.sin(h) * dx + math.cos(h) * dz, "left_m": math.cos(h) * dx - math.sin(h) * dz,
            "turned_rad": turned, "poses": poses, "inputs": inputs, "errors": errors}


def run(url, mode, seconds, token=None, send_frame_tick=True):
    ws = WebSocket(url, "touchwalker.json")
    send = lambda m: ws.send_text(json.dumps(m, separators=(",", ":")))  # noqa: E731
    hello = {"type": "hello", "protocol": 1, "client": "world_walker.py", "mode": mode}
    if token:
        hello["token"] = token
    send(hello)
    kind, data = ws.recv()
    reply = json.loads(data)
    if reply.get("type") != "hello":
        raise SystemExit(f"refused: {reply}")
    start = reply["pose"]["avatar"]
    state = {"pose": reply["pose"], "poses": 0, "errors": [], "turned": 0.0, "closed": False}
    lock = threading.Lock()
    got_pose = threading.Event()

    def reader():
        while True:
            kind, data = ws.recv()
            if kind == "close":
                state["closed"] = True
                got_pose.set()
                return
            message = json.loads(data)
            with lock:
                if message["type"] == "pose":
                    before = state["pose"]["avatar"]["heading_rad"]
                    delta = message["avatar"]["heading_rad"] - before
                    state["turned"] += math.atan2(math.sin(delta), math.cos(delta))
                    state["pose"] = message
                    state["poses"] += 1
                    got_pose.set()
                elif message["type"] == "event":
                    state["errors"].append(message["code"])
                    got_pose.set()  # a refused lockstep input gets an event instead of a pose

    threading.Thread(target=reader, daemon=True).start()
    planner = Planner(start)
    steps = round(seconds * FPS)
    began = time.monotonic()
    for i in range(steps):
        if mode == "realtime":
            # The client's own 30 Hz clock, as a tablet's timer.
            wait = began + i / FPS - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        with lock:
            pose = state["pose"]
        world = planner.feet(i)
        feet = [None if p is None else local_from_world(pose["avatar"], p) for p in world]
        message = {"type": "input", "seq": i, "client_time_ms": (time.monotonic() - began) * 1e3,
                   "left": feet[0], "right": feet[1], "turn_rad": 0.0}
        if send_frame_tick:
            message["frame_tick"] = pose["tick"]
        send(message)
        if mode == "lockstep":
            got_pose.wait(30)
            got_pose.clear()
    if mode == "realtime":
        time.sleep(0.5)  # the last inputs' poses
    send({"type": "bye", "reason": "walk finished"})
    with lock:
        return summary(start, state["pose"]["avatar"], state["turned"], state["poses"], steps, state["errors"])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--token")
    ap.add_argument("--no-frame-tick", action="store_true", help="leave frame_tick out (the server then "
                    "takes the feet in the frame of the tick that applies them)")
    args = ap.parse_args()
    print(json.dumps(run(args.url, args.mode, args.seconds, args.token, not args.no_frame_tick)))


if __name__ == "__main__":
    sys.exit(main())
