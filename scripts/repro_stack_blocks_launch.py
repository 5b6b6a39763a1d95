"""Repro (fixed, issue 2): Stack Blocks-3 scene 4 of the fixed scenes (seed 7) launched its two
non-base blocks on the first control step when reset and step ran in one ``jit(vmap(...))``,
but not when the same reset and step ran unbatched in one jit, or as ``jit(vmap(reset))`` then
``jit(vmap(step))``. Measured on the CPU, jax 0.10.2, before the fix: block z after one step
0.186 / 0.186 (launched: straight up by 0.161 m) against 0.025 (at rest).

Cause: not the reset (its poses, contacts and warmstart are the same on every path) but MJX's
elliptic-cone line search: at the third physics substep the squared tangential force at the
full Newton step rounded below zero in float32, ``sqrt`` gave a NaN line-search cost, the solver
took that step (true constraint cost 123 -> 487 instead of -> 22) and stopped on the negative
improvement. Which program rounds below zero is down to XLA's fusion, hence the fused-only
symptom. Fixed by ``mjx_hj.envs.mjx_solver_fix`` (applied on import of ``mjx_hj.envs.robot``):
all three paths now print 0.025 for every block.

    python scripts/repro_stack_blocks_launch.py
"""

import mjx_hj  # noqa: F401  (XLA flags before jax)

import jax
import numpy as np

from mjx_hj.envs import make
from mjx_hj.eval.rollout import scene_keys

env = make("stack_blocks_3")
keys = scene_keys(7, 50)[4:5]


def reset_then_step(key):
    state = env.reset(key)
    return env.block_poses(env.step(state, env.nominal_action(state)).data["physics"])[:, 2]


fused = np.asarray(jax.jit(jax.vmap(reset_then_step))(keys))[0]
unbatched = np.asarray(jax.jit(reset_then_step)(keys[0]))
state = jax.jit(jax.vmap(env.reset))(keys)
stepped = jax.jit(jax.vmap(lambda s: env.step(s, env.nominal_action(s))))(state)
separate = np.asarray(jax.vmap(env.block_poses)(stepped.data["physics"]))[0, :, 2]
print("block z after one step: fused jit(vmap)", fused.round(3), "| unbatched jit", unbatched.round(3),
      "| jit(vmap(reset)) then jit(vmap(step))", separate.round(3))
