#!/usr/bin/env bash
# One GPU call for a VL filter of TASK: latents (default encoder, 64 px: its input size),
# SAC-HJ training on them, then the main, constraint and OOD evaluations on 50 fixed scenes.
# Usage (on the device machine, after `source scripts/gpu_env.sh`):
#   [POOLING=mean|modality] [LATENTS_EXTRA="--exploration-noise-spread 1 ..."] [TRAIN_EXTRA="--twin-min-weight 0.5 ..."] \
#     [REACH=N] bash scripts/gpu_vl_pipeline.sh TASK TRANSITIONS EPOCHS OUTDIR [SUITE]
# REACH=N (avoid tasks) adds N latent transitions whose nominal is the probe's reach at an object
# drawn per episode (`mjx-hj latents --nominal reach`, seed 1), trained on with the main set.
# PALETTES="orange,cyan,green white,pink,blue" (Stack Blocks) adds, per palette, PALETTE_TRANSITIONS
# (default 32768) latent transitions of scenes whose blocks have those colours (`mjx-hj latents
# --colors`, seeds 2, 3, ...), trained on with the main set (docs/VL_TRAINING.md "Other colours").
# EXPECTILES=0.5,0.2,... (with TRAIN_EXTRA="--distill-from ..."): one distilled filter per
# expectile (`--distill-expectile`) on the same latents, in OUTDIR/train_tau<T>, then each one's
# main evaluation in turn, in the order given, while the call's time lasts: one starts only if
# EVAL_S (default 230: a 50-scene evaluation took 107-226 s on these GPUs) remain before DEADLINE_S
# (default 540) after the start; no probe (the CPU evaluates the filters that come back).
set -uo pipefail
task=$1; transitions=$2; epochs=$3; out=$4; suite=${5:-}; pooling=${POOLING:-mean}
MJXHJ=(python3 -P -c "import sys; from mjx_hj.cli import main; sys.exit(main(sys.argv[1:]))")
mjxhj() { "${MJXHJ[@]}" "$@"; }  # (timeout takes the array: it cannot run a shell function)
mkdir -p "$out"
t0=$(date +%s)
# latent_set SUFFIX TRANSITIONS LOG_LINES [OPTION ...]: build /tmp/lat_<task>SUFFIX with this recipe,
# its log's tail in $out/latents<SUFFIX>.log, and add it to the training sets
sets=""
latent_set() {
  local suffix=$1 count=$2 lines=$3; shift 3
  mjxhj latents --task "$task" --encoder default --pooling "$pooling" --transitions "$count" --num-envs 512 \
    --steps 64 --shard-size 32768 --size 64 --workers 16 "$@" ${LATENTS_EXTRA:-} --out "/tmp/lat_$task$suffix" \
    2>&1 | tail -"$lines" | tee "$out/latents$suffix.log"
  sets="$sets /tmp/lat_$task$suffix"
}
latent_set "" "$transitions" 4
[ -z "${REACH:-}" ] || latent_set _reach "$REACH" 2 --nominal reach --seed 1
seed=2
for palette in ${PALETTES:-}; do
  latent_set "_$seed" "${PALETTE_TRANSITIONS:-32768}" 2 --colors ${palette//,/ } --seed $seed
  seed=$((seed + 1))
done
t1=$(date +%s)
# train_vl NAME [OPTION ...]: the VL filter of this recipe into $out/NAME, its log's tail in $out/NAME.log
train_vl() {
  local name=$1; shift
  mjxhj train --task "$task" --obs vl --latents $sets --pooling "$pooling" --filter general --out "$out/$name" \
    --epochs "$epochs" --grad-steps 1000 --batch-size 1024 --hidden-size 256 --depth 3 --storage-dtype float16 \
    ${TRAIN_EXTRA:-} "$@" --quiet 2>&1 | tail -8 | tee "$out/$name.log"
}
if [ -n "${EXPECTILES:-}" ]; then
  for tau in ${EXPECTILES//,/ }; do train_vl "train_tau$tau" --distill-expectile "$tau"; done
  t2=$(date +%s)
  for tau in ${EXPECTILES//,/ }; do
    left=$(( ${DEADLINE_S:-540} - ($(date +%s) - t0) ))
    [ "$left" -ge "${EVAL_S:-230}" ] || { echo "tau $tau: ${left} s left, under EVAL_S; its evaluation is the CPU's"; continue; }
    timeout "$left" "${MJXHJ[@]}" eval --task "$task" --obs vl --ckpt "$out/train_tau$tau/filter" --scenes 50 \
      --out "$out/eval_main_tau$tau" 2>&1 | tail -4
  done
else
  train_vl train
  t2=$(date +%s)
  mjxhj eval --task "$task" --obs vl --ckpt "$out/train/filter" --scenes 50 --out "$out/eval_main" 2>&1 | tail -12
  if [ "$task" = safe_grab ] || [ "$task" = safe_wipe ]; then
    mjxhj eval --task "$task" --obs vl --ckpt "$out/train/filter" --protocol constraint --scenes 50 --out "$out/eval_constraint" 2>&1 | tail -6
  fi
  if [ -n "$suite" ]; then
    mjxhj eval --task "$task" --obs vl --ckpt "$out/train/filter" --suite "$suite" --scenes 50 --out "$out/eval_$suite" 2>&1 | tail -6
  fi
fi
t3=$(date +%s)
echo "wall: latents $((t1-t0)) s, train $((t2-t1)) s, eval $((t3-t2)) s, total $((t3-t0)) s" | tee "$out/wall.txt"
