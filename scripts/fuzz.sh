#!/usr/bin/env bash
# Coverage-guided fuzzing of every reader of outside bytes (fuzz/src/bin/*.rs, one file per
# target): each target runs SECONDS (default 20) under libFuzzer with AddressSanitizer, from the
# committed seeds (fuzz/seeds/<target>) and its growing corpus (fuzz/corpus/<target>, not
# committed). A panic, a hang (-timeout), more than 1 GiB resident or a single allocation over
# 256 MiB is a failure: its input lands in fuzz/artifacts/<target>/ and the script exits non-zero.
# With FUZZ_RUNS=N a target stops after N executions (SECONDS still caps it). Inputs are at most
# FUZZ_MAX_LEN bytes (8192: a server hello and a pose or two). The targets are built by cargo
# itself with the flags `cargo fuzz build -O` (cargo-fuzz 0.13) passes, less its one codegen unit
# per crate (faster to build, slower to run: fine for short runs), so nothing has to be installed;
# the machine's one stable toolchain builds them (RUSTC_BOOTSTRAP=1 lets it take the unstable
# sanitizer flag; no nightly can be fetched here). Prints one line per target with its executions,
# and writes them to build/fuzz/<target>.json (and this run's to build/fuzz/summary.json).
#
#   bash scripts/fuzz.sh            # 20 s per target
#   bash scripts/fuzz.sh 10         # 10 s per target (scripts/test.sh runs this)
#   bash scripts/fuzz.sh 600        # the long run (docs/reliability.md)
#   bash scripts/fuzz.sh 60 bvh     # some targets only
#
# Reproduce a failure: fuzz/target/x86_64-unknown-linux-gnu/release/<target> fuzz/artifacts/<target>/<file>
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT=$(pwd)
SECS=${1:-20}
shift || true
case "$SECS" in '' | *[!0-9]*) echo "fuzz.sh: SECONDS must be a whole number, not \`$SECS\`" >&2; exit 2 ;; esac

export RUSTC_BOOTSTRAP=1

cd fuzz
if [ $# -gt 0 ]; then
  TARGETS=("$@")
else
  TARGETS=()
  for file in src/bin/*.rs; do TARGETS+=("$(basename "$file" .rs)"); done
fi
for target in "${TARGETS[@]}"; do
  [ -f "src/bin/$target.rs" ] || { echo "fuzz.sh: no target \`$target\` (fuzz/src/bin/$target.rs)" >&2; exit 2; }
done

HOST=$(rustc -vV | sed -n 's/^host: //p')
SANCOV="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4"
SANCOV+=" -Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table"
SANCOV+=" -Cllvm-args=-sanitizer-coverage-trace-compares -Cllvm-args=-sanitizer-coverage-stack-depth"
SANCOV+=" -Cllvm-args=-simplifycfg-branch-fold-threshold=0 --cfg fuzzing -Zsanitizer=address"
# --target keeps the flags off build scripts, as cargo fuzz does.
RUSTFLAGS="$SANCOV ${RUSTFLAGS:-}" cargo build --manifest-path Cargo.toml --target "$HOST" --release \
  --config 'profile.release.debug="line-tables-only"' --bins
export ASAN_OPTIONS=${ASAN_OPTIONS:-detect_odr_violation=0}
BIN=${FUZZ_BIN:-target/$HOST/release}
mkdir -p "$ROOT/build/fuzz"
summary="$ROOT/build/fuzz/summary.json"
echo "[" >"$summary"
failed=0
first=1
for target in "${TARGETS[@]}"; do
  mkdir -p "corpus/$target" "seeds/$target" "artifacts/$target"
  log="$ROOT/build/fuzz/$target.log"
  status=0
  # The binary built above, run directly.
  "$BIN/$target" "corpus/$target" "seeds/$target" -artifact_prefix="artifacts/$target/" \
    -max_total_time="$SECS" -timeout=10 -rss_limit_mb=1024 -malloc_limit_mb=256 -max_len="${FUZZ_MAX_LEN:-8192}" \
    ${FUZZ_RUNS:+-runs="$FUZZ_RUNS"} -print_final_stats=1 >"$log" 2>&1 || status=$?
  runs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
  peak=$(grep -o 'stat::peak_rss_mb: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
  if [ "$status" -ne 0 ]; then
    failed=1
    echo "fuzz.sh: $target FAILED (exit $status); the input is in fuzz/artifacts/$target/, the log in $log" >&2
    grep -E 'panicked|ERROR|SUMMARY|Test unit written' "$log" | head -8 >&2 || true
  fi
  printf '%-16s %12s executions in %s s, peak RSS %s MB, %s\n' "$target" "${runs:-?}" "$SECS" "${peak:-?}" \
    "$([ "$status" -eq 0 ] && echo ok || echo FAILED)"
  [ $first -eq 1 ] || echo "," >>"$summary"
  first=0
  printf '{"target": "%s", "seconds": %s, "executions": %s, "peak_rss_mb": %s, "ok": %s, "machine": "%s"}' \
    "$target" "$SECS" "${runs:-null}" "${peak:-null}" "$([ "$status" -eq 0 ] && echo true || echo false)" \
    "$(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)" >"$ROOT/build/fuzz/$target.json"
  cat "$ROOT/build/fuzz/$target.json" >>"$summary"
done
echo "" >>"$summary"
echo "]" >>"$summary"
echo "fuzz.sh: machine $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs); summary in build/fuzz/summary.json"
exit $failed
