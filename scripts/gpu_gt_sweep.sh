#!/usr/bin/env bash
# One GPU call: K variants of a GT General filter of TASK trained in one vmapped program
# (`mjx-hj sweep`, wall-clock limited), each evaluated as deployed on the 50 fixed scenes.
# Usage (on the device machine, after `source scripts/gpu_env.sh`):
#   bash scripts/gpu_gt_sweep.sh TASK OUTDIR SECONDS SELECTION [sweep options: --vary ... --num-envs ...]
# OUTDIR gets sweep.md / sweep.json, filters/variant_<k>/ and history.jsonl (training curves).
set -uo pipefail
task=$1; out=$2; seconds=$3; selection=$4; shift 4
mjxhj() { python3 -P -c "import sys; from mjx_hj.cli import main; sys.exit(main(sys.argv[1:]))" "$@"; }
t0=$(date +%s)
mjxhj sweep --task "$task" --out "$out" --time-limit "$seconds" --eval-episodes 50 --selection "$selection" \
  --quiet "$@" 2>&1 | tail -20
echo "wall: sweep (train + eval) $(( $(date +%s) - t0 )) s" | tee "$out/wall.txt"
