#!/usr/bin/env bash
# Train the shipped GT filters of one kind (general | single) for all four tasks, the four
# runs side by side on one GPU, each within a wall-clock budget, and lay them out as shipped.
# One kind per call: eight runs at once spent ~210 s of a 430 s budget compiling (16 host cores)
# and then shared the GPU eight ways (BENCHMARKS.md, session 2). Output:
#   OUT/<task>/<kind>/            the filter (params/, spec.json, config.json, vocabulary.json)
#   OUT/<task>/<kind>/training/   history.jsonl, training_curves.png, run.json, train_log.txt
# Usage: [TASKS="t1 t2"] [EXTRA="--grad-steps 1024 ..."] scripts/train_shipped.sh general|single OUT [SECONDS]
# Runs `mjx-hj` (on a GPU host with carried wheels: MJXHJ=mjxhj after scripts/gpu_env.sh).
set -u
kind=$1; out=$2; budget=${3:-450}
run=${MJXHJ:-mjx-hj}
scratch=${SCRATCH:-/tmp/mjxhj_runs}
# Shipped size: 3 x 256 MLPs stored as float16 (all 17 networks fit the repository's 25 MB).
common="--filter $kind --hidden-size 256 --depth 3 --storage-dtype float16 --time-limit $budget
        --epochs 100000 --checkpoint-every 100000 --log-every 10 --discount geometric:0.5:0.99:0.7"
# Stack Blocks steps ~10x slower than Safe Grab / Safe Wipe (block contacts) and a step costs
# nearly as much at 512 envs as at 4096 (latency-bound: 1.4k env steps/s at 512, session 3), so
# it runs 4096 envs. It trains the task's reach value (Env.hj_objective) over a short horizon
# (gamma to 0.9): Q(z, a_nom) stays below eps until the TCP is near the target, so the filter
# drives there instead of handing back to the nominal on its way to the nearest block.
sb="--num-envs 4096 --collect-steps 8 --grad-steps 512 --discount geometric:0.5:0.9:0.5"
declare -A envs=([safe_grab]="--num-envs 2048 --collect-steps 8 --grad-steps 128"
                 [safe_wipe]="--num-envs 2048 --collect-steps 8 --grad-steps 128"
                 [stack_blocks_3]="$sb" [stack_blocks_4]="$sb")
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.2}
pids=()
for task in ${TASKS:-safe_grab safe_wipe stack_blocks_3 stack_blocks_4}; do
  ( dir="$scratch/$task/$kind"; rm -rf "$dir"; mkdir -p "$dir" "$out/$task/$kind/training"
    log="$out/$task/$kind/training/train_log.txt"; start=$(date +%s)
    $run train --task $task --out "$dir" --quiet $common ${envs[$task]:-} ${EXTRA:-} > "$log" 2>&1
    echo "rc=$? wall_s=$(( $(date +%s) - start ))" >> "$log"
    cp -r "$dir/filter/." "$out/$task/$kind/"
    cp "$dir/history.jsonl" "$dir/run.json" "$out/$task/$kind/training/"
    $run curves "$dir" --out "$out/$task/$kind/training/training_curves.png" --title "$task $kind" \
      > "$out/$task/$kind/training/summary.json" 2>> "$log" ) &
  pids+=($!)
done
wait "${pids[@]}"
