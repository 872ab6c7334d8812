"""The study analysis (issue 18 item 4) on a real recording: the real server records bot participants
playing t1 and t2 in both conditions in their counterbalanced order; the study tables hold seeded
scripted answers (study_fixture.py). `touchwalker-study analyze` must write every table and figure,
and every statistic must agree with SciPy computed directly on the raw tables — independently:
independent.py reads the recording with sqlite3/psycopg and never imports touchwalker_study.
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import study_fixture as fx  # noqa: E402
from independent import SECTIONS, check_agrees, check_report_files, expected_stats  # noqa: E402
from study_fixture import TW, VJ, harness  # noqa: E402

ROOT = fx.ROOT
SEEDS = [1, 2, 3, 4, 5, 6]
FAMILIARITY = [1, 5, 2, 4, 3, 5]
TASKS = ["t1", "t2"]


def analyze(source: str, out: Path, expect_ok=True) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "study-analysis"), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-m", "touchwalker_study", "analyze", source, "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    if expect_ok:
        assert done.returncode == 0, f"analyze failed:\n{done.stdout}\n{done.stderr}"
    return done


def export(source: str, out: Path):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "study-analysis")}
    done = subprocess.run([sys.executable, "-m", "touchwalker_study", "export", source, "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def fill_study_tables(execute, times, placeholder="?"):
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
    assert f"participant {gap}, touchwalker, immersion: mean of the 2 of 3 item(s) with a usable answer" in report
    assert f"participant {dropout}: nothing for joystick (no answers, no stage ends)" in report
    assert "participant P99: no post-task answers and no task stage ends" in report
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


def test_a_postgresql_recording_agrees_with_scipy(tmp_path, postgres):
    psycopg = pytest.importorskip("psycopg", reason="psycopg not installed: bash scripts/setup.sh")
    server = harness.Server(tmp_path, "--record", postgres.url)
    try:
        seeds = SEEDS[:4]
        times = fx.record_study(server, seeds, ["s1"], tmp_path)
    finally:
        assert server.stop() == 0, server.log_text()
    with psycopg.connect(postgres.url, autocommit=True) as conn:
        fx.insert(conn.execute, "study_participants", fx.participant_rows(seeds), "%s")
        fx.insert(conn.execute, "study_answers", fx.scripted_answers(seeds, FAMILIARITY[:4]), "%s")
        fx.insert(conn.execute, "study_steps", fx.step_rows(seeds, ["s1"], times), "%s")
    out = tmp_path / "report"
    done = analyze(postgres.url, out)
    assert "4 participants, 2 task metrics" in done.stdout, done.stdout
    results = json.loads((out / "results.json").read_text())
    keys = [("s1", "completion_time_s"), ("s1", "falls")]
    with psycopg.connect(postgres.url) as conn:
        expected = expected_stats(lambda sql: conn.execute(sql).fetchall(), keys)
    check_agrees(results, (out / "report.md").read_text(), expected, keys)
