"""``mjx-hj bench render``: frames/s of batched camera views (envs/views.py) and the machine.

    mjx-hj bench render [--task safe_grab] [--size 128] [--views agentview,wristview]
                        [--batch 256] [--workers K] [--repeats 3] [--multisamples 0] [--json]
    mjx-hj bench render --size 224 --workers 16 --batch 2048 --json   # a 16-core GPU host

The batch is ``--batch`` task states: scene layouts from the env's ``reset`` (vmapped), arm
postures cycled from :func:`mjx_hj.envs.views.reachable_states` (so the wrist view sees the
table from many poses). A :class:`~mjx_hj.envs.views.ViewPool` of ``--workers`` processes
(default: one per core; 0 draws in this process) renders every state from every view; each
view of each state counts as one frame. Reported: the best of ``--repeats`` timed calls
after one warm-up call (:func:`mjx_hj.hardware.best_time_s`), the pool's start-up time, the
GL backend and the machine, with its load average (on a shared host the figures move with it).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import jax
import numpy as np

import mjx_hj.envs as envs_lib
from mjx_hj import _gl, validation
from mjx_hj.envs import render, views
from mjx_hj.hardware import best_time_s, hardware_info

POSTURES = 64  # distinct arm postures, cycled over the batch


def bench_states(env: Any, batch: int, seed: int) -> Any:
    """``batch`` states of ``env`` (an mjx.Data with a leading axis): reset layouts with arm
    postures over the task's workspace."""
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    data = jax.jit(jax.vmap(env.reset))(keys).data["physics"]
    arm = env.scene.arm_qpos_adr
    postures = views.reachable_states(env, min(batch, POSTURES), seed).qpos[:, arm]
    qpos = np.array(data.qpos)
    qpos[:, arm] = postures[np.arange(batch) % len(postures)]
    return data.replace(qpos=jax.numpy.asarray(qpos))


def bench_render(task: str, size: int, cameras: tuple[str, ...], batch: int,
                 workers: int | None, repeats: int, seed: int = 0,
                 multisamples: int = render.VIEW_MULTISAMPLES) -> dict[str, Any]:
    """Frames/s of ``len(cameras)`` views of ``batch`` states of ``task`` at ``size`` x ``size``."""
    if task not in envs_lib.TASK_NAMES:
        raise ValueError(f"--task={task!r} is not a task with cameras; accepted: "
                         f"{', '.join(envs_lib.TASK_NAMES)}")
    size = validation.integer("--size", size, 1, views.MAX_IMAGE_SIZE)
    batch = validation.integer("--batch", batch, 1)
    repeats = validation.integer("--repeats", repeats, 1)
    multisamples = validation.integer("--multisamples", multisamples, 0, render.MAX_MULTISAMPLES)
    if workers is not None:
        validation.integer("--workers", workers, 0)
    env = envs_lib.make(task)
    views.camera_ids(env.mj_model, cameras)  # unknown names fail before any work
    states = bench_states(env, batch, seed)
    start = time.perf_counter()
    with views.ViewPool(env, cameras, size, size, workers, multisamples) as pool:
        start_s = time.perf_counter() - start
        best_s, images = best_time_s(lambda _: pool.render(states), None, repeats)
        worker_count = pool.workers
    frames = batch * len(cameras)
    choice = _gl.current_choice()
    return {
        "task": task,
        "size": size,
        "views": list(cameras),
        "batch": batch,
        "workers": worker_count,
        "frames_per_call": frames,
        "frames_per_s": round(frames / best_s, 1),
        "best_call_s": round(best_s, 4),
        "pool_start_s": round(start_s, 3),
        "repeats": repeats,
        "multisamples": multisamples,
        "nonblank": bool(images.std() > 0),
        "gl_backend": render.require_renderer(),
        "gl_choice": choice.describe() if choice is not None else None,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "hardware": hardware_info(),
    }


def run_bench_render(args: argparse.Namespace) -> int:
    cameras = tuple(name.strip() for name in args.views.split(",") if name.strip())
    result = bench_render(args.task, args.size, cameras, args.batch, args.workers, args.repeats,
                          args.seed, args.multisamples)
    if args.json:
        print(json.dumps(result), flush=True)
        return 0
    print(f"bench render {result['task']}: {result['batch']} states x {len(cameras)} views "
          f"({', '.join(cameras)}) at {result['size']}x{result['size']}, "
          f"{result['workers']} workers, {result['multisamples']}x multisampling")
    print(f"  frames/s     {result['frames_per_s']:,.0f}  (best of {result['repeats']} calls "
          f"after a warm-up: {result['best_call_s']:.3f} s)")
    print(f"  pool start   {result['pool_start_s']:.2f} s")
    print(f"  GL           {result['gl_backend']} ({result['gl_choice']})")
    hw = result["hardware"]
    print(f"  machine      {hw['cpu']}, {hw['cpu_count']} cores, "
          f"load {result['load_average_1min']}; jax {hw['backend']} {hw['device']}")
    return 0


def register(bench: argparse._SubParsersAction) -> None:
    """Add ``bench render`` to the ``mjx-hj`` command."""
    parser = bench.add_parser("render", help="frames/s of batched camera views of task states",
                              description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="safe_grab",
                        help=f"task ({', '.join(envs_lib.TASK_NAMES)})")
    parser.add_argument("--size", type=int, default=128, help="image height and width (pixels)")
    parser.add_argument("--views", default=",".join(render.FILTER_VIEWS),
                        help=f"comma-separated cameras (of {', '.join(render.CAMERAS)})")
    parser.add_argument("--batch", type=int, default=256, help="states per call")
    parser.add_argument("--workers", type=int, default=None,
                        help="render processes (default: one per core; 0: this process)")
    parser.add_argument("--repeats", type=int, default=3, help="calls; the best one is reported")
    parser.add_argument("--multisamples", type=int, default=render.VIEW_MULTISAMPLES,
                        help="anti-aliasing samples per pixel (0: off, as the view pools "
                        "render; 4: MuJoCo's default, as videos)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run_bench_render)
