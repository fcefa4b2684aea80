#!/usr/bin/env bash
# Not part of CI: trains MonoIndoor++ on the real HoloLens sequence of
# ../shared/data/hololens_dvmvs_000 for a fixed step budget at a small
# resolution, then reports abs_rel and delta1 of the result against the
# constant-depth baseline (median scaling makes the baseline's scale moot).
# Usage: bench/train_hololens.sh [steps] [extra clgraph train options]
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${CLGRAPH_SHARED_DIR:-../shared}/data/hololens_dvmvs_000
STEPS=${1:-300}
shift || true
OUT=runs/hololens
H=${CLGRAPH_H:-128}
W=${CLGRAPH_W:-192}
build/clgraph train --data "$DATA" --height $H --width $W --batch 4 --steps "$STEPS" --lr 1e-4 \
  --no-eval --out $OUT "$@"
echo "== trained ($STEPS steps)"
build/clgraph eval --weights $OUT/checkpoint.safetensors --data "$DATA" --protocol generic --cap 10 --json | tee $OUT/eval.json
echo "== constant-depth baseline"
build/clgraph eval --baseline --height $H --width $W --data "$DATA" --protocol generic --cap 10 --json | tee $OUT/baseline.json
