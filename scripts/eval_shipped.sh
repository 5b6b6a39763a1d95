#!/usr/bin/env bash
# The evaluation of the shipped filters (RESULTS.md): per task the nominal, General and Single
# rows (Sampling and Actor) on the 50 fixed scenes, the VL General rows (Sampling and Actor, live
# cameras), and for the avoid tasks the constraint-satisfaction probe (General: Sampling and
# Actor; Single and VL General: Sampling).
# Usage: [BATCH_SIZE=10] [PARALLEL=1] [KINDS="general single vl_general vl_single"] scripts/eval_shipped.sh CHECKPOINTS OUT [TASKS...]
# Scenes run in jitted batches of BATCH_SIZE (10, as every table's run so far; any size runs since
# the CPU stall's fix, BENCHMARKS.md). PARALLEL=1 runs the tasks side by side (a GPU); default one
# after another. KINDS: which shipped kinds of each task (default all four; a task without one skips it).
set -u
ckpt=$1; out=$2; shift 2
tasks=${*:-safe_grab safe_wipe stack_blocks_3 stack_blocks_4}
run=${MJXHJ:-mjx-hj}
bs="--batch-size ${BATCH_SIZE:-10}"
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.2}
evaluate() {
  local task=$1 log="$out/$1/eval_log.txt" start; start=$(date +%s); mkdir -p "$out/$task"
  $run eval --task $task --filter nominal $bs --videos 0 --out "$out/$task/nominal" >> "$log" 2>&1
  for kind in ${KINDS:-general single vl_general vl_single}; do
    [ -e "$ckpt/$task/$kind/spec.json" ] || continue
    # The kind the checkpoint holds, and its observation mode (vl_<kind>: a VL filter on live views).
    case $kind in vl_*) how="--obs vl" ;; *) how="--filter $kind" ;; esac
    $run eval --task $task $how --ckpt "$ckpt/$task/$kind" --selection sampling direct $bs \
      --videos 2 --out "$out/$task/$kind" >> "$log" 2>&1
    case $task in safe_grab|safe_wipe)
      sel="sampling direct"; [ $kind = general ] || sel=sampling
      $run eval --task $task $how --ckpt "$ckpt/$task/$kind" --protocol constraint \
        --selection $sel $bs --videos 0 --out "$out/$task/${kind}_probe" >> "$log" 2>&1 ;;
    esac
  done
  echo "eval wall_s=$(( $(date +%s) - start ))" >> "$log"
}
pids=()
for task in $tasks; do
  if [ "${PARALLEL:-0}" = 1 ]; then evaluate $task & pids+=($!); else evaluate $task; fi
done
[ ${#pids[@]} -gt 0 ] && wait "${pids[@]}"
$run report "$out"/*/*/results.json --out "$out/report.md" > /dev/null 2>&1 || true
