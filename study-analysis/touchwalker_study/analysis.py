"""The paper's analysis of a study: the tables it is done on and the tests themselves.

`prepare` turns the raw tables (`load.RawStudy`) into per-participant data — the participants
with their demographics and order, questionnaire section scores per condition, task metrics per
condition and stage — and notes everything it leaves out and why. `analyse` runs the tests
(SciPy) and returns plain dicts, which the report writes out and `results.json` keeps.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import stats

from .load import STAGE_END, RawStudy

TW, VJ = "touchwalker", "joystick"
CONDITIONS = (TW, VJ)
SHORT = {TW: "TW", VJ: "VJ"}
SECTIONS = ("embodiment", "enjoyment", "immersion")
DEMOGRAPHICS = ("age", "gender", "dominant_hand", "vj_familiarity", "hand_length_cm")
# vj_familiarity 1..5: low 1–3, high 4–5 (the paper's split).
LOW_FAMILIARITY, HIGH_FAMILIARITY = (1, 3), (4, 5)
# Each task stage's metrics besides completion_time_s (docs/tasks.md); a stage not named here (a
# lab's own) gets every count or duration that is non-zero somewhere.
STAGE_METRICS = {
    "s1": ["falls"],
    "s2": ["wind_violation_s", "limit_violation_s"],
    "s3": ["falls"],
    "s4": ["button_presses"],
    "s5": ["collisions"],
    "t2": ["water_contacts"],
}
# The metrics a stage end carries, in the report's order, with their units (stage_end.json).
ALL_METRICS = [f["name"] for f in STAGE_END["fields"] if f["kind"] == "metric"]
METRIC_UNITS = {f["name"]: f["unit"] for f in STAGE_END["fields"] if f["kind"] == "metric" and "unit" in f}
STAGE_ORDER = ["s1", "s2", "s3", "s4", "s5", "t2"]
ALPHA = 0.05


@dataclass
class Study:
    """The per-participant data the tests run on, and what was left out of it."""

    source: str
    participants: pd.DataFrame  # one row per participant (index), demographics as columns
    scores: pd.DataFrame  # participant, condition, section, score, items
    metrics: pd.DataFrame  # participant, condition, stage, metric, value
    notes: list[str] = field(default_factory=list)
    questionnaire_available: bool = True


def _blank(value) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value)) or str(value).strip() == ""


def _number(value):
    """The value as a float, or None where it is blank or not a number."""
    if _blank(value):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _condition(value):
    return None if _blank(value) else str(value).strip()


def prepare(raw: RawStudy) -> Study:
    notes: list[str] = []
    tables = raw.tables
    if raw.missing:
        notes.append(f"the recording has no {', '.join(f'`{t}`' for t in raw.missing)} (recording schema v4 adds "
                     "the study tables; an export folder may lack their CSV): what needs them is left out")
    sessions = raw.sessions.copy()
    sessions["condition"] = sessions["condition"].map(_condition)

    # --- participants -------------------------------------------------------------------------
    listed = tables.get("study_participants")
    if listed is not None and len(listed):
        participants = pd.DataFrame({"participant": listed["participant"].astype(str)})
        participants["study"] = listed["study"].values
        orders, firsts = [], []
        for label, text in zip(listed["participant"], listed["order_json"]):
            try:
                order = json.loads(text)
                if not isinstance(order, list) or not all(isinstance(c, str) for c in order):
                    raise ValueError("not an array of condition names")
            except (TypeError, ValueError) as e:
                notes.append(f"participant {label}: order_json {text!r} is unreadable ({e}); order left blank")
                order = []
            orders.append(order)
            firsts.append(SHORT.get(order[0], order[0]) + " first" if order else None)
        participants["order"] = [" → ".join(SHORT.get(c, c) for c in o) for o in orders]
        participants["first"] = firsts
        participants["region_scale"] = [_number(v) for v in listed["region_scale"]]
        participants["notes"] = listed["notes"].values
        from_sessions = False
    else:
        labels = sorted({str(p) for p in sessions["participant"] if not _blank(p)})
        participants = pd.DataFrame({"participant": labels})
        for column in ("study", "order", "first", "region_scale", "notes"):
            participants[column] = None
        from_sessions = True
        if listed is not None:
            notes.append("`study_participants` is empty: the participants are the sessions' participant labels")
        else:
            notes.append("with no `study_participants` the participants are the sessions' participant labels, "
                         "with no order")
    participants = participants.set_index("participant")
    known = set(participants.index)

    # --- demographics and questionnaire answers -------------------------------------------------
    answers = tables.get("study_answers")
    scores = pd.DataFrame(columns=["participant", "condition", "section", "score", "items"])
    for item in DEMOGRAPHICS:
        participants[item] = None
    questionnaire_available = answers is not None
    if answers is not None and len(answers):
        answers = answers.copy()
        answers["condition"] = answers["condition"].map(_condition)
        answers["participant"] = answers["participant"].astype(str)
        strangers = sorted(set(answers["participant"]) - known)
        if strangers and not from_sessions:
            notes.append(f"answers of {len(strangers)} label(s) not in study_participants left out: "
                         f"{', '.join(strangers)}")
        answers = answers[answers["participant"].isin(known)]
        # Demographics: the items with no condition and no section (the example study's five, and a lab's own).
        demo = answers[answers["condition"].isna() & answers["section"].map(_blank)]
        for item in sorted(set(demo["item"]) - set(DEMOGRAPHICS)):
            participants[item] = None
        for row in demo.itertuples():
            participants.at[row.participant, row.item] = row.value
        for label, value in participants["vj_familiarity"].items():
            number = _number(value)
            if value is not None and (number is None or number != int(number) or not 1 <= number <= 5):
                notes.append(f"participant {label}: vj_familiarity {value!r} is not 1..5; left out of the "
                             "familiarity tests")
                number = None
            participants.at[label, "vj_familiarity"] = None if number is None else int(number)
        for column in ("age", "hand_length_cm"):
            participants[column] = [_number(v) for v in participants[column]]

        rated = answers[answers["section"].isin(SECTIONS)].copy()
        other = answers[~answers["section"].isin(SECTIONS) & answers["section"].map(lambda s: not _blank(s))]
        if len(other):
            notes.append(f"{len(other)} answer(s) in sections other than {', '.join(SECTIONS)} are not analysed: "
                         f"{', '.join(sorted(set(other['section'].astype(str))))}")
        bad_condition = rated[~rated["condition"].isin(CONDITIONS)]
        if len(bad_condition):
            notes.append(f"{len(bad_condition)} section answer(s) with no or an unknown condition left out "
                         f"({', '.join(sorted({str(c) for c in bad_condition['condition']}))})")
        rated = rated[rated["condition"].isin(CONDITIONS)]
        rated["number"] = [_number(v) for v in rated["value"]]
        unreadable = rated[rated["number"].isna() | (rated["number"] < 1) | (rated["number"] > 7)]
        for row in unreadable.itertuples():
            notes.append(f"participant {row.participant}, {row.condition}, item {row.item}: answer {row.value!r} "
                         "is not a number 1..7; left out of the section mean")
        rated = rated.drop(unreadable.index)
        grouped = rated.groupby(["participant", "condition", "section"])["number"]
        scores = grouped.mean().rename("score").reset_index()
        scores["items"] = grouped.count().values
        # Fewer items than the most anyone answered for that section: said, still averaged.
        full = scores.groupby("section")["items"].transform("max")
        for row, most in zip(scores.itertuples(), full):
            if row.items < most:
                notes.append(f"participant {row.participant}, {row.condition}, {row.section}: mean of the "
                             f"{row.items} of {most} item(s) with a usable answer")
    elif answers is not None:
        notes.append("`study_answers` is empty: no demographics or questionnaire answers")

    # --- steps done -----------------------------------------------------------------------------
    steps = tables.get("study_steps")
    participants["steps"] = None
    if steps is not None and len(steps):
        for label, group in steps.groupby(steps["participant"].astype(str)):
            if label in known:
                done = sum(not _blank(v) for v in group["ended_ms"])
                participants.at[label, "steps"] = f"{done}/{len(group)}"

    # --- task metrics from task:stage_end marks ---------------------------------------------------
    by_session = sessions.set_index("session_id")
    rows = []
    unknown_sessions: set[str] = set()
    seen: dict[tuple, int] = {}
    tutorial = 0
    for mark in raw.marks.itertuples():
        if mark.session_id not in by_session.index:
            continue
        session = by_session.loc[mark.session_id]
        label = None if _blank(session["participant"]) else str(session["participant"])
        if label not in known:
            unknown_sessions.add(f"{mark.session_id} ({label or 'no participant label'})")
            continue
        condition = session["condition"]
        if condition not in CONDITIONS:
            notes.append(f"session {mark.session_id}: condition {condition!r} is not {' or '.join(CONDITIONS)}; "
                         "its marks are left out")
            continue
        try:
            data = json.loads(mark.data)
            stage = str(data["stage"])
        except (TypeError, ValueError, KeyError) as e:
            notes.append(f"session {mark.session_id}: a {STAGE_END['label']} mark with unreadable data left out ({e})")
            continue
        if stage.startswith("tutorial"):
            tutorial += 1
            continue
        key = (label, condition, stage)
        seen[key] = seen.get(key, 0) + 1
        for metric in ALL_METRICS:
            if metric in data:
                rows.append({"participant": label, "condition": condition, "stage": stage, "metric": metric,
                             "value": _number(data[metric]), "time_ms": _number(mark.time_ms) or 0})
    if unknown_sessions:
        notes.append(f"{len(unknown_sessions)} session(s) with task marks whose participant is not in the study left "
                     f"out: {', '.join(sorted(unknown_sessions))}")
    for (label, condition, stage), count in sorted(seen.items()):
        if count > 1:
            notes.append(f"participant {label}, {condition}, stage {stage}: {count} stage ends; the last is used")
    metrics = pd.DataFrame(rows, columns=["participant", "condition", "stage", "metric", "value", "time_ms"])
    if len(metrics):
        metrics = metrics.sort_values("time_ms", kind="stable")
        metrics = metrics.groupby(["participant", "condition", "stage", "metric"]).tail(1)
        metrics = metrics[metrics.apply(_metric_applies, axis=1, args=(metrics,))]
        metrics = metrics.drop(columns="time_ms").reset_index(drop=True)
    else:
        metrics = metrics.drop(columns="time_ms")
    if tutorial:
        notes.append(f"{tutorial} tutorial stage end(s) are practice and not analysed")

    # Who lacks a condition altogether (questionnaire and tasks): out of every paired test.
    for label in participants.index:
        have = set(scores[scores["participant"] == label]["condition"]) | \
            set(metrics[metrics["participant"] == label]["condition"])
        lacking = [c for c in CONDITIONS if c not in have]
        if len(lacking) == len(CONDITIONS):
            notes.append(f"participant {label}: no post-task answers and no task stage ends (in the participants "
                         "table only)")
        elif lacking:
            notes.append(f"participant {label}: nothing for {lacking[0]} (no answers, no stage ends): out of "
                         "every paired test")

    participants["sessions"] = [int((sessions["participant"] == p).sum()) for p in participants.index]
    return Study(raw.source, participants, scores, metrics, notes, questionnaire_available)


def _metric_applies(row, metrics) -> bool:
    if row["metric"] == "completion_time_s":
        return True
    named = STAGE_METRICS.get(row["stage"])
    if named is not None:
        return row["metric"] in named
    values = metrics[(metrics["stage"] == row["stage"]) & (metrics["metric"] == row["metric"])]["value"]
    return bool((values.fillna(0) != 0).any())


def stage_key(stage: str):
    return (STAGE_ORDER.index(stage), stage) if stage in STAGE_ORDER else (len(STAGE_ORDER), stage)


# --- the tests --------------------------------------------------------------------------------


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*args, **kwargs)


def _f(x):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def describe(values) -> dict:
    """n, median, quartiles (linear interpolation, numpy's default), mean, SD (n - 1)."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=float)
    if not len(v):
        return {"n": 0, "median": None, "q1": None, "q3": None, "iqr": None, "mean": None, "sd": None}
    q1, q3 = np.percentile(v, [25, 75])
    return {"n": int(len(v)), "median": float(np.median(v)), "q1": float(q1), "q3": float(q3),
            "iqr": float(q3 - q1), "mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else None}


def paired(frame: pd.DataFrame, value: str) -> pd.DataFrame:
    """Participants with a value in both conditions: columns touchwalker, joystick, diff (TW − VJ)."""
    wide = frame.pivot_table(index="participant", columns="condition", values=value, aggfunc="first")
    for c in CONDITIONS:
        if c not in wide.columns:
            wide[c] = np.nan
    wide = wide[list(CONDITIONS)].astype(float).dropna()
    wide["diff"] = wide[TW] - wide[VJ]
    return wide


def unpaired(frame: pd.DataFrame, value: str) -> dict:
    """Participants with a value in one condition only: {participant: the condition they lack}."""
    have = frame.dropna(subset=[value]).groupby("participant")["condition"].agg(set)
    return {p: " and ".join(c for c in CONDITIONS if c not in got) for p, got in have.items()
            if not set(CONDITIONS) <= got}


def wilcoxon(tw, vj) -> dict:
    d = np.asarray(tw, float) - np.asarray(vj, float)
    out = {"test": "Wilcoxon signed-rank", "n": int(len(d)), "zero_differences": int((d == 0).sum())}
    if len(d) == 0:
        return {**out, "skipped": "no participant has both conditions"}
    if not (d != 0).any():
        return {**out, "skipped": f"all {len(d)} paired differences are zero: nothing to rank"}
    res = _quiet(stats.wilcoxon, tw, vj)
    out.update(statistic=_f(res.statistic), p=_f(res.pvalue))
    nonzero = int((d != 0).sum())
    if nonzero < 6:
        out["caveat"] = (f"{nonzero} non-zero difference(s): a two-sided signed-rank p cannot go below 0.05 with "
                         "fewer than 6")
    if out["zero_differences"]:
        out.setdefault("caveat", "")
        out["caveat"] = (out["caveat"] + "; " if out["caveat"] else "") + \
            f"{out['zero_differences']} zero difference(s) dropped (zero_method='wilcox')"
    return out


def paired_test(tw, vj) -> dict:
    """Paired t-test where Shapiro–Wilk does not reject normality of the differences (p > 0.05), else Wilcoxon."""
    d = np.asarray(tw, float) - np.asarray(vj, float)
    n = len(d)
    if n < 3:
        return {"test": None, "n": n, "skipped": f"{n} complete pair(s): Shapiro–Wilk needs 3, and so does any "
                "useful paired test"}
    if not (d != 0).any():
        return {"test": None, "n": n, "skipped": f"all {n} paired differences are zero: the conditions do not "
                "differ on this metric"}
    if np.ptp(d) == 0:
        result = wilcoxon(tw, vj)
        result["why"] = "every difference is the same (zero range): normality cannot be judged"
        return result
    sw = _quiet(stats.shapiro, d)
    shapiro = {"W": _f(sw.statistic), "p": _f(sw.pvalue)}
    if sw.pvalue > ALPHA:
        res = _quiet(stats.ttest_rel, tw, vj)
        return {"test": "paired t-test", "n": n, "shapiro": shapiro, "statistic": _f(res.statistic),
                "df": int(res.df), "p": _f(res.pvalue),
                "why": f"Shapiro–Wilk on the differences p = {sw.pvalue:.3g} > 0.05: normality not rejected"}
    result = wilcoxon(tw, vj)
    result.update(shapiro=shapiro, why=f"Shapiro–Wilk on the differences p = {sw.pvalue:.3g} ≤ 0.05: not normal")
    return result


def familiarity_groups(diffs: pd.Series, familiarity: pd.Series) -> dict:
    """Mann–Whitney U (two-sided) of the TW − VJ differences, low (1–3) vs high (4–5) familiarity."""
    fam = familiarity.reindex(diffs.index)
    low = diffs[fam.between(*LOW_FAMILIARITY)]
    high = diffs[fam.between(*HIGH_FAMILIARITY)]
    out = {"test": "Mann–Whitney U", "n_low": int(len(low)), "n_high": int(len(high)),
           "median_low": _f(low.median()) if len(low) else None,
           "median_high": _f(high.median()) if len(high) else None,
           "without_familiarity": int(fam.isna().sum())}
    if not len(low) or not len(high):
        return {**out, "skipped": f"a group is empty (low {len(low)}, high {len(high)})"}
    res = _quiet(stats.mannwhitneyu, low.values, high.values, alternative="two-sided")
    return {**out, "statistic": _f(res.statistic), "p": _f(res.pvalue)}


def familiarity_correlation(diffs: pd.Series, familiarity: pd.Series) -> dict:
    fam = familiarity.reindex(diffs.index)
    keep = fam.notna()
    x, y = fam[keep].astype(float).values, diffs[keep].values
    out = {"test": "Spearman", "n": int(keep.sum())}
    if len(x) < 3:
        return {**out, "skipped": f"{len(x)} participant(s) with a familiarity and both conditions: needs 3"}
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        which = "familiarity" if np.ptp(x) == 0 else "the difference"
        return {**out, "skipped": f"{which} is the same for everyone: the correlation is undefined"}
    res = _quiet(stats.spearmanr, x, y)
    return {**out, "rho": _f(res.statistic), "p": _f(res.pvalue)}


def analyse(study: Study) -> dict:
    results: dict = {"source": study.source, "participants": int(len(study.participants)), "sections": {},
                     "tasks": []}
    familiarity = pd.to_numeric(study.participants["vj_familiarity"], errors="coerce")
    for section in SECTIONS:
        scores = study.scores[study.scores["section"] == section]
        entry = {"describe": {c: describe(scores[scores["condition"] == c]["score"].tolist()) for c in CONDITIONS}}
        pairs = paired(scores, "score") if len(scores) else paired(
            pd.DataFrame(columns=["participant", "condition", "score"]), "score")
        entry["pairs"] = {p: {"tw": float(r[TW]), "vj": float(r[VJ]), "diff": float(r["diff"])}
                          for p, r in pairs.iterrows()}
        entry["unpaired"] = unpaired(scores, "score")
        entry["wilcoxon"] = wilcoxon(pairs[TW].values, pairs[VJ].values)
        entry["mann_whitney"] = familiarity_groups(pairs["diff"], familiarity)
        entry["spearman"] = familiarity_correlation(pairs["diff"], familiarity)
        results["sections"][section] = entry
    metrics = study.metrics
    keys = sorted({(s, m) for s, m in zip(metrics["stage"], metrics["metric"])},
                  key=lambda k: (stage_key(k[0]), ALL_METRICS.index(k[1])))
    for stage, metric in keys:
        rows = metrics[(metrics["stage"] == stage) & (metrics["metric"] == metric)]
        pairs = paired(rows, "value")
        results["tasks"].append({
            "stage": stage, "metric": metric,
            "describe": {c: describe(rows[rows["condition"] == c]["value"].tolist()) for c in CONDITIONS},
            "pairs": {p: {"tw": float(r[TW]), "vj": float(r[VJ])} for p, r in pairs.iterrows()},
            "unpaired": unpaired(rows, "value"),
            "test": paired_test(pairs[TW].values, pairs[VJ].values),
        })
    results["notes"] = list(study.notes)
    return results
