#!/usr/bin/env bash
# Trains the paper's ablation variants with one training budget each and evaluates every one
# autoregressively on the validation clips; writes runs/ablation/<variant>/{motionnet.onnx,eval.json}
# and prints a markdown table (scripts/ablation_table.py).
#   bash scripts/ablate.sh <steps> [variant ...]     (run from models/training)
set -euo pipefail
steps=${1:?usage: ablate.sh <steps> [variant ...]}
shift || true
repo=$(cd ../.. && pwd)
data="$repo/build/dataset"
server="$repo/target/release/touchwalker-server"
declare -A flags=(
  [full]=""
  [no-transnet-no-gru]="--no-transnet --no-gru"
  [no-transnet]="--no-transnet"
  [no-gru]="--no-gru"
  [no-fk]="--w-fk 0"
  [no-dir]="--w-dir 0"
  [no-ct]="--w-ct 0"
  [no-ct-trans]="--w-ct-trans 0"
)
variants=("$@")
[ ${#variants[@]} -eq 0 ] && variants=(full no-transnet-no-gru no-transnet no-gru no-fk no-dir no-ct no-ct-trans)
for v in "${variants[@]}"; do
  run="runs/ablation/$v"
  echo "== $v: $steps steps ${flags[$v]}"
  # shellcheck disable=SC2086
  python3 -m touchwalker_train.train --data "$data" --run "$run" --steps "$steps" --resume \
    --checkpoint-every "$steps" ${flags[$v]} --export "$run/motionnet.onnx"
  "$server" eval --model "$run/motionnet.onnx" --bvh "$repo/../shared/data/bandai-namco-locomotion" \
    --split validation --json "$run/eval.json"
done
python3 scripts/ablation_table.py runs/ablation "${variants[@]}"
