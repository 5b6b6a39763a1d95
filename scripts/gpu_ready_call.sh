#!/usr/bin/env bash
# The next device calls, ready to run (each one `run` of at most 600 s; carry [".whl", ".gl"],
# made here by scripts/gpu_wheels.sh). Results come back as tarballs under $OUT.
# The modes that write videos (dataset, dataset_turns) also need .ffmpeg/, which does not fit
# beside .whl and the repository in one call's 64 MiB: on a warm machine, first a call that
# carries [".ffmpeg"] only (e.g. `true`; an ignored folder a call does not name stays there),
# then the mode's call with [".whl", ".gl"].
#   sweep: Safe Grab General from scratch with the exploration-noise spread (issue 16), twins'
#          min vs mean, restart fraction 0.25, the shipped filter's sizes, 240 s of training
#          (session 18: 300 s plus the 104 s compile left no time for the sweep's own
#          evaluation inside 500 s; the filters came back and were evaluated on the CPU),
#          each variant deployed on the 50 fixed scenes (Sampling);
#   vl [TASK] [POOLING] [REACH]: the VL pipeline of TASK (default safe_grab; issue 13) with POOLING
#          (mean, the default, or modality: a mean per modality), REACH more transitions of the
#          probe's reach as the nominal if given (avoid tasks; session 21 on the CPU: probe CR 0.90 ->
#          0.34 against as many more task-nominal rows), on 100k spread latents
#          (131,072: whole shards), 20 epochs of 1000 gradient steps, main and probe evaluation
#          (session 18, Safe Grab on an H200: latents 204 s, training ~20 s, main evaluation
#          135 s; the probe did not fit in the call and ran on the CPU). TRAIN_EXTRA in the
#          environment reaches the training: TRAIN_EXTRA="--distill-from
#          checkpoints/TASK/general" distils the GT teacher (session 25: Stack Blocks-3 SR 0.48 /
#          OC 0.84 in 546 s, shipped; Safe Wipe wiped 0.38 at CR 0.24 and probe CR 0.84, not
#          shipped; session 26: Stack Blocks-4 SR 0.06 / OC 0.70 in 517 s, shipped);
#          TRAIN_EXTRA="--filter single" trains a VL Single set instead (its evaluation composes
#          the filters, each on its own constraint's encoding: session 28). Session 29 (H200):
#          `TRAIN_EXTRA="--filter single --distill-from checkpoints/stack_blocks_3/general" bash
#          scripts/gpu_ready_call.sh vl stack_blocks_3 modality` in 569 s (latents ~236 s, training
#          32 s; cut in its evaluation, which the CPU ran: SR 0.50 / OC 0.90, shipped as
#          checkpoints/stack_blocks_3/vl_single); session 30 (H100) the same for safe_grab in 565 s (latents
#          ~160 s, training 23 s, evaluation 91 s: SR 0.00 / CR 0.40, not shipped); session 31 (H100) safe_wipe with
#          `--distill-from checkpoints/safe_wipe/single` in 567 s (latents 245 s, training 45 s; cut
#          in its evaluation; CPU: wiped 0.37 / CR 0.28); stack_blocks_4 next;
#   distill TASK TAUS: the VL pipeline of TASK (modality pooling) distilling checkpoints/TASK/general
#          once per critic expectile in TAUS (comma-separated, e.g. 0.2,0.5: `--distill-expectile`,
#          session 26) on one latent build (each training ~45 s), then the main evaluations in
#          TAUS's order while the call lasts (likely one; see EVAL_S in gpu_vl_pipeline.sh); the
#          filters come back and the CPU evaluates the rest and the probes. Session 28 (H100):
#          `distill safe_grab 0.2,0.5` in 353 s (latents 183 s, both trainings 67 s, tau 0.2's
#          evaluation 103 s): tau 0.2 SR 0.00 / CR 0.28, tau 0.5 0.02 / 0.46 (RESULTS.md);
#   colours: Stack Blocks-3's distilled VL pipeline (modality pooling) on 65,536 latents of the
#          task's colours and 32,768 of each of two other palettes (orange/cyan/green,
#          white/pink/blue; `mjx-hj latents --colors`, session 27), then the main evaluation and
#          color_only while the call lasts (the CPU evaluates the rest and the other suites). At
#          CPU scale (session 27, RESULTS.md "Colour-varied latents") half the rows in other
#          colours raised OC on the three suites from 0.04-0.12 to 0.14-0.18 and cost 0.14 of OC
#          in distribution. Session 28 (H100): the call ran out in the main evaluation (the
#          latents' three process start-ups, ~70 s each); on the CPU: OOD OC 0.10-0.22 against
#          the shipped filter's 0.04-0.08, in distribution SR 0.34 / OC 0.86 (shipped 0.48 / 0.84);
#   student [TASK]: issue 16's "General >= Single" lever at GPU scale: a General filter distilled
#          from checkpoints/TASK/single (default safe_wipe) composed as the runtime filter composes
#          it, on 262,144 gt latents (the GT observation: no views rendered since session 30;
#          session 31's 524,288 on 2048 lanes never finished compiling in 240 s on an H100),
#          expectiles 0.5 and 0.3, 40,000 gradient steps of 1024 each, then tau 0.5's main
#          evaluation while the call lasts (the CPU evaluates the rest and the probes). Session 30
#          on the 2-core CPU (131,072 rows, 12,000 steps of 512): wiped 0.515 at CR 0.28 (mean
#          teacher error 0.001, half the filter's threshold), tau 0.2 0.412 / 0.12 (RESULTS.md "A
#          General filter distilled from the Single set"): do 2x the rows and 3x the steps close
#          the margin's error?
#   bench [256|512]: learner throughput (gradient steps/s of the update alone), 3 x 256 then 4 x 512 (or one),
#          with the persistent compilation cache (issue 16). `bench learner` compiles three
#          programs (the epoch, the update alone, collection alone) and a fourth with --sweep:
#          session 18's runs of 170 / 90 / 120 s on an H200 all ran out before printing, so
#          each now has 260 s and the K = 8 sweep ratio has a call of its own (`bench_sweep`).
#   dataset [N] [LANES]: issue 14's GPU rate, a build of N (default 5000) trajectories with all six
#          cameras at 256 x 256, raw and diagnostic videos, 15 niced view processes rendering and
#          encoding while the physics steps on LANES (default 1024) lanes, cut at 555 s: with N well
#          above LANES every lane refills, so the rate after the first wave is the steady one a full
#          build runs at. Session 30 (H100): 2.76 trajectories/s after a 67 s compile (1,041 built),
#          the view workers the limit (busy 73%, the driver waiting 284 s for one): 5,000 in ~31
#          minutes, issue 14's goal met (BENCHMARKS.md "Dataset" for sessions 19-29's 0.50-1.12 on
#          64-512 lanes, each a wave or physics-bound);
#   dataset_card [LANES]: issue 14's full-build card: the default build of 5,000 trajectories (seed 0) with
#          no cameras (physics, labels and CSVs: the same trajectories a six-camera build of the
#          seed has; the card's statistics do not depend on the views) on LANES (default 2048)
#          lanes into runs/ds_full (kept between calls on a warm machine: a cut build resumes in the
#          next call with the same LANES, its compile from the persistent cache), then `dataset
#          check` and `dataset card` of what is complete. Session 30 (H100, 2048 lanes): all 5,000
#          in 4 min 31 s (27.2 trajectories/s after a 69 s compile; docs/dataset_full/);
#   dataset_parts: where the build's iteration goes on the GPU at 1024 lanes (`mjx-hj bench dataset
#          --parts labels iteration segment`): session 29's builds iterated in ~1.2 s (1024 lanes, H200)
#          and ~2.0 s (256), ~4.6x env.step alone (session 24), but session 30's H100 build iterated
#          in ~0.16 s at 2048 lanes: which figure is the card's own is the question;
#   dataset_split: the build's physics on the GPU (`mjx-hj bench dataset`): env.step alone at
#          1024 and 4096 lanes (is the step's time flat in the width?), and at 1024 with 4
#          solver iterations instead of 10 (does it follow the sequential work?);
#   dataset_physics: the same build with no cameras (physics and CSVs only) at 64 and at 256
#          lanes, 240 s each (compile included).
# Usage (device): bash scripts/gpu_ready_call.sh sweep | vl [TASK] [POOLING] [REACH] | distill TASK TAUS | colours | student [TASK] | bench [256|512] | bench_sweep | dataset [N] [LANES] | dataset_card [LANES] | dataset_parts | dataset_split | dataset_turns | dataset_physics
set -u
mode=$1
source scripts/gpu_env.sh || exit 1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
export XLA_PYTHON_CLIENT_PREALLOCATE=false
# The persistent compilation cache (issue 16), kept in /tmp between calls on a warm machine.
compile_cache() { export JAX_COMPILATION_CACHE_DIR=/tmp/jcc JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0; }
six=agentview,frontview,birdview,sideview,galleryview,wristview
case $mode in
sweep)
  timeout 540 bash scripts/gpu_gt_sweep.sh safe_grab /tmp/sg 240 sampling \
    --vary exploration_noise_spread=1 --vary twin_min_weight=1,0 --restart-fraction 0.25 \
    --num-envs 2048 --collect-steps 8 --grad-steps 128 --hidden-size 256 --depth 3 --storage-dtype float16 \
    --discount geometric:0.5:0.99:0.7 --epochs 100000 --checkpoint-every 100000 --log-every 10
  cp /tmp/sg/sweep.md /tmp/sg/sweep.json "$OUT"/ 2>/dev/null
  tar czf "$OUT/sg_sweep.tgz" --exclude=checkpoints --exclude=tensorboard -C /tmp sg ;;
vl)
  task=${2:-safe_grab}; pooling=${3:-mean}
  POOLING=$pooling REACH=${4:-} LATENTS_EXTRA="--exploration-noise-spread 1" timeout 560 bash scripts/gpu_vl_pipeline.sh "$task" 100000 20 "/tmp/vl_$task"
  tar czf "$OUT/vl_${task}_$pooling.tgz" --exclude=checkpoints --exclude=tensorboard -C /tmp "vl_$task" ;;
distill)
  [ $# -ge 3 ] || { echo "usage: bash scripts/gpu_ready_call.sh distill TASK TAUS (e.g. safe_grab 0.2,0.5)" >&2; exit 2; }
  task=$2
  EXPECTILES=$3 POOLING=modality TRAIN_EXTRA="--distill-from checkpoints/$task/general" LATENTS_EXTRA="--exploration-noise-spread 1" \
    DEADLINE_S=540 timeout 560 bash scripts/gpu_vl_pipeline.sh "$task" 100000 20 "/tmp/vl_$task"
  tar czf "$OUT/distill_$task.tgz" --exclude=checkpoints --exclude=tensorboard -C /tmp "vl_$task" ;;
colours)
  PALETTES="orange,cyan,green white,pink,blue" PALETTE_TRANSITIONS=32768 POOLING=modality \
    TRAIN_EXTRA="--distill-from checkpoints/stack_blocks_3/general" LATENTS_EXTRA="--exploration-noise-spread 1" \
    timeout 560 bash scripts/gpu_vl_pipeline.sh stack_blocks_3 65536 20 /tmp/vl_stack_blocks_3 color_only
  tar czf "$OUT/colours_stack_blocks_3.tgz" --exclude=checkpoints --exclude=tensorboard -C /tmp vl_stack_blocks_3 ;;
student)
  task=${2:-safe_wipe}; out=/tmp/student_$task; t0=$(date +%s)
  # 512 lanes and 32,768-row shards, the VL pipeline's proven shape: session 31's 2048 lanes x 64 steps
  # compiled for over 230 s on an H100 ("Very slow compile", input_reduce_fusion) and wrote no shard.
  ( time timeout 240 python3 -P -m mjx_hj.cli latents --task "$task" --encoder gt --pooling mean --transitions 262144 \
      --num-envs 512 --steps 64 --shard-size 32768 --exploration-noise-spread 1 --workers 0 --out "/tmp/lat_gt_$task" ) 2>&1 | tail -4
  for tau in 0.5 0.3; do
    timeout 150 python3 -P -m mjx_hj.cli train --task "$task" --obs vl --latents "/tmp/lat_gt_$task" --pooling mean \
      --filter general --distill-from "checkpoints/$task/single" --distill-expectile $tau --epochs 40 --grad-steps 1000 \
      --batch-size 1024 --hidden-size 256 --depth 3 --storage-dtype float16 --out "$out/tau$tau" --quiet 2>&1 | tail -4
  done
  left=$(( 550 - ($(date +%s) - t0) ))
  [ "$left" -lt 120 ] || timeout "$left" python3 -P -m mjx_hj.cli eval --task "$task" --obs vl --ckpt "$out/tau0.5/filter" \
      --scenes 50 --batch-size 50 --selection sampling --out "$out/eval_tau0.5" 2>&1 | tail -4
  tar czf "$OUT/student_$task.tgz" --exclude=checkpoints --exclude=tensorboard -C /tmp "student_$task" ;;
bench)
  compile_cache
  b="bench learner --task safe_grab --num-envs 2048 --collect-steps 8 --grad-steps 128 --repeats 2 --json"
  [ "${2:-both}" = 512 ] || ( time timeout 260 python3 -P -m mjx_hj.cli $b --hidden-size 256 --depth 3 ) 2>&1 | tee "$OUT/sg_256.txt"
  [ "${2:-both}" = 256 ] || ( time timeout 260 python3 -P -m mjx_hj.cli $b --hidden-size 512 --depth 4 ) 2>&1 | tee "$OUT/sg_512.txt"
  du -sh /tmp/jcc ;;
bench_sweep)
  b="bench learner --task safe_grab --num-envs 2048 --collect-steps 8 --grad-steps 128 --repeats 2 --json"
  ( time timeout 540 python3 -P -m mjx_hj.cli $b --hidden-size 256 --depth 3 --sweep 8 ) 2>&1 | tee "$OUT/sg_256_sweep8.txt" ;;
dataset)
  # 15 view workers niced below the physics driver (build.VIEW_WORKER_NICENESS), cut at 555 s;
  # the build's physics at 1024 lanes gives ~4.8 trajectories/s (session 29, no cameras), ahead of
  # 15 workers' ~2.2; at 256 lanes it gave 1.1 at most and limited the build (session 29).
  n=${2:-5000}; lanes=${3:-1024}
  nproc; python3 -c "import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())"
  ( sleep 300; uptime; nvidia-smi --query-gpu=utilization.gpu --format=csv,noheader ) & monitor=$!
  ( time timeout 555 python3 -P -m mjx_hj.cli dataset build --trajectories "$n" --out /tmp/ds --num-envs "$lanes" \
      --cameras ${six//,/ } --size 256 --workers 15 ) > "$OUT/build.log" 2>&1
  kill $monitor 2>/dev/null  # a build shorter than 300 s: no load line after the call's end
  # (rawvideo lines: ffmpeg of the videos in flight when the cut stopped their workers; their
  # trajectories stay unfinished, and a resumed build redoes them)
  grep -v -e "^dataset build \[" -e rawvideo "$OUT/build.log"; grep "^dataset build \[" "$OUT/build.log" | awk 'NR % 20 == 0'
  uptime
  python3 -P -m mjx_hj.cli dataset card /tmp/ds > "$OUT/card.md" 2>&1; head -30 "$OUT/card.md"
  cp /tmp/ds/index.csv /tmp/ds/dataset.json "$OUT"/ 2>/dev/null ;;
dataset_card)
  compile_cache  # a resumed call on the same warm machine skips its ~130 s compile
  ( time timeout 480 python3 -P -m mjx_hj.cli dataset build --trajectories 5000 --out runs/ds_full --num-envs "${2:-2048}" ) \
    > "$OUT/build_full.log" 2>&1
  grep -v "^dataset build \[" "$OUT/build_full.log"; grep "^dataset build \[" "$OUT/build_full.log" | awk 'NR % 20 == 0'
  timeout 60 python3 -P -m mjx_hj.cli dataset check runs/ds_full 2>&1 | tail -3
  python3 -P -m mjx_hj.cli dataset card runs/ds_full > "$OUT/card_full.md" 2>&1; cat "$OUT/card_full.md"
  cp runs/ds_full/index.csv runs/ds_full/dataset.json "$OUT"/ 2>/dev/null ;;
dataset_parts)
  for part in labels iteration segment; do
    timeout 170 python3 -P -m mjx_hj.cli bench dataset --lanes 1024 --parts $part --warmup 2 --repeats 3 --json | tee -a "$OUT/parts.jsonl"
  done
  uptime ;;
dataset_split)
  # Session 22 (H200): the physics alone is 0.33-0.44 s an iteration at 256 lanes, with or
  # without 14 view processes rendering beside it (so no GL contention), and session 19's
  # 64-lane build iterated in about 0.36 s (derived from its rate): perhaps nearly flat in the
  # width, a step bound by sequential work (solver and line-search while loops). Is it flat up
  # to 4096 lanes, and does it follow the solver's iteration count (10 against 4 at 1024)?
  # (Each row compiles on its own and prints as it comes.)
  for lanes in 1024 4096; do
    timeout 100 python3 -P -m mjx_hj.cli bench dataset --lanes $lanes --parts physics --warmup 2 --repeats 3 --json | tee -a "$OUT/split.jsonl"
  done
  timeout 90 python3 -P -m mjx_hj.cli bench dataset --lanes 1024 --parts physics --solver-iterations 4 --warmup 2 --repeats 3 --json | tee -a "$OUT/split.jsonl"
  uptime ;;
dataset_turns)
  # The build with `--video-turns turns` (the physics waits while the videos render): the physics
  # and labels alone at 256 lanes, then a six-camera build of up to 500 trajectories cut at
  # 280 s. Session 22 found no GL contention (dataset_split above), so this is no longer the
  # expected fix; kept to measure the mode itself.
  timeout 110 python3 -P -m mjx_hj.cli bench dataset --lanes 256 --parts physics labels --repeats 5 --json | tee "$OUT/split.jsonl"
  ( time timeout 280 python3 -P -m mjx_hj.cli dataset build --trajectories 500 --out /tmp/ds_turns --num-envs 256 \
      --cameras ${six//,/ } --size 256 --workers 14 --video-turns turns ) > "$OUT/build_turns.log" 2>&1
  grep -v "^dataset build \[" "$OUT/build_turns.log"; grep "^dataset build \[" "$OUT/build_turns.log" | awk 'NR % 10 == 0'
  uptime ;;
dataset_physics)
  # Session 20 (256 lanes, six cameras): the main process spent its time stepping (315 s
  # physics with a 138 s compile, 48 s waiting for workers) and 256 lanes gave 0.50
  # trajectories/s against 64 lanes' 0.67: the physics alone, with no videos and so no GL
  # context sharing the GPU, at both widths says whether the step scales badly or contends.
  for lanes in 64 256; do
    ( time timeout 240 python3 -P -m mjx_hj.cli dataset build --trajectories 5000 --out /tmp/ds_p$lanes \
        --num-envs $lanes --cameras ) > "$OUT/physics_$lanes.log" 2>&1
    grep -v "^dataset build \[" "$OUT/physics_$lanes.log"; grep "^dataset build \[" "$OUT/physics_$lanes.log" | tail -2
  done ;;
*) echo "unknown mode $mode: expected sweep, vl, distill, colours, student, bench, bench_sweep, dataset, dataset_card, dataset_parts, dataset_split, dataset_turns or dataset_physics" >&2; exit 2 ;;
esac
ls -la "$OUT"
