#!/usr/bin/env bash
# The GT evaluation of the shipped filters (RESULTS.md): per task the nominal, General
# (Sampling and Actor), Single (Sampling) rows on the 50 fixed scenes, and for the avoid tasks the
# constraint-satisfaction probe of the General filter; the four tasks side by side.
# Usage: scripts/eval_shipped.sh CHECKPOINTS OUT [TASKS...]
set -u
ckpt=$1; out=$2; shift 2
tasks=${*:-safe_grab safe_wipe stack_blocks_3 stack_blocks_4}
run=${MJXHJ:-mjx-hj}
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.2}
pids=()
for task in $tasks; do
  ( mkdir -p "$out/$task"; log="$out/$task/eval_log.txt"; start=$(date +%s)
    $run eval --task $task --filter nominal --out "$out/$task/nominal" >> "$log" 2>&1
    [ -e "$ckpt/$task/general/spec.json" ] && $run eval --task $task --filter general \
      --ckpt "$ckpt/$task/general" --selection sampling direct --out "$out/$task/general" >> "$log" 2>&1
    [ -e "$ckpt/$task/single/spec.json" ] && $run eval --task $task --filter single \
      --ckpt "$ckpt/$task/single" --selection sampling --out "$out/$task/single" >> "$log" 2>&1
    case $task in safe_grab|safe_wipe)
      [ -e "$ckpt/$task/general/spec.json" ] && $run eval --task $task --filter general \
        --ckpt "$ckpt/$task/general" --protocol constraint --out "$out/$task/general_probe" >> "$log" 2>&1
      [ -e "$ckpt/$task/single/spec.json" ] && $run eval --task $task --filter single \
        --ckpt "$ckpt/$task/single" --protocol constraint --out "$out/$task/single_probe" >> "$log" 2>&1 ;;
    esac
    echo "eval wall_s=$(( $(date +%s) - start ))" >> "$log" ) &
  pids+=($!)
done
wait "${pids[@]}"
$run report "$out"/*/*/results.json --out "$out/report.md" > /dev/null 2>&1 || true
