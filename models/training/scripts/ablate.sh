#!/usr/bin/env bash
# Trains the paper's ablation variants with the shipped model's recipe at one budget and
# evaluates every one: teacher-forced steps, then two rollout rounds (dataset build
# --rollout-model, fine-tune), as models/README.md ships, with the same learning rates. Writes
# runs/ablation/<variant>/{motionnet.onnx, eval.json, eval-runtime.json, traces.json,
# traces-runtime.json, log.txt} and prints the tables (scripts/ablation_table.py).
#   bash scripts/ablate.sh <teacher-forced steps> <steps per rollout round> [variant ...]
# (run from models/training; the shipped model: 30000 10000)
set -euo pipefail
tf_steps=${1:?usage: ablate.sh <teacher-forced steps> <steps per rollout round> [variant ...]}
round_steps=${2:?usage: ablate.sh <teacher-forced steps> <steps per rollout round> [variant ...]}
shift 2
repo=$(cd ../.. && pwd)
bvh="$repo/../shared/data/bandai-namco-locomotion"
traces="$repo/docs/examples/traces"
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
# The shipped schedule: each stage's peak and floor learning rate.
lr=(3e-4 1e-4 5e-5)
lr_min=(1e-5 1e-5 5e-6)
variants=("$@")
[ ${#variants[@]} -eq 0 ] && variants=(full no-transnet-no-gru no-transnet no-gru no-fk no-dir no-ct no-ct-trans)
[ -d "$repo/build/dataset" ] || "$server" dataset build --bvh "$bvh" --mirror --out "$repo/build/dataset"
for v in "${variants[@]}"; do
  [ -n "${flags[$v]+set}" ] || { echo "unknown variant: $v (one of: ${!flags[*]})" >&2; exit 2; }
  run="runs/ablation/$v"
  if [ -f "$run/traces-runtime.json" ]; then echo "== $v: done already"; continue; fi
  mkdir -p "$run"
  start=$SECONDS
  data="$repo/build/dataset"
  init=()
  for stage in 0 1 2; do
    steps=$([ "$stage" -eq 0 ] && echo "$tf_steps" || echo "$round_steps")
    echo "== $v: stage $stage of 2, $steps steps, lr ${lr[$stage]} -> ${lr_min[$stage]} ${flags[$v]}"
    # shellcheck disable=SC2086
    python3 -m touchwalker_train.train --data "$data" --run "$run/stage$stage" --steps "$steps" \
      --lr "${lr[$stage]}" --lr-min "${lr_min[$stage]}" --checkpoint-every "$steps" "${init[@]}" \
      ${flags[$v]} --export "$run/stage$stage.onnx"
    init=(--init "$run/stage$stage/checkpoint.pt")
    [ "$stage" -eq 2 ] && break
    rm -rf "$repo/build/ablation-rollout"
    "$server" dataset build --bvh "$bvh" --mirror --rollout-model "$run/stage$stage.onnx" \
      --out "$repo/build/ablation-rollout"
    data="$repo/build/ablation-rollout"
  done
  rm -rf "$repo/build/ablation-rollout"
  cp "$run/stage2.onnx" "$run/motionnet.onnx"
  cp "$run/stage2.json" "$run/motionnet.json"
  model="$run/motionnet.onnx"
  "$server" eval --model "$model" --bvh "$bvh" --split validation --foot-lock 0 --no-stand --json "$run/eval.json"
  "$server" eval --model "$model" --bvh "$bvh" --split validation --json "$run/eval-runtime.json"
  "$server" eval --model "$model" --traces "$traces" --foot-lock 0 --no-stand --json "$run/traces.json"
  "$server" eval --model "$model" --traces "$traces" --json "$run/traces-runtime.json"
  echo "== $v: $(((SECONDS - start) / 60)) min" | tee -a "$run/log.txt"
done
python3 scripts/ablation_table.py runs/ablation "${variants[@]}"
