"""The study report: `report.md` with PNG box plots (figures/), the tables as CSV (tables/) and every
number in `results.json`, in one output folder.
"""

from __future__ import annotations

import json
import math
import platform
from datetime import datetime, timezone
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import scipy  # noqa: E402

from .analysis import (CONDITIONS, METRIC_UNITS, SECTIONS, SHORT, TW, VJ, Study)  # noqa: E402

COLOURS = {TW: "#2a7fba", VJ: "#e08a2c"}
LABELS = {TW: "TouchWalker (TW)", VJ: "virtual joystick (VJ)"}
PARTICIPANT_COLUMNS = [("participant", "participant"), ("study", "study"), ("order", "order"), ("age", "age"),
                       ("gender", "gender"), ("dominant_hand", "dominant hand"),
                       ("vj_familiarity", "VJ familiarity (1–5)"), ("hand_length_cm", "hand length cm"),
                       ("region_scale", "touch region ×"), ("steps", "steps done"), ("sessions", "sessions"),
                       ("notes", "notes")]


def fmt(x, digits=4) -> str:
    """A number as the report writes it: 4 significant digits, blank for none."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{x:.{digits}g}"


def _cell(x) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    if isinstance(x, float):
        return fmt(x) if x != int(x) else str(int(x))
    return str(x).replace("|", "\\|").replace("\n", " ")


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_cell(c) if not isinstance(c, str) else c.replace("|", "\\|") for c in row) + " |"
              for row in rows]
    return "\n".join(lines)


def _summary(d: dict) -> str:
    if not d["n"]:
        return "n 0"
    return f"n {d['n']}, {fmt(d['median'])} [{fmt(d['q1'])}–{fmt(d['q3'])}]"


def metric_title(metric: str) -> str:
    unit = METRIC_UNITS.get(metric)
    name = metric.removesuffix("_s").replace("_", " ")
    return f"{name} ({unit})" if unit else name


def _boxplot(ax, groups: list[list[float]], positions, colours, paired_lines=None):
    """Boxes (median, IQR, whiskers 1.5 IQR) with every participant as a dot; pairs joined by thin lines."""
    data = [g if len(g) else [np.nan] for g in groups]
    parts = ax.boxplot(data, positions=positions, widths=0.55, patch_artist=True, showfliers=False,
                       medianprops={"color": "black"})
    for box, colour in zip(parts["boxes"], colours):
        box.set_facecolor(colour)
        box.set_alpha(0.45)
    rng = np.random.default_rng(0)
    for pos, values, colour in zip(positions, groups, colours):
        x = pos + rng.uniform(-0.08, 0.08, len(values))
        ax.scatter(x, values, s=14, color=colour, edgecolor="black", linewidth=0.4, zorder=3)
    for (a, b), pairs in (paired_lines or {}).items():
        for y0, y1 in pairs:
            ax.plot([a, b], [y0, y1], color="grey", linewidth=0.5, alpha=0.6, zorder=2)


def questionnaire_figure(study: Study, results: dict, path: Path):
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    groups, positions, colours, ticks, lines = [], [], [], [], {}
    for i, section in enumerate(SECTIONS):
        scores = study.scores[study.scores["section"] == section]
        for j, condition in enumerate(CONDITIONS):
            groups.append(scores[scores["condition"] == condition]["score"].astype(float).tolist())
            positions.append(i * 3 + j)
            colours.append(COLOURS[condition])
        ticks.append(i * 3 + 0.5)
        pairs = results["sections"][section]["pairs"]
        lines[(i * 3, i * 3 + 1)] = [(p["tw"], p["vj"]) for p in pairs.values()]
    _boxplot(ax, groups, positions, colours, lines)
    for i, section in enumerate(SECTIONS):
        w = results["sections"][section]["wilcoxon"]
        label = f"p = {fmt(w['p'], 3)}" if w.get("p") is not None else "no test"
        ax.text(i * 3 + 0.5, 7.35, label, ha="center", fontsize=8)
    ax.set_xticks(ticks, [s.capitalize() for s in SECTIONS])
    ax.set_ylim(0.5, 7.7)
    ax.set_yticks(range(1, 8))
    ax.set_ylabel("section mean (Likert 1–7)")
    ax.set_title("Post-task questionnaire by condition (Wilcoxon signed-rank p)", fontsize=10)
    ax.legend(handles=[plt.Rectangle((0, 0), 1, 1, color=COLOURS[c], alpha=0.6) for c in CONDITIONS],
              labels=[LABELS[c] for c in CONDITIONS], fontsize=8, loc="lower right")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def familiarity_figure(study: Study, results: dict, path: Path):
    fig, axes = plt.subplots(1, len(SECTIONS), figsize=(9, 3.2), sharey=True)
    fam = pd.to_numeric(study.participants["vj_familiarity"], errors="coerce")
    for ax, section in zip(axes, SECTIONS):
        pairs = results["sections"][section]["pairs"]
        x = [fam.get(p, np.nan) for p in pairs]
        y = [v["diff"] for v in pairs.values()]
        ax.scatter(x, y, s=18, color="#555", zorder=3)
        ax.axhline(0, color="grey", linewidth=0.6)
        ax.axvline(3.5, color="grey", linewidth=0.6, linestyle=":")
        s = results["sections"][section]["spearman"]
        rho = f"ρ = {fmt(s['rho'], 3)}, p = {fmt(s['p'], 3)}" if s.get("rho") is not None else "ρ undefined"
        ax.set_title(f"{section.capitalize()}: {rho}", fontsize=9)
        ax.set_xlim(0.5, 5.5)
        ax.set_xticks(range(1, 6))
        ax.set_xlabel("VJ familiarity (low 1–3 | high 4–5)", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("TW − VJ section mean")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def task_figure(study: Study, entry: dict, path: Path):
    rows = study.metrics[(study.metrics["stage"] == entry["stage"]) & (study.metrics["metric"] == entry["metric"])]
    groups = [rows[rows["condition"] == c]["value"].dropna().astype(float).tolist() for c in CONDITIONS]
    fig, ax = plt.subplots(figsize=(3.6, 3.4))
    _boxplot(ax, groups, [0, 1], [COLOURS[c] for c in CONDITIONS],
             {(0, 1): [(p["tw"], p["vj"]) for p in entry["pairs"].values()]})
    ax.set_xticks([0, 1], [f"{SHORT[c]} (n {len(g)})" for c, g in zip(CONDITIONS, groups)])
    ax.set_xlim(-0.6, 1.6)
    test = entry["test"]
    sub = f"{test['test']}: p = {fmt(test['p'], 3)}" if test.get("p") is not None else "no test"
    ax.set_title(f"{entry['stage']}: {metric_title(entry['metric'])}\n{sub}", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _test_cells(test: dict) -> list[str]:
    if test.get("skipped"):
        return ["–", "–", "–", f"not run: {test['skipped']}"]
    if test["test"] == "paired t-test":
        stat = f"t({test['df']}) = {fmt(test['statistic'])}"
    else:
        stat = f"W = {fmt(test['statistic'])}"
    why = test.get("why", "")
    if test.get("caveat"):
        why = f"{why}; {test['caveat']}" if why else test["caveat"]
    return [test["test"], stat, fmt(test["p"]), why]


def _questionnaire(study: Study, results: dict, md: list[str], figures: Path):
    rows = []
    for section in SECTIONS:
        e = results["sections"][section]
        w, m, s = e["wilcoxon"], e["mann_whitney"], e["spearman"]
        rows.append([section, _summary(e["describe"][TW]), _summary(e["describe"][VJ]), str(w["n"]),
                     f"W = {fmt(w['statistic'])}, p = {fmt(w['p'])}" if "p" in w else f"not run: {w['skipped']}",
                     f"U = {fmt(m['statistic'])}, p = {fmt(m['p'])} (low {m['n_low']}, high {m['n_high']})"
                     if "p" in m else f"not run: {m['skipped']}",
                     f"ρ = {fmt(s['rho'])}, p = {fmt(s['p'])} (n {s['n']})" if "p" in s
                     else f"not run: {s['skipped']}"])
    md.append(_table(["section", "TW median [IQR]", "VJ median [IQR]", "pairs",
                      "Wilcoxon signed-rank TW vs VJ", "Mann–Whitney U of TW − VJ, low vs high familiarity",
                      "Spearman familiarity vs TW − VJ"], rows))
    caveats = [f"{section}: {results['sections'][section]['wilcoxon']['caveat']}" for section in SECTIONS
               if results["sections"][section]["wilcoxon"].get("caveat")]
    unpaired = [f"{section}: {p} (no {c})" for section in SECTIONS
                for p, c in results["sections"][section]["unpaired"].items()]
    md.append("")
    if caveats:
        md.append("Wilcoxon caveats: " + "; ".join(caveats) + ".\n")
    if unpaired:
        md.append("Left out of the paired tests (one condition only): " + "; ".join(unpaired) + ".\n")
    md.append("A section's score is the mean of its items a participant answered for that condition. "
              "Wilcoxon signed-rank (SciPy `wilcoxon`, zero differences dropped, exact p for small n without ties) "
              "because Likert means are ordinal; Mann–Whitney U (`mannwhitneyu`, two-sided) and Spearman "
              "(`spearmanr`) on the per-participant TW − VJ differences.\n")
    questionnaire_figure(study, results, figures / "questionnaire.png")
    familiarity_figure(study, results, figures / "familiarity.png")
    md.append("![questionnaire box plots](figures/questionnaire.png)\n")
    md.append("![familiarity vs TW − VJ](figures/familiarity.png)\n")
    score_rows = []
    for label in study.participants.index:
        cells = [label]
        for section in SECTIONS:
            for c in CONDITIONS:
                got = study.scores[(study.scores["participant"] == label) & (study.scores["section"] == section)
                                   & (study.scores["condition"] == c)]["score"]
                cells.append(fmt(float(got.iloc[0])) if len(got) else "–")
        score_rows.append(cells)
    md.append("Per participant (section mean, TW / VJ):\n")
    md.append(_table(["participant"] + [f"{s[:5]}. {SHORT[c]}" for s in SECTIONS for c in CONDITIONS], score_rows))
    md.append("")



def write(study: Study, results: dict, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    figures, tables = out / "figures", out / "tables"
    figures.mkdir(exist_ok=True)
    tables.mkdir(exist_ok=True)
    for old in figures.glob("*.png"):
        old.unlink()
    now = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    md = ["# Study report\n",
          f"Source: `{study.source}` · {results['participants']} participant(s) · generated {now} with "
          f"SciPy {scipy.__version__}, pandas {pd.__version__}, Python {platform.python_version()} "
          f"(touchwalker-study; docs/study-analysis.md).\n",
          "Conditions: **TW** = TouchWalker (`touchwalker`), **VJ** = virtual joystick (`joystick`). Every test is "
          "two-sided, α = 0.05, with no correction for multiple comparisons (as in the paper); "
          "differences are TW − VJ.\n"]

    md.append("## Left out, and why\n")
    md += [f"- {n}" for n in results["notes"]] or ["- nothing: every participant has every answer and stage"]
    md.append("")

    # --- participants ---
    p = study.participants.reset_index()
    p.to_csv(tables / "participants.csv", index=False)
    md.append("## Participants\n")
    named = {c for c, _ in PARTICIPANT_COLUMNS}
    extra = [(c, c.replace("_", " ")) for c in p.columns if c not in named and c != "first"]
    columns = PARTICIPANT_COLUMNS[:8] + extra + PARTICIPANT_COLUMNS[8:]
    md.append(_table([h for _, h in columns], [[row[c] for c, _ in columns] for _, row in p.iterrows()]))
    firsts = p["first"].value_counts()
    ages = pd.to_numeric(p["age"], errors="coerce").dropna()
    fam = pd.to_numeric(p["vj_familiarity"], errors="coerce")
    summary = [f"order: {', '.join(f'{k} {v}' for k, v in firsts.items()) or 'none assigned'}"]
    if len(ages):
        summary.append(f"age {fmt(ages.mean(), 3)} ± {fmt(ages.std(ddof=1), 3) if len(ages) > 1 else '–'} "
                       f"(mean ± SD, range {fmt(ages.min())}–{fmt(ages.max())})")
    genders = p["gender"].dropna().value_counts()
    if len(genders):
        summary.append("gender " + ", ".join(f"{k} {v}" for k, v in genders.items()))
    summary.append(f"VJ familiarity low (1–3) {int(fam.between(1, 3).sum())}, high (4–5) "
                   f"{int(fam.between(4, 5).sum())}, unknown {int(fam.isna().sum())}")
    md.append("\n" + "; ".join(summary) + ".\n")

    # --- questionnaire ---
    md.append("## Questionnaire (post-task, per condition)\n")
    study.scores.to_csv(tables / "section_scores.csv", index=False)
    if study.scores.empty:
        why = "the recording has no `study_answers` table" if not study.questionnaire_available else \
            "no post-task answers in the sections " + ", ".join(SECTIONS)
        md.append(f"Not analysed: {why}.\n")
    else:
        _questionnaire(study, results, md, figures)

    # --- task metrics ---
    md.append("## Task metrics (from `task:stage_end` marks)\n")
    study.metrics.to_csv(tables / "task_metrics.csv", index=False)
    if not results["tasks"]:
        md.append("No task stage ends recorded for the study's participants.\n")
    rows, images = [], []
    for e in results["tasks"]:
        name = f"task-{e['stage']}-{e['metric']}.png"
        task_figure(study, e, figures / name)
        images.append(f"![{e['stage']} {e['metric']}](figures/{name})")
        rows.append([e["stage"], metric_title(e["metric"]), _summary(e["describe"][TW]), _summary(e["describe"][VJ]),
                     str(e["test"]["n"])] + _test_cells(e["test"]))
    if rows:
        md.append(_table(["stage", "metric", "TW median [Q1–Q3]", "VJ median [Q1–Q3]", "pairs", "test", "statistic",
                          "p", "why this test"], rows))
        md.append("")
        unpaired = [f"{e['stage']} {e['metric']}: {p} (no {c})" for e in results["tasks"]
                    for p, c in e["unpaired"].items()]
        if unpaired:
            md.append("Left out of the paired tests (one condition only): " + "; ".join(unpaired) + ".\n")
        md.append("Per stage and metric: median and interquartile range per condition (linear interpolation), "
                  "then on the participants with both conditions Shapiro–Wilk on the paired differences: a paired "
                  "t-test (`ttest_rel`) where normality is not rejected (p > 0.05), the Wilcoxon signed-rank test "
                  "otherwise; no test under 3 pairs or when every difference is zero.\n")
        md.append(" ".join(images) + "\n")

    md.append("## Files\n")
    md.append("`results.json` (every number above), `tables/participants.csv`, `tables/section_scores.csv`, "
              "`tables/task_metrics.csv`, `figures/*.png`.\n")
    (out / "results.json").write_text(json.dumps(results, indent=2, ensure_ascii=False) + "\n")
    report = out / "report.md"
    report.write_text("\n".join(md))
    return report
