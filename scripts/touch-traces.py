#!/usr/bin/env python3
"""Writes the finger-following trace set (docs/touch-trace.md format) that
`touchwalker-server eval --traces` replays: planted fingers sliding under the body at the asked
velocity, in eight directions, slow, running, resting, lifted and changing, with seeded noise on
where and when fingers land.

Written independently of the bot's gait synthesizer (client/src/gait.rs) on purpose: the
evaluation should not share the assumptions of the code it helps to test.

    python3 scripts/touch-traces.py --out docs/examples/traces   # the shipped set
    python3 scripts/touch-traces.py --out /tmp/t --seed 7         # another noise draw
"""

import argparse
import json
import math
import os
import random
import sys

GROUND_SIDE_M = 2.0  # the region's ground patch (TouchRegion::DEFAULT_GROUND_SIDE_M)
SNAPSHOT_HZ = 60.0  # touch events as a tablet delivers them
HALF_SPACING_M = 0.1  # each foot's sideways offset from the body's centre line
LANDING_NOISE_M = 0.015  # std of where a finger lands
TIMING_NOISE = 0.08  # relative std of each stance's length
REACH_M = 0.9  # a finger lifts before it slides this far from the centre (the region's edge is 1 m)


def gait_for(speed):
    """(steps per second, stance share of a foot's cycle) for a speed: a walk keeps both feet
    down around each step change, a run has flight phases."""
    if speed <= 2.0:
        return 1.5 + 0.35 * speed, 0.62
    return 2.5 + 0.13 * speed, 0.36


def direction(deg):
    """Avatar-local unit vector (x = left, z = front) of a travel direction: 0 front, 90 left."""
    a = math.radians(deg)
    return (math.sin(a), math.cos(a))


class Fingers:
    """Two fingers walking: each alternates stance (planted, sliding against the travel) and swing
    (lifted); a landing starts half a stride ahead of the foot's side line."""

    def __init__(self, rng):
        self.rng = rng
        self.next_id = 1
        # per foot: None (lifted) or dict(id, pos [x, z], ends_at)
        self.stance = [None, None]
        self.next_landing = None
        self.next_side = 0

    def new_id(self):
        self.next_id += 1
        return self.next_id - 1

    def land(self, side, t, pos, duration):
        noisy = [pos[0] + self.rng.gauss(0, LANDING_NOISE_M), pos[1] + self.rng.gauss(0, LANDING_NOISE_M)]
        self.stance[side] = {"id": self.new_id(), "pos": noisy, "ends_at": t + duration}

    def lift_all(self):
        self.stance = [None, None]
        self.next_landing = None

    def walk(self, t, dt, speed, deg):
        """Advances the fingers by dt at `speed` toward `deg`. Landings alternate left and right
        on a step clock, so the feet stay in antiphase through changes of speed."""
        steps_per_s, duty = gait_for(speed)
        stance_s = duty * 2.0 / steps_per_s
        d = direction(deg)
        side_x = (HALF_SPACING_M, -HALF_SPACING_M)
        if self.next_landing is None:
            # From standing or a lift: the left finger lands first.
            self.stance = [None, None]
            self.next_landing, self.next_side = t, 0
        for side in (0, 1):
            foot = self.stance[side]
            if foot is not None:
                foot["pos"][0] -= d[0] * speed * dt
                foot["pos"][1] -= d[1] * speed * dt
                # A stance ends on time, or where the finger would leave the region (after a
                # speed-up, a stroke begun slower can reach the edge first).
                if t >= foot["ends_at"] or max(abs(c) for c in foot["pos"]) > REACH_M:
                    self.stance[side] = None
        if t >= self.next_landing:
            half = speed * stance_s / 2.0
            side = self.next_side
            landing = (side_x[side] + d[0] * half, d[1] * half)
            duration = stance_s * max(0.5, 1.0 + self.rng.gauss(0, TIMING_NOISE))
            self.land(side, t, list(landing), duration)
            self.next_landing += 1.0 / steps_per_s
            self.next_side = 1 - side

    def rest(self, t):
        """Both fingers down and still: a planted finger stays, a lifted one lands beside it."""
        self.next_landing = None
        for side in (0, 1):
            if self.stance[side] is None:
                self.land(side, t, [(HALF_SPACING_M, -HALF_SPACING_M)[side], 0.0], 1e9)
            self.stance[side]["ends_at"] = 1e9

    def touches(self):
        out = []
        for side in (0, 1):
            foot = self.stance[side]
            if foot is None:
                continue
            x, z = foot["pos"]
            u = min(1.0, max(0.0, 0.5 - x / GROUND_SIDE_M))
            v = min(1.0, max(0.0, 0.5 + z / GROUND_SIDE_M))
            out.append([foot["id"], round(u, 5), round(v, 5)])
        return out


def render(segments, seed):
    """The trace's lines for a list of segments: ("walk", deg, speed, secs), ("rest", secs),
    ("lift", secs)."""
    rng = random.Random(seed)
    fingers = Fingers(rng)
    lines = [json.dumps({"touch_trace": 1, "physical_side_cm": 6.0, "ground_side_m": GROUND_SIDE_M})]
    dt = 1.0 / SNAPSHOT_HZ
    t = 0.0
    for segment in segments:
        kind, secs = segment[0], segment[-1]
        end = t + secs
        while t < end - 1e-9:
            if kind == "walk":
                fingers.walk(t, dt, segment[2], segment[1])
            elif kind == "rest":
                fingers.rest(t)
            elif kind == "lift":
                fingers.lift_all()
            else:
                raise ValueError(f"unknown segment kind {kind!r}")
            lines.append(json.dumps({"t": round(t, 6), "touches": fingers.touches()}))
            t += dt
    return "\n".join(lines) + "\n"


DIRECTIONS = {0: "front", 45: "front-left", 90: "left", 135: "back-left", 180: "back", 225: "back-right",
              270: "right", 315: "front-right"}


def trace_set():
    """name -> segments: the shipped set."""
    traces = {}
    for deg, label in DIRECTIONS.items():
        for speed in (0.6, 1.0, 1.5):
            traces[f"walk-{label}-{speed:.1f}"] = [("walk", deg, speed, 8.0)]
    traces["slow-front-0.3"] = [("walk", 0, 0.3, 8.0)]
    traces["run-front-2.5"] = [("walk", 0, 2.5, 8.0)]
    traces["run-front-3.5"] = [("walk", 0, 3.5, 8.0)]
    traces["rest"] = [("rest", 6.0)]
    traces["walk-then-lift"] = [("walk", 0, 1.2, 3.0), ("lift", 4.0)]
    traces["run-then-lift"] = [("walk", 0, 3.5, 3.0), ("lift", 4.0)]
    traces["stop-and-go"] = [("rest", 1.5), ("walk", 0, 1.2, 3.0), ("rest", 3.0), ("walk", 0, 1.2, 3.0),
                             ("lift", 3.0), ("walk", 90, 1.0, 3.0), ("rest", 2.5)]
    traces["changes"] = [("walk", 0, 1.0, 3.0), ("walk", 90, 1.0, 3.0), ("walk", 180, 0.8, 3.0),
                         ("walk", 0, 3.0, 3.0), ("walk", 0, 1.0, 3.0), ("walk", 270, 1.0, 3.0)]
    return traces


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="directory to write <name>.jsonl into")
    parser.add_argument("--seed", type=int, default=14, help="noise seed (each trace adds its index)")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    traces = trace_set()
    for index, (name, segments) in enumerate(sorted(traces.items())):
        with open(os.path.join(args.out, f"{name}.jsonl"), "w", encoding="utf-8") as f:
            f.write(render(segments, args.seed + index))
    print(f"wrote {len(traces)} traces into {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
