"""An independent TouchWalker client written from docs/protocol.md, for feet that stay put in the
WORLD (a foot tracker, a replay of world positions): each foot lands half a stance ahead of the
avatar it sees and stays where it landed, and every input is sent in the avatar frame of the newest
pose received with that pose's `frame_tick` — what the document asks of such a client, however
late its inputs arrive. Standard library only; the WebSocket framing is the documented example
client's.

    python3 tests/network/world_walker.py ws://127.0.0.1:8620/ws --seconds 8 [--velocity 0 1.2]

Walks once in lockstep and once in realtime and prints one JSON line: for both, distance along the
start heading and to its left (m), turn (rad), poses, inputs and errors.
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


def summary(start, end, turned, poses, inputs, errors):
    h = start["heading_rad"]
    dx, dz = end["origin_m"][0] - start["origin_m"][0], end["origin_m"][1] - start["origin_m"][1]
    return {"forward_m": math.sin(h) * dx + math.cos(h) * dz, "left_m": math.cos(h) * dx - math.sin(h) * dz,
            "turned_rad": turned, "poses": poses, "inputs": inputs, "errors": errors}


def sliding_walk(frame, velocity=(0.0, 1.2), half_width_m=0.1):
    """TouchWalker-UI's finger walk at `velocity` (avatar-local m/s, x = left): each stance foot
    lands half a stance ahead and slides back under the body; the other foot half a cycle later."""
    feet = []
    for side in (0, 1):
        phase = (frame + side * (CYCLE // 2)) % CYCLE
        if phase >= STANCE:
            feet.append(None)
            continue
        x = half_width_m if side == 0 else -half_width_m
        ahead = STANCE / 2.0 - phase
        feet.append([x + velocity[0] / FPS * ahead, velocity[1] / FPS * ahead])
    return feet


class WorldFeet:
    """A walker whose feet stay put in the world: each foot lands half a stance ahead of the
    avatar it sees (at `velocity`, avatar-local m/s) and stays where it landed until it lifts —
    the body, not the finger, moves over it."""

    def __init__(self, velocity=(0.0, 1.2), half_width_m=0.1):
        self.velocity = velocity
        self.half_width_m = half_width_m
        self.planted = [None, None]

    def feet(self, frame, avatar):
        out = []
        for side, local in enumerate(sliding_walk(frame, self.velocity, self.half_width_m)):
            if local is None:
                self.planted[side] = None
            elif self.planted[side] is None:
                # A landing (or the walk's first frame): where the finger walk would put it now.
                self.planted[side] = world_from_local(avatar, local)
            out.append(self.planted[side])
        return out


class Session:
    """A session and a thread reading its poses."""

    def __init__(self, url, mode, token=None):
        self.ws = WebSocket(url, "touchwalker.json")
        hello = {"type": "hello", "protocol": 1, "client": "world_walker.py", "mode": mode}
        if token:
            hello["token"] = token
        self.send(hello)
        _, data = self.ws.recv()
        reply = json.loads(data)
        if reply.get("type") != "hello":
            raise SystemExit(f"refused: {reply}")
        self.start = reply["pose"]["avatar"]
        self.pose = reply["pose"]
        self.poses, self.errors, self.turned = 0, [], 0.0
        self.lock = threading.Lock()
        self.answered = threading.Event()
        threading.Thread(target=self.read, daemon=True).start()

    def send(self, message):
        self.ws.send_text(json.dumps(message, separators=(",", ":")))

    def read(self):
        while True:
            try:
                kind, data = self.ws.recv()
            except (ConnectionError, OSError):
                kind = "close"
            if kind == "close":
                self.answered.set()
                return
            message = json.loads(data)
            with self.lock:
                if message["type"] == "pose":
                    delta = message["avatar"]["heading_rad"] - self.pose["avatar"]["heading_rad"]
                    self.turned += math.atan2(math.sin(delta), math.cos(delta))
                    self.pose = message
                    self.poses += 1
                elif message["type"] == "event":
                    self.errors.append(f"{message['code']}: {message['message']}")
            self.answered.set()  # a lockstep input gets a pose, or an event when refused

    def latest(self):
        with self.lock:
            return self.pose

    def finish(self, inputs):
        with self.lock:
            result = summary(self.start, self.pose["avatar"], self.turned, self.poses, inputs, list(self.errors))
        self.answered.clear()
        self.send({"type": "bye", "reason": "walk finished"})
        self.answered.wait(5)  # the server's close
        self.ws.sock.close()
        return result


def walk_world_feet(url, mode, seconds, velocity=(0.0, 1.2), send_frame_tick=True, token=None):
    """Walks with feet that stay put in the world ([`WorldFeet`]), each input in the frame of the
    newest pose received (with its `frame_tick` unless told not to). Realtime inputs follow the
    client's own 30 Hz clock; lockstep inputs wait for their pose."""
    session = Session(url, mode, token)
    walker = WorldFeet(velocity)
    began = time.monotonic()
    steps = round(seconds * FPS)
    for i in range(steps):
        if mode == "realtime":
            wait = began + i / FPS - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        pose = session.latest()
        world = walker.feet(i, pose["avatar"])
        local = [None if p is None else local_from_world(pose["avatar"], p) for p in world]
        message = {"type": "input", "seq": i, "client_time_ms": (time.monotonic() - began) * 1e3,
                   "left": local[0], "right": local[1], "turn_rad": 0.0}
        if send_frame_tick:
            message["frame_tick"] = pose["tick"]
        session.answered.clear()
        session.send(message)
        if mode == "lockstep":
            session.answered.wait(30)
    if mode == "realtime":
        time.sleep(0.5)
    return session.finish(steps)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--velocity", type=float, nargs=2, default=[0.0, 1.2], metavar=("LEFT", "FORWARD"))
    ap.add_argument("--token")
    ap.add_argument("--no-frame-tick", action="store_true", help="leave frame_tick out (the server then "
                    "takes the feet in the frame of the tick that applies them)")
    args = ap.parse_args()
    velocity = tuple(args.velocity)
    lockstep = walk_world_feet(args.url, "lockstep", args.seconds, velocity, token=args.token)
    realtime = walk_world_feet(args.url, "realtime", args.seconds, velocity, not args.no_frame_tick, args.token)
    print(json.dumps({"lockstep": lockstep, "realtime": realtime}))


if __name__ == "__main__":
    sys.exit(main())
