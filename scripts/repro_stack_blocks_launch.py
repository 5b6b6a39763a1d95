"""Repro (open, issue 2): Stack Blocks-3 scene 4 of the fixed scenes (seed 7) launches its two
non-base blocks on the first control step when reset and step run in one ``jit(vmap(...))``,
but not when the same reset and step run unbatched in one jit, or as ``jit(vmap(reset))`` then
``jit(vmap(step))``. Measured on the CPU, jax 0.10.2: block z after one step 0.186 / 0.186
(launched: straight up by 0.161 m, xy unchanged; the reset poses inside the fused program are
right) against 0.025 (at rest); a ``lax.optimization_barrier`` between reset and step, or
forcing every reset leaf to be batched, does not change it. The eval rollouts fuse reset and
step this way, so their Stack Blocks episodes see it (late first grasps, blow-ups).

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
