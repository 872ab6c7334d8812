"""Prints the ablation table (markdown) from runs/ablation/<variant>/eval.json beside the paper's."""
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

root = Path(sys.argv[1])
variants = sys.argv[2:] or list(LABELS)
print("| variant | FCPE cm | FCTE % | MPJPE cm | FS cm/frame |")
print("|---|---|---|---|---|")
for v in variants:
    path = root / v / "eval.json"
    if not path.exists():
        continue
    m = json.loads(path.read_text())["overall"]
    print(f"| {LABELS.get(v, v)} | {m['fcpe_cm']:.2f} | {m['fcte_pct']:.2f} | {m['mpjpe_cm']:.2f} | {m['fs_cm']:.2f} |")
