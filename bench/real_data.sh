#!/usr/bin/env bash
# Not part of CI: trains on a real scene of ../shared/data with its last
# frames held out, then scores those frames (every one of them, not the
# twelve that train scores on the way) with the trained weights and with a
# constant depth and zero motion, and prints one markdown row of
# docs/results.md's real-data table.
#
# Usage: bench/real_data.sh SCENE MODEL STEPS [extra clgraph train options]
#   SCENE  office   hololens_dvmvs_000_train, the last 40 of 275 frames held out, frame stride 1
#          7scenes  7scenes_tsdf_fusion, the last 100 of 800 frames held out, frame stride 5 (30 fps)
#          both     the two together, the same frames held out, each at its own stride (1,5)
#   MODEL  monodepth2 (every MonoIndoor++ switch off) or monoindoor (all on)
# Environment: CLGRAPH_H, CLGRAPH_W (default 128x160), CLGRAPH_BATCH (4),
# CLGRAPH_LR (3e-4), CLGRAPH_STRIDE (the scene's: N, or N1,N2 for both), CLGRAPH_SHARED_DIR.
# Writes runs/real/SCENE_MODEL/: the run's checkpoint, log.jsonl, loss.png,
# depth.png, and eval.json and baseline.json of the held-out frames.
set -euo pipefail
cd "$(dirname "$0")/.."
SCENE=${1:?scene: office, 7scenes or both}
MODEL=${2:?model: monodepth2 or monoindoor}
STEPS=${3:?steps}
shift 3
DATA_ROOT=${CLGRAPH_SHARED_DIR:-../shared}/data
H=${CLGRAPH_H:-128}
W=${CLGRAPH_W:-160}
OUT=runs/real/${SCENE}_${MODEL}
mkdir -p "$OUT"
case "$SCENE" in
  office) DATA=$DATA_ROOT/hololens_dvmvs_000_train; SPLIT=last:40; STRIDE=1 ;;
  7scenes) DATA=$DATA_ROOT/7scenes_tsdf_fusion; SPLIT=last:100; STRIDE=5 ;;
  both)
    # A folder whose sub-folders are datasets is one sequence each, in name order.
    DATA=runs/real/both_data
    mkdir -p "$DATA"
    ln -sfn "$(realpath "$DATA_ROOT/hololens_dvmvs_000_train")" "$DATA/a_office"
    ln -sfn "$(realpath "$DATA_ROOT/7scenes_tsdf_fusion")" "$DATA/b_7scenes"
    SPLIT=last:40,100; STRIDE=1,5 ;;
  *) echo "real_data.sh: unknown scene '$SCENE' (office, 7scenes or both)" >&2; exit 2 ;;
esac
case "$MODEL" in
  monodepth2) SWITCH=--monodepth2 ;;
  monoindoor) SWITCH= ;;
  *) echo "real_data.sh: unknown model '$MODEL' (monodepth2 or monoindoor)" >&2; exit 2 ;;
esac
STRIDE=${CLGRAPH_STRIDE:-$STRIDE}
build/clgraph train --data "$DATA" --val-split "$SPLIT" --frame-stride "$STRIDE" $SWITCH --height "$H" --width "$W" \
  --batch "${CLGRAPH_BATCH:-4}" --steps "$STEPS" --lr "${CLGRAPH_LR:-3e-4}" --warmup-steps 30 --lr-cosine \
  --val-every $((STEPS / 6 > 0 ? STEPS / 6 : 1)) --out "$OUT" "$@" | tee "$OUT/train.txt"
build/clgraph eval --weights "$OUT/weights.safetensors" --data "$DATA" --val-split "$SPLIT" --json > "$OUT/eval.json"
build/clgraph eval --baseline --height "$H" --width "$W" --data "$DATA" --val-split "$SPLIT" --json > "$OUT/baseline.json"
python3 - "$OUT" "$SCENE" "$MODEL" "$STEPS" <<'EOF'
import json, sys
out, scene, model, steps = sys.argv[1:]
def row(name, j):
    d, p = j["depth"], j.get("pose", {})
    pose = (f'{p["ate_rmse_m"]:.4f} | {p["snippet_ate_mean"]:.4f} | {p["rpe_trans_rmse_m"]:.4f} / {p["rpe_rot_rmse_deg"]:.3f}'
            if p else "- | - | -")
    return f'| {scene} | {name} | {d["images"]} | {d["abs_rel"]:.4f} | {d["delta1"]:.4f} | {pose} |'
base, ev = (json.load(open(f"{out}/{f}.json")) for f in ("baseline", "eval"))
print(row("constant depth, zero motion", base))
print(row(f"{model}, {steps} steps", ev))
print(f'abs_rel {ev["depth"]["abs_rel"]:.4f} = {ev["depth"]["abs_rel"] / base["depth"]["abs_rel"]:.2f}x of constant depth\'s')
EOF
