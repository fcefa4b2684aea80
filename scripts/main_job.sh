#!/usr/bin/env bash
# Quick start, main job: set everything up, then a short self-supervised
# training run on the embedded synthetic room (about five minutes of
# training on 2 cores). It scores a second walk through the room, never
# trained on, before and after training and against a constant depth, and
# writes runs/quickstart/depth.png (input | prediction | ground truth),
# loss.png (with the held-out abs_rel), log.jsonl, checkpoint.safetensors
# and weights.safetensors. Extra arguments go to clgraph train.
#
# The recipe learns from random initialisation in a few hundred steps
# (docs/results.md, "Learning from scratch on the embedded room"): the
# Monodepth2 configuration (the quickest of the models to learn), batch 8
# at 64x96, Adam at 3e-4 with a 30-step warm-up and a cosine decay.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh build
exec build/clgraph train --monodepth2 --height 64 --width 96 --batch 8 --steps 300 --lr 3e-4 --warmup-steps 30 \
  --lr-cosine --synthetic-frames 200 --val-every 50 --out runs/quickstart "$@"
