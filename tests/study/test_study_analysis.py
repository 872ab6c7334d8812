"""The study analysis (issue 18 item 4) on a real recording: the real server records bot participants
playing t1 and t2 in both conditions in their counterbalanced order; the study tables hold seeded
scripted answers (study_fixture.py). `touchwalker-study analyze` must write every table and figure,
and every statistic must agree with SciPy computed here directly on the raw tables — independently:
this file reads the recording with sqlite3/psycopg and never imports touchwalker_study.
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parent))
import study_fixture as fx  # noqa: E402
from study_fixture import TW, VJ, harness  # noqa: E402

ROOT = fx.ROOT
SEEDS = [1, 2, 3, 4, 5, 6]
FAMILIARITY = [1, 5, 2, 4, 3, 5]
TASKS = ["t1", "t2"]
SECTIONS = ["embodiment", "enjoyment", "immersion"]
# The metrics each stage must report (docs/tasks.md), besides completion_time_s.
STAGE_METRICS = {"s1": ["falls"], "s2": ["wind_violation_s", "limit_violation_s"], "s3": ["falls"],
                 "s4": ["button_presses"], "s5": ["collisions"], "t2": ["water_contacts"]}
EXPECTED = sorted((stage, metric) for stage, extra in STAGE_METRICS.items() for metric in ["completion_time_s", *extra])


def analyze(source: str, out: Path, expect_ok=True) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "study"), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-m", "touchwalker_study", "analyze", source, "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    if expect_ok:
        assert done.returncode == 0, f"analyze failed:\n{done.stdout}\n{done.stderr}"
    return done


def export(source: str, out: Path):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "study")}
    done = subprocess.run([sys.executable, "-m", "touchwalker_study", "export", source, "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def fill_study_tables(execute, times, placeholder="?"):
    fx.ensure_study_tables(execute)
    fx.insert(execute, "study_participants", fx.participant_rows(SEEDS), placeholder)
    fx.insert(execute, "study_answers", fx.scripted_answers(SEEDS, FAMILIARITY), placeholder)
    fx.insert(execute, "study_steps", fx.step_rows(SEEDS, TASKS, times), placeholder)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("study")
    db = tmp / "recording.db"
    server = harness.Server(tmp, "--record", str(db))
    try:
        times = fx.record_study(server, SEEDS, TASKS, tmp)
    finally:
        assert server.stop() == 0, server.log_text()
    conn = sqlite3.connect(db)
    with conn:
        fill_study_tables(conn.execute, times)
    conn.close()
    return db


def copy_db(source: Path, target: Path) -> Path:
    """A copy through SQLite's backup (the recording is in WAL mode: copying the file alone may miss pages)."""
    src, dst = sqlite3.connect(source), sqlite3.connect(target)
    src.backup(dst)
    src.close(), dst.close()
    return target


# --- the independent computation ---------------------------------------------------------------


def expected_stats(fetch, keys=EXPECTED) -> dict:
    """Every statistic of the report, from the raw tables with numpy/SciPy only."""
    participants = {row[0] for row in fetch("SELECT participant FROM study_participants")}
    def number(text, low, high):
        try:
            value = float(text)
        except ValueError:
            return None
        return value if low <= value <= high else None

    familiarity = {p: number(v, 1, 5) for p, v in fetch(
        "SELECT participant, value FROM study_answers WHERE form = 'demographics' AND item = 'vj_familiarity'")}
    familiarity = {p: v for p, v in familiarity.items() if v is not None}
    items: dict[tuple, list[float]] = {}
    for p, condition, section, value in fetch(
            "SELECT participant, condition, section, value FROM study_answers WHERE form = 'post_task'"):
        if number(value, 1, 7) is not None:
            items.setdefault((p, condition, section), []).append(float(value))
    out = {"sections": {}, "tasks": {}}
    for section in SECTIONS:
        both = sorted(p for p in participants if (p, TW, section) in items and (p, VJ, section) in items)
        tw = np.array([np.mean(items[(p, TW, section)]) for p in both])
        vj = np.array([np.mean(items[(p, VJ, section)]) for p in both])
        d = tw - vj
        low = [d[i] for i, p in enumerate(both) if familiarity.get(p, 0) in (1, 2, 3)]
        high = [d[i] for i, p in enumerate(both) if familiarity.get(p, 0) in (4, 5)]
        # Medians per condition over everyone with a score there, paired or not.
        entry = {"n": len(both), **{f"{c}_median": float(np.median(
            [np.mean(v) for (p, cc, s), v in items.items() if (cc, s) == (c, section) and p in participants]))
            for c in (TW, VJ)}}
        entry["wilcoxon"] = stats.wilcoxon(tw, vj) if (d != 0).any() else None
        entry["mann_whitney"] = stats.mannwhitneyu(low, high, alternative="two-sided") if low and high else None
        fam = [familiarity[p] for p in both if p in familiarity]
        entry["spearman"] = stats.spearmanr(fam, [d[i] for i, p in enumerate(both) if p in familiarity])
        out["sections"][section] = entry

    sessions = {sid: (p, c) for sid, p, c in fetch("SELECT session_id, participant, condition FROM sessions")}
    last: dict[tuple, float] = {}
    for sid, data in fetch("SELECT session_id, data FROM events WHERE kind = 'mark' AND label = 'task:stage_end' "
                           "ORDER BY time_ms, event_id"):
        p, condition = sessions[sid]
        if p not in participants:
            continue
        data = json.loads(data)
        for metric in ["completion_time_s", *STAGE_METRICS.get(data["stage"], [])]:
            last[(data["stage"], metric, p, condition)] = float(data[metric])
    for stage, metric in keys:
        values = {c: {p: v for (s, m, p, cc), v in last.items() if (s, m, cc) == (stage, metric, c)}
                  for c in (TW, VJ)}
        both = sorted(set(values[TW]) & set(values[VJ]))
        tw = np.array([values[TW][p] for p in both])
        vj = np.array([values[VJ][p] for p in both])
        d = tw - vj
        entry = {c: {"n": len(values[c]), "median": float(np.median(list(values[c].values()))),
                     "q1": float(np.percentile(list(values[c].values()), 25)),
                     "q3": float(np.percentile(list(values[c].values()), 75))} for c in (TW, VJ)}
        entry["n"] = len(both)
        if len(both) < 3 or not (d != 0).any():
            entry["test"], entry["result"] = None, None
        elif np.ptp(d) == 0:
            entry["test"], entry["result"] = "Wilcoxon signed-rank", stats.wilcoxon(tw, vj)
        else:
            entry["shapiro"] = stats.shapiro(d)
            if entry["shapiro"].pvalue > 0.05:
                entry["test"], entry["result"] = "paired t-test", stats.ttest_rel(tw, vj)
            else:
                entry["test"], entry["result"] = "Wilcoxon signed-rank", stats.wilcoxon(tw, vj)
        out["tasks"][(stage, metric)] = entry
    return out


def close(a, b) -> bool:
    if a is None or b is None or (isinstance(b, float) and math.isnan(b)):
        return a is None and (b is None or math.isnan(b))
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)


def check_agrees(results: dict, report: str, expected: dict, keys=EXPECTED):
    """results.json and report.md against the independent computation; returns the tests checked."""
    checked = 0
    for section in SECTIONS:
        got, want = results["sections"][section], expected["sections"][section]
        assert got["wilcoxon"]["n"] == want["n"], section
        assert close(got["describe"][TW]["median"], want[f"{TW}_median"]), section
        assert close(got["describe"][VJ]["median"], want[f"{VJ}_median"]), section
        for name, key in [("wilcoxon", "statistic"), ("mann_whitney", "statistic")]:
            if want[name] is None:
                assert "skipped" in got[name], (section, name, got[name])
                continue
            assert close(got[name][key], float(want[name].statistic)), (section, name, got[name])
            assert close(got[name]["p"], float(want[name].pvalue)), (section, name, got[name])
            assert f"p = {got[name]['p']:.4g}" in report, (section, name)
            checked += 1
        if math.isnan(want["spearman"].statistic):
            assert "skipped" in got["spearman"], (section, got["spearman"])
        else:
            assert close(got["spearman"]["rho"], float(want["spearman"].statistic)), section
            assert close(got["spearman"]["p"], float(want["spearman"].pvalue)), section
            assert f"ρ = {got['spearman']['rho']:.4g}, p = {got['spearman']['p']:.4g}" in report, section
            checked += 1
    tasks = {(t["stage"], t["metric"]): t for t in results["tasks"]}
    assert sorted(tasks) == sorted(keys), f"task metrics in the report: {sorted(tasks)}"
    for key, want in expected["tasks"].items():
        got = tasks[key]
        for c in (TW, VJ):
            assert got["describe"][c]["n"] == want[c]["n"], key
            for q in ("median", "q1", "q3"):
                assert close(got["describe"][c][q], want[c][q]), (key, c, q, got["describe"][c], want[c])
        assert got["test"]["n"] == want["n"], key
        assert got["test"]["test"] == want["test"], (key, got["test"], want["test"])
        if want["test"] is None:
            assert "skipped" in got["test"], key
            continue
        if "shapiro" in want:
            assert close(got["test"]["shapiro"]["p"], float(want["shapiro"].pvalue)), key
        assert close(got["test"]["statistic"], float(want["result"].statistic)), (key, got["test"])
        assert close(got["test"]["p"], float(want["result"].pvalue)), (key, got["test"])
        checked += 1
    return checked


def check_report_files(out: Path, results: dict):
    report = (out / "report.md").read_text()
    for heading in ["## Participants", "## Questionnaire", "## Task metrics", "## Left out, and why"]:
        assert heading in report, heading
    figures = ["questionnaire.png", "familiarity.png"] + [f"task-{s}-{m}.png" for s, m in EXPECTED]
    for name in figures:
        path = out / "figures" / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000, path
        assert f"(figures/{name})" in report, f"{name} not in report.md"
    for table in ["participants.csv", "section_scores.csv", "task_metrics.csv"]:
        assert (out / "tables" / table).stat().st_size > 100, table
    return report


def sqlite_fetch(db: Path):
    conn = sqlite3.connect(db)
    return lambda sql: conn.execute(sql).fetchall()


# --- the tests ---------------------------------------------------------------------------------


def test_the_report_has_every_table_and_figure_and_agrees_with_scipy(recording, tmp_path):
    out = tmp_path / "report"
    done = analyze(str(recording), out)
    assert "6 participants, 13 task metrics" in done.stdout, done.stdout
    results = json.loads((out / "results.json").read_text())
    report = check_report_files(out, results)
    # The participants table: every participant with its order and demographics.
    for i, seed in enumerate(SEEDS):
        order = " → ".join("TW" if c == TW else "VJ" for c in fx.order_of(i))
        assert f"| {fx.label(seed)} | {fx.STUDY_ID} | {order} |" in report, fx.label(seed)
    assert "order: TW first 3, VJ first 3" in report
    assert "VJ familiarity low (1–3) 3, high (4–5) 3" in report
    expected = expected_stats(sqlite_fetch(recording))
    checked = check_agrees(results, report, expected)
    # Nine questionnaire tests (3 sections x Wilcoxon, Mann-Whitney, Spearman) plus the task tests run.
    assert checked >= 9 + 1, f"only {checked} statistics were comparable"
    # The choice of test is stated where it was made.
    assert "Shapiro–Wilk on the differences p =" in report or "all 6 paired differences are zero" in report


def test_an_export_folder_gives_the_same_report(recording, tmp_path):
    export(str(recording), tmp_path / "export")
    assert {p.name for p in (tmp_path / "export").iterdir()} == {
        "sessions.csv", "events.csv", "study_participants.csv", "study_answers.csv", "study_steps.csv"}
    analyze(str(recording), tmp_path / "from-db")
    analyze(str(tmp_path / "export"), tmp_path / "from-export")
    a = json.loads((tmp_path / "from-db" / "results.json").read_text())
    b = json.loads((tmp_path / "from-export" / "results.json").read_text())
    a.pop("source"), b.pop("source")
    assert a == b


def test_a_partial_study_is_analysed_and_says_what_it_left_out(recording, tmp_path):
    db = copy_db(recording, tmp_path / "partial.db")
    dropout, gap = fx.label(3), fx.label(5)
    with sqlite3.connect(db) as conn:
        # bot-seed-3 left before the joystick condition: no joystick sessions, marks or post-task form.
        conn.execute("DELETE FROM events WHERE session_id IN (SELECT session_id FROM sessions WHERE participant = ? "
                     "AND condition = 'joystick')", (dropout,))
        conn.execute("DELETE FROM frames WHERE session_id IN (SELECT session_id FROM sessions WHERE participant = ? "
                     "AND condition = 'joystick')", (dropout,))
        conn.execute("DELETE FROM sessions WHERE participant = ? AND condition = 'joystick'", (dropout,))
        conn.execute("DELETE FROM study_answers WHERE participant = ? AND condition = 'joystick'", (dropout,))
        # bot-seed-5 skipped one item; a participant was created and never came.
        conn.execute("DELETE FROM study_answers WHERE participant = ? AND item = 'imm2' AND condition = 'touchwalker'",
                     (gap,))
        # Answers that are not what the form asks: left out, said so.
        conn.execute("UPDATE study_answers SET value = 'n/a' WHERE participant = ? AND item = 'emb1' AND "
                     "condition = 'joystick'", (fx.label(4),))
        conn.execute("UPDATE study_answers SET value = '9' WHERE participant = ? AND item = 'vj_familiarity'",
                     (fx.label(6),))
        conn.execute("UPDATE study_participants SET order_json = 'TW then VJ' WHERE participant = ?",
                     (fx.label(6),))
        conn.execute("INSERT INTO study_participants VALUES ('P99', ?, '[\"touchwalker\",\"joystick\"]', 0, NULL, "
                     "'no show')", (fx.STUDY_ID,))
    out = tmp_path / "report"
    analyze(str(db), out)
    results = json.loads((out / "results.json").read_text())
    report = check_report_files(out, results)
    assert results["participants"] == 7
    for section in SECTIONS:
        assert results["sections"][section]["wilcoxon"]["n"] == 5, section
        assert results["sections"][section]["unpaired"] == {dropout: VJ}, section
    for task in results["tasks"]:
        assert task["unpaired"] == {dropout: VJ}, task
    assert f"participant {gap}, touchwalker, immersion: mean of the 2 item(s) answered" in report
    assert f"{dropout} (no joystick)" in report
    assert "| P99 |" in report
    assert f"participant {fx.label(4)}, joystick, item emb1: answer 'n/a' is not a number 1..7" in report
    assert f"participant {fx.label(6)}: vj_familiarity '9' is not 1..5" in report
    assert f"participant {fx.label(6)}: order_json 'TW then VJ' is unreadable" in report
    # Low 1-3: seeds 1, 5 (3 has no joystick); high 4-5: seeds 2, 4 (6's familiarity is unreadable).
    groups = results["sections"]["embodiment"]["mann_whitney"]
    assert (groups["n_low"], groups["n_high"], groups["without_familiarity"]) == (2, 2, 1), groups
    check_agrees(results, report, expected_stats(sqlite_fetch(db)))


def test_small_and_empty_studies_say_why_a_test_was_not_run(recording, tmp_path):
    db = copy_db(recording, tmp_path / "two.db")
    keep = (fx.label(1), fx.label(2))
    with sqlite3.connect(db) as conn:
        for table in ["study_participants", "study_answers", "study_steps", "sessions"]:
            conn.execute(f"DELETE FROM {table} WHERE participant NOT IN (?, ?)", keep)
    analyze(str(db), tmp_path / "two")
    results = json.loads((tmp_path / "two" / "results.json").read_text())
    for task in results["tasks"]:
        assert task["test"]["skipped"].startswith("2 complete pair(s): Shapiro–Wilk needs 3"), task
    for section in SECTIONS:
        assert results["sections"][section]["spearman"]["skipped"].startswith("2 participant(s)"), section
        assert "p" in results["sections"][section]["mann_whitney"], section  # one low, one high

    # No study tables at all (a recording from before schema v4): task metrics only, said so.
    bare = copy_db(recording, tmp_path / "bare.db")
    with sqlite3.connect(bare) as conn:
        for table in ["study_participants", "study_answers", "study_steps"]:
            conn.execute(f"DROP TABLE {table}")
    analyze(str(bare), tmp_path / "bare")
    report = (tmp_path / "bare" / "report.md").read_text()
    assert "the recording has no `study_participants`, `study_answers`, `study_steps`" in report
    assert "Not analysed: the recording has no `study_answers` table." in report
    assert len(json.loads((tmp_path / "bare" / "results.json").read_text())["tasks"]) == 13


def test_bad_inputs_are_refused_naming_what_is_wrong(recording, tmp_path):
    missing = analyze(str(tmp_path / "nope.db"), tmp_path / "o", expect_ok=False)
    assert missing.returncode == 1 and "nope.db: no such file or folder" in missing.stderr
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    wrong = analyze(str(text), tmp_path / "o", expect_ok=False)
    assert wrong.returncode == 1 and "notes.txt: not a SQLite file" in wrong.stderr
    # The server's own export holds frames only: the analysis says what it needs instead.
    # (One TouchWalker session: `export --all` stops at a joystick session, whose clip player has no
    # `models` row in the recording.)
    frames = tmp_path / "frames"
    frames.mkdir()
    session = sqlite_fetch(recording)("SELECT session_id FROM sessions WHERE condition = 'touchwalker'")[0][0]
    subprocess.run([str(harness.SERVER), "recordings", "export", "--db", str(recording), "--session", session,
                    "--format", "csv", "--out", str(frames / f"{session}.csv")], check=True, capture_output=True)
    only_frames = analyze(str(frames), tmp_path / "o", expect_ok=False)
    assert only_frames.returncode == 1, only_frames.stdout
    assert "needs sessions.csv and events.csv" in only_frames.stderr
    assert "writes each session's frames" in only_frames.stderr
    other = tmp_path / "other.db"
    sqlite3.connect(other).execute("CREATE TABLE t (x)").connection.commit()
    not_ours = analyze(str(other), tmp_path / "o", expect_ok=False)
    assert "no `sessions` table: not a TouchWalker recording" in not_ours.stderr


def test_a_postgresql_recording_agrees_with_scipy(tmp_path):
    psycopg = pytest.importorskip("psycopg", reason="psycopg not installed: bash scripts/setup.sh")
    pg = harness.Postgres()
    try:
        server = harness.Server(tmp_path, "--record", pg.url)
        try:
            seeds = SEEDS[:4]
            times = fx.record_study(server, seeds, ["s1"], tmp_path)
        finally:
            assert server.stop() == 0, server.log_text()
        with psycopg.connect(pg.url, autocommit=True) as conn:
            fx.ensure_study_tables(conn.execute)
            fx.insert(conn.execute, "study_participants", fx.participant_rows(seeds), "%s")
            fx.insert(conn.execute, "study_answers", fx.scripted_answers(seeds, FAMILIARITY[:4], no_condition=""),
                      "%s")
            fx.insert(conn.execute, "study_steps", fx.step_rows(seeds, ["s1"], times), "%s")
        out = tmp_path / "report"
        done = analyze(pg.url, out)
        assert "4 participants, 2 task metrics" in done.stdout, done.stdout
        results = json.loads((out / "results.json").read_text())
        keys = [("s1", "completion_time_s"), ("s1", "falls")]
        with psycopg.connect(pg.url) as conn:
            expected = expected_stats(lambda sql: conn.execute(sql).fetchall(), keys)
        check_agrees(results, (out / "report.md").read_text(), expected, keys)
    finally:
        pg.remove()
