"""Migrates an unversioned model sidecar (written before the formats had versions) to
`touchwalker-model` v1 in place: adds the format tag and takes the layout's per-frame parts from a
`touchwalker-dataset` v2 manifest of the same layout (Python never derives the layout itself).

    python3 scripts/migrate_sidecar_v1.py --sidecar ../motionnet.json --manifest build/any-dataset/manifest.json
"""
import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from touchwalker_train import contract  # noqa: E402

p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
p.add_argument("--sidecar", required=True)
p.add_argument("--manifest", required=True, help="a dataset manifest (v2) built for the same skeleton")
args = p.parse_args()
path = Path(args.sidecar)
old = json.loads(path.read_text())
if "format" in old:
    sys.exit(f"{path} already says its format ({old['format']} v{old.get('format_version')}); nothing to do")
manifest = json.loads(Path(args.manifest).read_text())
contract.check_format(manifest, contract.DATASET_FORMAT, contract.DATASET_FORMAT_VERSION, args.manifest)
if manifest["layout_hash"] != old["layout_hash"] or manifest["layout"]["joints"] != old["manifest"]["layout"]["joints"]:
    sys.exit(f"{args.manifest} has another layout (hash {manifest['layout_hash']}, the model's {old['layout_hash']})")
strip = lambda layout: [{k: s[k] for k in ("name", "offset", "size", "description")} for s in layout["input"] + layout["output"]]
assert strip(manifest["layout"]) == strip(old["manifest"]["layout"]), "same hash, different segments"
carried = dict(old["manifest"], layout=manifest["layout"], format_version=contract.DATASET_FORMAT_VERSION)
new = {"format": contract.SIDECAR_FORMAT, "format_version": contract.SIDECAR_FORMAT_VERSION, **old, "manifest": carried}
contract.write_sidecar(path, new)
print(f"migrated {path} to {contract.SIDECAR_FORMAT} v{contract.SIDECAR_FORMAT_VERSION}")
