#!/usr/bin/env bash
# Quick start, main job: set everything up, then run a short training run.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh build
exec build/clgraph train "$@"
