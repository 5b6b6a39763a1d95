"""``mjx-hj bench dataset``: where a dataset build's batched iteration spends its time (issue 14).

    mjx-hj bench dataset [--lanes 64 256] [--parts physics labels iteration start segment] [--solver-iterations 10]
                         [--kinematic-obstacles] [--repeats 3] [--json]

One iteration of the build (``mjx_hj.dataset.build._rollout``'s scan body: the labels of the
state, its record, the perturbed nominal and one control step of 5 physics substeps) is timed
whole (``iteration``), in its two costly parts, each jitted and vmapped over ``lanes``:
``physics`` (``env.step`` alone, the MJX scene with its dynamic obstacles) and ``labels``
(``mjx_hj.dataset.labels.step_labels`` alone: exact distances and contact flags), and the
trajectory start (``start``: layout, designation, reset) that each refill segment computes for
every lane; ``segment`` is the build's own compiled call (``build._refill_program``: the starts,
then ``REFILL_SEGMENT`` iterations of every lane, records stacked, from fresh starts), without its
host work. The other parts' states come from the build's own trajectory start followed by ``--warmup`` steps of the physics, so the arm
is moving and the objects are resting on the table. Reported per part and lane count: the
compile, the best of ``--repeats`` calls and lane-iterations/s, with the model's sizes (dofs,
geoms, contact slots, constraint rows, solver iterations) and the machine. Nothing is written: the build's own split
(``mjx-hj dataset build``) says how it adds up with video workers and writing.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp

from mjx_hj import validation
from mjx_hj.hardware import best_time_s, describe, hardware_info

PARTS: tuple[str, ...] = ("physics", "labels", "iteration", "start", "segment")


def model_sizes(env: Any) -> dict[str, int]:
    """Dofs, geoms, contact slots and constraint rows of the scene's MJX model (one state)."""
    from mujoco import mjx

    m = env.mjx_model
    d = mjx.make_data(m)
    return {"nv": int(m.nv), "ngeom": int(m.ngeom), "contact_slots": int(d.contact.dist.shape[0]),
            "efc_rows": int(d.efc_D.shape[0]) if hasattr(d, "efc_D") else -1,
            "solver_iterations": int(m.opt.iterations), "ls_iterations": int(m.opt.ls_iterations)}


def bench_dataset(lanes: tuple[int, ...], parts: tuple[str, ...], config: Any, repeats: int,
                  warmup: int, seed: int = 0) -> Iterator[dict[str, Any]]:
    """One row per (part, lane count), as each is measured (a run cut by a time limit keeps
    what it printed): compile s, best call s, lane-iterations/s."""
    from mjx_hj.dataset import build, labels as lab

    for part in parts:
        if part not in PARTS:
            raise ValueError(f"unknown part {part!r}; accepted parts: {list(PARTS)}")
    repeats = validation.integer("--repeats", repeats, 1)
    warmup = validation.integer("--warmup", warmup, 0)
    lanes = tuple(validation.integer("--lanes", B, 1) for B in lanes)
    args = build._program_args(config)
    start, body = build._rollout(*args)
    env = build.scene_for(args[0])
    settle = config.settle_steps
    sizes = model_sizes(env)
    hardware = hardware_info()
    for B in lanes:
        keys = jnp.stack([build.trajectory_key(seed, i) for i in range(B)])
        # One compile of the lanes' starts: the states timed below and the ``start`` part.
        tick = time.perf_counter()
        compiled_start = jax.jit(jax.vmap(start)).lower(keys).compile()
        start_compile_s = time.perf_counter() - tick
        carry, fixed = compiled_start(keys)
        step_keys = fixed["step_keys"]

        def one(c, f, i, k):
            return body(f)(c, (i, k))

        iteration = jax.jit(jax.vmap(one, in_axes=(0, 0, None, 0)))
        physics = jax.jit(jax.vmap(env.step))
        labels = jax.jit(jax.vmap(lambda s, code, ref, moved: lab.step_labels(env, s.data["physics"], s.data["latched"],
                                                                                code, ref, moved)))
        zero_action = jnp.zeros((B, 7)).at[:, 6].set(-1.0)
        state = carry[0]
        # Warm the scene up with the physics alone (compiled once, reused by the physics part).
        tick = time.perf_counter()
        compiled_physics = physics.lower(state, zero_action).compile() if "physics" in parts or warmup else None
        physics_compile_s = time.perf_counter() - tick
        for _ in range(warmup):
            state = compiled_physics(state, zero_action)
        state = jax.block_until_ready(state)
        carry = (state, *carry[1:])
        n = len(env.specs)
        ref = state.data["physics"].xpos[:, env._object_bodies, :2]
        moved = jnp.zeros((B, 1 + n), bool)
        for part in parts:
            if part == "physics":
                compile_s, call = physics_compile_s, (lambda s: compiled_physics(s, zero_action))
                arg = state
            elif part == "labels":
                tick = time.perf_counter()
                compiled = labels.lower(state, fixed["code"], ref, moved).compile()
                compile_s = time.perf_counter() - tick
                call, arg = (lambda _: compiled(state, fixed["code"], ref, moved)), None
            elif part == "start":  # what a refill segment computes for every lane before its iterations
                compile_s, call, arg = start_compile_s, (lambda _: compiled_start(keys)), None
            elif part == "segment":  # the build's compiled call: REFILL_SEGMENT iterations of every lane
                new_lanes, segment = build._refill_program(*args)
                lanes0 = jax.jit(new_lanes)(keys)
                no = jnp.zeros(B, bool)
                tick = time.perf_counter()
                compiled = segment.lower(lanes0, keys, no, no).compile()
                compile_s = time.perf_counter() - tick
                call, arg = (lambda ls: compiled(ls, keys, no, no)[0]), lanes0
            else:
                i = jnp.asarray(settle + 1, jnp.int32)
                k = step_keys[:, settle + 1]
                tick = time.perf_counter()
                compiled = iteration.lower(carry, fixed, i, k).compile()
                compile_s = time.perf_counter() - tick
                call, arg = (lambda c: compiled(c, fixed, i, k)[0]), carry
            best_s, _ = best_time_s(call, arg, repeats)
            iterations = build.REFILL_SEGMENT if part == "segment" else 1
            yield {"part": part, "lanes": B, "compile_s": round(compile_s, 2), "best_call_s": round(best_s, 5),
                   "lane_iterations_per_s": round(B * iterations / best_s, 1), "repeats": repeats,
                   "dynamic_obstacles": config.dynamic_obstacles, **sizes,
                   "hardware": describe(hardware), "backend": hardware["backend"]}


def run_bench_dataset(args: argparse.Namespace) -> int:
    from mjx_hj.dataset.build import DatasetConfig

    config = DatasetConfig(dynamic_obstacles=not args.kinematic_obstacles, solver_iterations=args.solver_iterations)
    rows = []
    for r in bench_dataset(tuple(args.lanes), tuple(args.parts), config, args.repeats, args.warmup, args.seed):
        rows.append(r)
        if args.json:
            print(json.dumps(r), flush=True)
        else:
            print(f"bench dataset {r['part']:9s} lanes {r['lanes']:5d}: {r['best_call_s'] * 1e3:9.2f} ms a call, "
                  f"{r['lane_iterations_per_s']:10,.0f} lane-iterations/s, compile {r['compile_s']:.1f} s", flush=True)
    if rows and not args.json:
        r = rows[0]
        print(f"  model: nv {r['nv']}, {r['ngeom']} geoms, {r['contact_slots']} contact slots, "
              f"{r['efc_rows']} constraint rows, solver {r['solver_iterations']} / line search {r['ls_iterations']} "
              f"iterations; dynamic obstacles {r['dynamic_obstacles']}")
        print(f"  hardware: {r['hardware']}")
    return 0


def register(bench: argparse._SubParsersAction) -> None:
    """Add ``bench dataset`` to the ``mjx-hj`` command."""
    from mjx_hj.dataset.build import DatasetConfig

    d = DatasetConfig()
    parser = bench.add_parser("dataset", help="time a dataset build's batched iteration and its parts",
                              description=__doc__.splitlines()[0])
    parser.add_argument("--lanes", type=int, nargs="+", default=[64, 256], help="batch widths to time")
    parser.add_argument("--parts", nargs="+", default=list(PARTS), help=f"of {list(PARTS)}")
    parser.add_argument("--solver-iterations", type=int, default=d.solver_iterations)
    parser.add_argument("--kinematic-obstacles", action="store_true", help="obstacles as Safe Grab's kinematic ghosts")
    parser.add_argument("--warmup", type=int, default=20, help="physics steps before timing (objects settle, arm moves)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="one JSON object per row")
    parser.set_defaults(func=run_bench_dataset)
