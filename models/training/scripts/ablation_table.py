"""Prints the ablation tables (markdown) from runs/ablation/<variant>/: the clip figures of the
model alone and with the runtime (eval.json, eval-runtime.json), and the trace figures of both
(traces.json, traces-runtime.json); with `--plot FILE.svg` also a bar chart of the clip figures.

    python3 scripts/ablation_table.py runs/ablation [variant ...] [--plot ../../docs/images/ablation.svg]
"""
import json
import sys
from pathlib import Path

LABELS = {
    "full": "Full model",
    "no-transnet-no-gru": "w/o TransNet & GRU (MANN-style)",
    "no-transnet": "w/o TransNet",
    "no-gru": "w/o GRU",
    "no-fk": "w/o L_FK",
    "no-dir": "w/o L_dir",
    "no-ct": "w/o L_ct",
    "no-ct-trans": "w/o L_ct_trans",
}


def load(path):
    return json.loads(path.read_text()) if path.exists() else None


def clip_cells(report):
    if report is None:
        return "– | – | – | –"
    m = report["overall"]
    return f"{m['fcpe_cm']:.2f} | {m['fcte_pct']:.2f} | {m['mpjpe_cm']:.2f} | {m['fs_cm']:.2f}"


def trace_cells(report):
    if report is None:
        return "– | – | – | – | –"
    t = report["targets"]
    lo, hi = t["walk_speed_ratio_range"]
    creep = max(t["rest_max_creep_cm_per_s"], t["lifted_max_creep_cm_per_s"])
    return (
        f"{report['overall_direction_error_deg']:.1f} | {t['walk_max_direction_error_deg']:.1f} | "
        f"{lo:.2f}–{hi:.2f} | {report['overall_speed_ratio']:.2f} | {creep:.1f}"
    )


def table(title: str, header: str, files: tuple[str, str], cells) -> None:
    """One table: a row per variant, the model alone's cells then the runtime's."""
    print(title)
    print(header)
    print("|---|" + "---:|" * (header.count("|") - 2))
    for v in variants:
        alone, runtime = (load(root / v / name) for name in files)
        print(f"| {LABELS.get(v, v)} | {cells(alone)} | {cells(runtime)} |")


def plot(path: Path) -> None:
    """The four clip metrics per variant, the model alone and with the runtime side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [("fcpe_cm", "FCPE (cm)"), ("fcte_pct", "FCTE (%)"), ("mpjpe_cm", "MPJPE (cm)"), ("fs_cm", "FS (cm/frame)")]
    sidecar = json.loads((Path(__file__).resolve().parents[2] / "motionnet.json").read_text())
    shipped = sidecar.get("metrics", {}).get("autoregressive", {}).get("overall", {})
    figure, axes = plt.subplots(1, 4, figsize=(15, 4.2), sharey=True)
    rows = range(len(variants))
    for axis, (key, title) in zip(axes, metrics):
        for offset, (name, label) in [(-0.2, ("eval.json", "model alone")), (0.2, ("eval-runtime.json", "with the runtime"))]:
            values = [(load(root / v / name) or {}).get("overall", {}).get(key, float("nan")) for v in variants]
            axis.barh([r + offset for r in rows], values, height=0.38, label=label)
        if key in shipped:
            axis.axvline(shipped[key], color="grey", linestyle=":", label="the shipped model alone (its whole budget)")
        axis.set_title(title)
    axes[0].invert_yaxis()
    axes[0].set_yticks(list(rows), [LABELS.get(v, v) for v in variants])
    handles, labels = axes[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=3, fontsize=8)
    figure.suptitle("Ablations, one budget and recipe for every variant: validation clips", fontsize=10)
    figure.tight_layout(rect=(0, 0.07, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    print(f"\nplot: {path}")


arguments = sys.argv[1:]
plot_path = None
if "--plot" in arguments:
    at = arguments.index("--plot")
    plot_path = Path(arguments[at + 1])
    del arguments[at : at + 2]
root = Path(arguments[0])
variants = [v for v in (arguments[1:] or list(LABELS)) if (root / v / "eval.json").exists()]
table("Clips (validation), model alone | with the runtime:\n",
      "| variant | FCPE cm | FCTE % | MPJPE cm | FS cm/frame | FCPE cm | FCTE % | MPJPE cm | FS cm/frame |",
      ("eval.json", "eval-runtime.json"), clip_cells)
table("\nTraces (docs/examples/traces), model alone | with the runtime: mean and worst walking direction\n"
      "error (°), walking speed ratio range, overall speed ratio, worst creep (cm/s, resting or lifted):\n",
      "| variant | dir ° | worst walk ° | walk speed | speed | creep | dir ° | worst walk ° | walk speed | speed | creep |",
      ("traces.json", "traces-runtime.json"), trace_cells)
if plot_path:
    plot(plot_path)
