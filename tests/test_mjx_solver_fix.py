"""The MJX elliptic line-search fix (mjx_hj.envs.mjx_solver_fix) is in place, and the Stack
Blocks-3 scene that it cured (scene 4 of seed 7: two blocks launched 0.16 m up on the first step
when reset and step ran fused in one jit(vmap)) stays at rest on that path."""

import mjx_hj  # noqa: F401

import jax
import numpy as np

from mjx_hj.envs import make, mjx_solver_fix


def test_solver_fix_applied():
    from mujoco.mjx._src import solver

    assert mjx_solver_fix.apply()
    assert getattr(solver._LSPoint.create.__func__, "mjx_hj_patched", False)


def test_stack_blocks_scene4_fused_reset_step_stays_at_rest():
    from mjx_hj.eval.rollout import scene_keys

    env = make("stack_blocks_3")

    def reset_then_step(key):
        state = env.reset(key)
        return env.block_poses(env.step(state, env.nominal_action(state)).data["physics"])[:, 2]

    z = np.asarray(jax.jit(jax.vmap(reset_then_step))(scene_keys(7, 50)[4:5]))[0]
    np.testing.assert_allclose(z, 0.025, atol=0.002)
