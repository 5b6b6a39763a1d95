"""``mjx-hj bench env``: simulation throughput of a task, with the hardware it ran on.

    mjx-hj bench env --task safe_grab --batch 64 --steps 100 [--json]
    mjx-hj bench env --task all --batch 4096 --steps 200 --json   # one JSON line per task

It jits a vmapped ``reset`` and a ``lax.scan`` of ``--steps`` control steps driven by the
env's scripted ``nominal_action`` (no auto-reset: finished episodes keep stepping, which
costs the same). Compile time (ahead-of-time lower + compile of both functions) is reported
apart from the run time, which is the second call of the compiled rollout (the first is a
warm-up), timed to ``block_until_ready``. Physics steps are control steps times
``env.physics_substeps`` (1 for envs without substeps, like the toy env).

Peak memory is the process's peak host RSS (``resource.getrusage``) and, where the backend
reports it (GPU), the device's peak bytes in use; both are process-wide maxima, so with
``--task all`` later tasks report at least the earlier tasks' peaks.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

import mjx_hj.envs as envs_lib
from mjx_hj.envs.base import Env, State
from mjx_hj.envs import render_bench
from mjx_hj.hardware import describe, hardware_info
from mjx_hj.validation import integer

TOY_TASK = "toy"


def bench_task_names() -> tuple[str, ...]:
    """What ``--task`` accepts besides ``all``: the registry's MJX tasks and ``toy``."""
    return envs_lib.TASK_NAMES + (TOY_TASK,)


def make_task(name: str) -> Env:
    """The registry's env ``name``; its ValueError lists the registered tasks."""
    return envs_lib.make(name)


def peak_memory() -> dict[str, float]:
    """Peak host RSS (MB) and, where the backend reports it, peak device memory (MB)."""
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kilobytes on Linux
    scale = 1.0 / 1024 / 1024 if sys.platform == "darwin" else 1.0 / 1024  # macOS: bytes
    memory = {"peak_host_rss_mb": round(rss_kb * scale, 1)}
    try:
        stats = jax.devices()[0].memory_stats()
    except (AttributeError, NotImplementedError, RuntimeError):
        stats = None
    if stats:
        for key in ("peak_bytes_in_use", "bytes_limit"):
            if key in stats:
                memory[key.replace("bytes", "device_mb")] = round(stats[key] / 2**20, 1)
    return memory


def rollout_fn(env: Env, steps: int) -> Callable[[State], State]:
    """A batched rollout of ``steps`` control steps under the env's nominal controller."""

    def rollout(state: State) -> State:
        def control_step(state: State, _: None) -> tuple[State, None]:
            action = jax.vmap(env.nominal_action)(state)
            return jax.vmap(env.step)(state, action), None

        state, _ = jax.lax.scan(control_step, state, None, length=steps)
        return state

    return rollout


def bench_env(env: Env, task: str, batch: int, steps: int, seed: int = 0) -> dict[str, Any]:
    """Throughput figures of ``steps`` nominal control steps on ``batch`` copies of ``env``."""
    batch, steps = integer("--batch", batch, 1), integer("--steps", steps, 1)
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)

    start = time.perf_counter()
    reset = jax.jit(jax.vmap(env.reset)).lower(keys).compile()
    state = jax.block_until_ready(reset(keys))
    rollout = jax.jit(rollout_fn(env, steps)).lower(state).compile()
    compile_s = time.perf_counter() - start  # includes one reset run (tiny next to compiling)

    start = time.perf_counter()
    jax.block_until_ready(rollout(state))
    first_run_s = time.perf_counter() - start
    start = time.perf_counter()
    final = jax.block_until_ready(rollout(state))
    run_s = time.perf_counter() - start

    substeps = int(env.physics_substeps)
    control_steps = batch * steps
    hardware = hardware_info()
    return {
        "task": task,
        "batch": batch,
        "steps": steps,
        "physics_substeps": substeps,
        "control_steps_per_s": round(control_steps / run_s, 1),
        "physics_steps_per_s": round(control_steps * substeps / run_s, 1),
        "compile_s": round(compile_s, 3),
        "first_run_s": round(first_run_s, 4),
        "run_s": round(run_s, 4),
        "finite": bool(jnp.all(jnp.isfinite(final.obs))),
        **peak_memory(),
        # The machine, from mjx_hj.hardware (the one home of hardware facts for benchmarks).
        "backend": hardware["backend"],
        "device": hardware["device"],
        "device_count": hardware["device_count"],
        "cpu": hardware["cpu"],
        "cpu_count": hardware["cpu_count"],
        "jax": hardware["jax"],
        "hardware": describe(hardware),
    }


def _print_human(result: dict[str, Any]) -> None:
    print(f"bench env {result['task']}: batch {result['batch']} x {result['steps']} control steps "
          f"({result['physics_substeps']} physics substeps each)")
    print(f"  control steps/s  {result['control_steps_per_s']:,.0f}")
    print(f"  physics steps/s  {result['physics_steps_per_s']:,.0f}")
    print(f"  compile          {result['compile_s']:.2f} s   run {result['run_s']:.3f} s "
          f"(first run {result['first_run_s']:.3f} s)")
    memory = f"  peak memory      host RSS {result['peak_host_rss_mb']:,.0f} MB"
    if "peak_device_mb_in_use" in result:
        memory += f", device {result['peak_device_mb_in_use']:,.0f} MB"
        if "device_mb_limit" in result:
            memory += f" of {result['device_mb_limit']:,.0f} MB"
    print(memory)
    print(f"  hardware         {result['hardware']}")
    if not result["finite"]:
        print("  WARNING: non-finite observations after the rollout")


def run_bench_env(args: argparse.Namespace) -> int:
    if args.task == "all":
        tasks = envs_lib.TASK_NAMES
    else:
        tasks = (args.task,)
    for task in tasks:
        env = make_task(task)  # an unknown name raises ValueError: the hub prints it (exit 2)
        result = bench_env(env, task, args.batch, args.steps, args.seed)
        if args.json:
            print(json.dumps(result), flush=True)
        else:
            _print_human(result)
    return 0


def register(commands: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add ``bench env`` to the ``mjx-hj`` command (see ``mjx_hj.cli``)."""
    del commands  # the envs room has no top-level command
    parser = bench.add_parser("env", help="simulation throughput of a task (nominal controller)",
                              description="Simulation throughput of a task under its "
                              "nominal controller, with the hardware it ran on.")
    parser.add_argument("--task", required=True,
                        help=f"task name or 'all' (known now: {', '.join(bench_task_names())})")
    parser.add_argument("--batch", type=int, default=64, help="parallel envs (vmap)")
    parser.add_argument("--steps", type=int, default=100, help="control steps per env")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object per task instead of text")
    parser.set_defaults(func=run_bench_env)
    render_bench.register(bench)
