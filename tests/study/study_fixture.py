"""A real study recording for the analysis tests: the real server records bot participants playing
the tasks in both conditions in their assigned (counterbalanced) order; the study tables (which the
server's recording schema creates) are then filled with seeded, scripted answers as the study flow
would write them (docs/study-analysis.md).

Participant labels are the bot's own (`bot-seed-N`: `touchwalker-client bot --task` names its hello's
participant after its seed), one seed per participant, used in both conditions.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "reliability"))
import harness  # noqa: E402

TW, VJ = "touchwalker", "joystick"
STUDY_ID = "touchwalker-vs-joystick-example"  # studies/example.toml's id

# The post-task form: 11 Likert items 1..7 in three sections (the example study's ids).
ITEMS = {"emb1": "embodiment", "emb2": "embodiment", "emb3": "embodiment", "emb4": "embodiment",
         "enj1": "enjoyment", "enj2": "enjoyment", "enj3": "enjoyment", "enj4": "enjoyment",
         "imm1": "immersion", "imm2": "immersion", "imm3": "immersion"}


def label(seed: int) -> str:
    return f"bot-seed-{seed}"


def order_of(index: int) -> list[str]:
    """Counterbalanced: even positions TW first, odd VJ first."""
    return [TW, VJ] if index % 2 == 0 else [VJ, TW]


def play(server: "harness.Server", seed: int, condition: str, task: str, tmp: Path) -> dict:
    """`touchwalker-client bot --task` against the server; its JSON report (every stage must finish)."""
    report = tmp / f"bot-{seed}-{condition}-{task}.json"
    done = subprocess.run([str(harness.BOT), "bot", "--url", server.url(), "--task", task, "--condition", condition,
                           "--seed", str(seed), "--json", str(report)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, f"bot {task} {condition} seed {seed} failed:\n{done.stdout}\n{done.stderr}"
    return json.loads(report.read_text())


def record_study(server: "harness.Server", seeds: list[int], tasks: list[str], tmp: Path) -> dict:
    """Plays every participant's conditions in their order, three participants at a time (as a lab with
    three tablets would); {(seed, condition): (start_ms, end_ms)}."""
    times = {}

    def participant(index: int, seed: int):
        for condition in order_of(index):
            start = int(time.time() * 1000)
            for task in tasks:
                play(server, seed, condition, task, tmp)
            times[(seed, condition)] = (start, int(time.time() * 1000))

    with ThreadPoolExecutor(3) as pool:
        for done in [pool.submit(participant, i, seed) for i, seed in enumerate(seeds)]:
            done.result()
    return times


def scripted_answers(seeds: list[int], familiarity: list[int], rng_seed: int = 18) -> list[tuple]:
    """study_answers rows: demographics (no condition: NULL, as the server writes them) and one
    post-task form per condition.

    Seeded: each item is a participant's base level plus noise; TouchWalker gets an advantage that
    shrinks with joystick familiarity, so the familiarity tests have something to find.
    """
    rng = random.Random(rng_seed)
    now = int(time.time() * 1000)
    rows = []
    for index, (seed, fam) in enumerate(zip(seeds, familiarity)):
        who = label(seed)
        demographics = {"age": str(rng.randint(19, 41)), "gender": rng.choice(["woman", "man", "non-binary"]),
                        "dominant_hand": rng.choice(["right", "right", "left"]), "vj_familiarity": str(fam),
                        "hand_length_cm": f"{rng.uniform(16.5, 20.5):.1f}"}
        for item, value in demographics.items():
            rows.append((who, "demographics", None, item, None, value, now + index))
        base = rng.randint(3, 5)
        for condition in (TW, VJ):
            lift = (3 - fam) * 0.6 + 0.8 if condition == TW else 0.0
            for item, section in ITEMS.items():
                value = min(7, max(1, round(base + lift + rng.gauss(0, 0.9))))
                rows.append((who, "post_task", condition, item, section, str(value), now + index))
    return rows


def participant_rows(seeds: list[int]) -> list[tuple]:
    now = int(time.time() * 1000)
    return [(label(seed), STUDY_ID, json.dumps(order_of(i)), now + i, [0.75, 1.0, 1.25][i % 3], None)
            for i, seed in enumerate(seeds)]


def step_rows(seeds: list[int], tasks: list[str], times: dict) -> list[tuple]:
    rows = []
    now = int(time.time() * 1000)
    for i, seed in enumerate(seeds):
        steps = [("consent", None, None), ("form", None, "demographics")]
        for condition in order_of(i):
            steps += [("task", condition, task) for task in tasks] + [("form", condition, "post_task")]
        steps.append(("thanks", None, None))
        for index, (kind, condition, ref) in enumerate(steps):
            start, end = times.get((seed, condition), (None, None)) if condition else (now, now)
            rows.append((label(seed), index, kind, condition, ref, start, end))
    return rows


def insert(execute, table: str, rows: list[tuple], placeholder: str = "?") -> None:
    for row in rows:
        execute(f"INSERT INTO {table} VALUES ({', '.join(placeholder for _ in row)})", row)
