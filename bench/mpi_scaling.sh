#!/usr/bin/env bash
# Not part of CI: data-parallel scaling on this machine (docs/distributed.md).
# Trains the same configuration as 1 process and as N ranks under mpirun
# (same per-rank batch), then prints per-step time, images/s, the gradient
# allreduce time and how much of it the backward pass hid, and the
# ring-allreduce model (bench/mpi_model.py) for 8, 64 and 512 ranks over
# 10, 25 and 100 Gbit/s from the measured gradient bytes per step.
# Usage: bench/mpi_scaling.sh [steps] [ranks] [extra clgraph train options]
#   (default: 8 steps, 2 ranks, MonoIndoor++ at 64x96, batch 1 per rank)
# Environment: CLGRAPH_H, CLGRAPH_W, CLGRAPH_BATCH; IMAGE_SECONDS (compute
# seconds per image for the model; default: the 1-process run's).
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-8}
RANKS=${2:-2}
shift 2 || shift $# || true
H=${CLGRAPH_H:-64}
W=${CLGRAPH_W:-96}
B=${CLGRAPH_BATCH:-1}
ARGS=(train --height "$H" --width "$W" --batch "$B" --steps "$STEPS" --no-eval --workers 1 "$@")
MPIRUN=(mpirun -np "$RANKS" --oversubscribe)
[ "$(id -u)" -eq 0 ] && MPIRUN+=(--allow-run-as-root)

echo "== 1 process: ${ARGS[*]}"
build/clgraph "${ARGS[@]}" --out runs/mpi_scaling_1 > runs/mpi_scaling_1.txt 2>&1 || { cat runs/mpi_scaling_1.txt; exit 1; }
echo "== $RANKS ranks: ${MPIRUN[*]} build/clgraph ${ARGS[*]}"
"${MPIRUN[@]}" build/clgraph "${ARGS[@]}" --out runs/mpi_scaling_n > runs/mpi_scaling_n.txt 2>&1 || { cat runs/mpi_scaling_n.txt; exit 1; }
grep "data-parallel over" runs/mpi_scaling_n.txt

python3 - "$RANKS" "$B" "${IMAGE_SECONDS:-}" <<'EOF'
import json, re, subprocess, sys
ranks, batch, image_seconds = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]

def summary(path):
    recs = [json.loads(l) for l in open(path + "/log.jsonl") if '"loss"' in l]
    # Steps 2.. (the first builds kernels); "seconds" is cumulative.
    t = [b["seconds"] - a["seconds"] for a, b in zip(recs, recs[1:])]
    t.sort()
    med = t[len(t) // 2]
    ar = [r.get("allreduce_s", 0.0) for r in recs[1:]]
    hid = [r.get("allreduce_hidden_s", 0.0) for r in recs[1:]]
    return med, sum(ar) / len(ar), sum(hid) / len(hid)

one, _, _ = summary("runs/mpi_scaling_1")
many, ar, hid = summary("runs/mpi_scaling_n")
text = open("runs/mpi_scaling_n.txt").read()
mb = float(re.search(r"global batch \d+, ([0-9.]+) MB of gradients", text).group(1))
print("| run | step (median of steps 2..) | images/s | allreduce per step | hidden behind backward |")
print("|---|---|---|---|---|")
print("| 1 process, batch %d | %.3f s | %.2f | | |" % (batch, one, batch / one))
print("| %d ranks x batch %d | %.3f s | %.2f | %.3f s | %.3f s (%.0f%%) |"
      % (ranks, batch, many, ranks * batch / many, ar, hid, 100 * hid / ar if ar else 0))
print("scaling efficiency on this machine: %.0f%% (ranks share its cores)" % (100 * one / many))
print("gradient bytes per step: %.1f MB" % mb)
t_img = float(image_seconds) if image_seconds else one / batch
subprocess.run([sys.executable, "bench/mpi_model.py", "--bytes", str(mb * 1e6), "--image-seconds", str(t_img),
                "--label", "%.3g s per image" % t_img], check=True)
EOF
