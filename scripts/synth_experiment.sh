#!/usr/bin/env bash
# The synthetic-data proof as it was run for results/synth_experiment.md: the two trained
# models (ManyDepth, and the ablation without motion masking) train side by side, one thread
# each (on 2 cores that gives 1.6x the throughput of one run after the other), then one more
# invocation evaluates everything and writes OUT/results.md. Rerunning continues where it
# stopped. Usage: scripts/synth_experiment.sh [OUT_DIR] [extra `manydepth experiment` options]
set -euo pipefail
out=${1:-synth_experiment}
shift || true
cargo build --release
bin="$(dirname "$0")/../target/release/manydepth"
# The data set first, so that the two training runs do not both generate it.
"$bin" experiment --out "$out" --prepare-only "$@"
for v in manydepth no-motion-masking; do
  RAYON_NUM_THREADS=1 "$bin" experiment --out "$out" --variants "$v" "$@" > "$out/$v.log" 2>&1 &
done
wait
"$bin" experiment --out "$out" "$@"
