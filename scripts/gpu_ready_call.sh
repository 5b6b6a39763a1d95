#!/usr/bin/env bash
# The next device calls, ready to run (each one `run` of at most 600 s; carry [".whl", ".gl"],
# made here by scripts/gpu_wheels.sh). Results come back as tarballs under $OUT.
#   sweep: Safe Grab General from scratch with the exploration-noise spread (issue 16), twins'
#          min vs mean, restart fraction 0.25, the shipped filter's sizes, 300 s of training,
#          each variant deployed on the 50 fixed scenes (Sampling);
#   vl:    the VL Safe Grab pipeline (issue 13) on 100k spread latents, 20 epochs, main, probe
#          and OOD-free evaluation;
#   bench: learner throughput (gradient steps/s, K = 8 sweep ratio, 4 x 512 against 3 x 256)
#          and the persistent compilation cache, cold against warm (issue 16).
# Usage (device): bash scripts/gpu_ready_call.sh sweep|vl|bench
set -u
mode=$1
source scripts/gpu_env.sh || exit 1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
export XLA_PYTHON_CLIENT_PREALLOCATE=false
case $mode in
sweep)
  timeout 500 bash scripts/gpu_gt_sweep.sh safe_grab /tmp/sg 300 sampling \
    --vary exploration_noise_spread=1 --vary twin_min_weight=1,0 --restart-fraction 0.25 \
    --num-envs 2048 --collect-steps 8 --grad-steps 128 --hidden-size 256 --depth 3 --storage-dtype float16 \
    --discount geometric:0.5:0.99:0.7 --epochs 100000 --checkpoint-every 100000 --log-every 10
  cp /tmp/sg/sweep.md /tmp/sg/sweep.json "$OUT"/ 2>/dev/null
  tar czf "$OUT/sg_sweep.tgz" --exclude=checkpoints --exclude=tensorboard -C /tmp sg ;;
vl)
  LATENTS_EXTRA="--exploration-noise-spread 1" timeout 560 bash scripts/gpu_vl_pipeline.sh safe_grab 100000 20 /tmp/vl_sg
  tar czf "$OUT/vl_sg.tgz" --exclude=checkpoints --exclude=tensorboard -C /tmp vl_sg ;;
bench)
  export JAX_COMPILATION_CACHE_DIR=/tmp/jcc JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0
  b="bench learner --task safe_grab --num-envs 2048 --collect-steps 8 --grad-steps 128 --json"
  ( time timeout 170 python3 -P -m mjx_hj.cli $b --hidden-size 256 --depth 3 --sweep 8 ) 2>&1 | tee "$OUT/sg_256_sweep8_cold.txt"
  ( time timeout 90 python3 -P -m mjx_hj.cli $b --hidden-size 256 --depth 3 ) 2>&1 | tee "$OUT/sg_256_warm.txt"
  ( time timeout 120 python3 -P -m mjx_hj.cli $b --hidden-size 512 --depth 4 ) 2>&1 | tee "$OUT/sg_512_cold.txt"
  du -sh /tmp/jcc ;;
*) echo "unknown mode $mode: expected sweep, vl or bench" >&2; exit 2 ;;
esac
ls -la "$OUT"
