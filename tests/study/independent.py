"""SciPy computed directly on a study recording's raw tables, independently of touchwalker_study (this
module never imports it), and the check that an `analyze` output agrees with it: results.json to
1e-9 and the p-values as report.md prints them. Used by test_study_analysis.py; any end-to-end study
test can call it on its own recording:

    expected = expected_stats(lambda sql: sqlite3.connect(db).execute(sql).fetchall())
    check_agrees(json.loads(results_json), report_md, expected)
    check_report_files(out_dir, results)   # every table and figure, each linked from report.md

`fetch(sql)` returns rows; the SQL is plain SELECTs that SQLite and PostgreSQL both run.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy import stats

TW, VJ = "touchwalker", "joystick"
SECTIONS = ["embodiment", "enjoyment", "immersion"]
# The metrics each stage must report (docs/tasks.md), besides completion_time_s.
STAGE_METRICS = {"s1": ["falls"], "s2": ["wind_violation_s", "limit_violation_s"], "s3": ["falls"],
                 "s4": ["button_presses"], "s5": ["collisions"], "t2": ["water_contacts"]}
EXPECTED = sorted((stage, metric) for stage, extra in STAGE_METRICS.items() for metric in ["completion_time_s", *extra])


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
