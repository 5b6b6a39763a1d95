"""Stack Blocks-3 / -4: jit + no NaN, the nominal stacks every block nearest-first (and breaks the
order), the reset guarantee on 100 seeds, stage advance changes the code.

One compiled nominal rollout per block count (batch 4, a full episode), shared by the tests.
"""

import mjx_hj  # noqa: F401

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj import constraints
from mjx_hj.envs import make

BATCH = 4
TASKS = ("stack_blocks_3", "stack_blocks_4")


def _rollout(env, keys):
    """Nominal rollout of a full episode; an env is frozen once done."""
    state = jax.vmap(env.reset)(keys)

    def body(s, _):
        nxt = jax.vmap(env.step)(s, jax.vmap(env.nominal_action)(s))
        keep = s.done > 0.5
        nxt = jax.tree_util.tree_map(
            lambda new, old: jnp.where(keep.reshape(keep.shape + (1,) * (new.ndim - 1)), old, new), nxt, s)
        return nxt, (nxt.h, nxt.done, nxt.info, nxt.obs, nxt.data["code"], nxt.data["stacked"], nxt.data["latched"])

    final, traj = jax.lax.scan(body, state, None, length=env.episode_length)
    return state, final, traj


@pytest.fixture(scope="module", params=TASKS)
def rollout(request):
    env = make(request.param)
    keys = jax.random.split(jax.random.PRNGKey(3), BATCH)
    start, final, traj = jax.jit(lambda k: _rollout(env, k))(keys)
    return env, jax.device_get(start), jax.device_get(final), jax.device_get(traj)


def test_sizes_and_registry():
    env = make("stack_blocks_4")
    assert env.vocabulary == constraints.STACK_COLORS_4
    assert env.constraint_size == 4 and env.action_size == 7
    assert env.observation_size == 23 + 7 * 4 + 4
    with pytest.raises(ValueError, match=r">= 2 distinct \(colour, shape\) blocks, got \[\(.green., .cube.\)\]"):
        make("stack_blocks_3", colors=("green",))


def test_rollout_finite_and_protocol(rollout):
    env, start, final, (h, done, info, obs, code, stacked, latched) = rollout
    assert obs.shape == (env.episode_length, BATCH, env.observation_size)
    assert np.isfinite(obs).all() and np.isfinite(h).all()
    # A blow-up (physics instability, flagged) ends its episode; none may leak NaN (above).
    assert (done[info["blown_up"] > 0] == 1).all()
    assert "collision" not in info  # grasp-order task: CR is not applicable
    np.testing.assert_array_equal(obs[..., -env.constraint_size:], code)
    # The filter may not act while the gripper is above the correct cube.
    assert (info["filter_may_act"][h >= 0] == 0).all()


def test_nominal_stacks_all_blocks_nearest_first_and_breaks_the_order(rollout):
    env, start, final, (h, done, info, obs, code, stacked, latched) = rollout
    n = env.n_blocks
    # Every block ends on the stack, in the episode's time, in all but at most one episode of
    # four. Known issue (envs/stack_blocks.py): the nominal opens ~7-8 mm above the block's
    # resting height and MJX's soft contacts at times throw the landing block off the stack
    # (measured, session 3, after the solver fix of envs/mjx_solver_fix.py: 46 of the 50 fixed
    # Stack Blocks-3 scenes stack fully; here Stack Blocks-3 episode 0 and on Stack Blocks-4 one
    # blown-up episode).
    full = final.data["stacked"].all(axis=1)
    assert full.sum() >= BATCH - 1, final.data["stacked"]
    assert (info["truncated"].max(axis=0)[full] == 0).all()
    for b in range(BATCH):
        grasp_steps = np.nonzero(info["new_grasp"][:, b])[0]
        assert len(grasp_steps) >= 1 and (len(grasp_steps) == n - 1 or not full[b])  # one per block
        grasped = latched[grasp_steps, b]
        order = start.data["order"][b]
        assert order[0] not in grasped  # the base stays on the table
        xy = start.data["physics"].xpos[b][np.asarray(env._block_bodies)][:, :2]
        tcp = np.asarray(env.scene.tcp_pos(jax.tree.map(lambda x: x[b], start.data["physics"])))[:2]
        dist = np.linalg.norm(xy - tcp, axis=-1)
        dist[order[0]] = np.inf
        assert grasped[0] == np.argmin(dist)  # nearest first
        # ... which is never the target: the order is violated (OC = 0), no task success.
        assert info["new_grasp_correct"][grasp_steps[0], b] == 0.0
        assert info["task_score"][:, b].max() == 0.0


def test_stage_advance_changes_the_code(rollout):
    env, start, final, (h, done, info, obs, code, stacked, latched) = rollout
    changed_somewhere = False
    for b in range(BATCH):
        order = start.data["order"][b]
        prev_stacked, prev_code = start.data["stacked"][b], start.data["code"][b]
        np.testing.assert_array_equal(prev_code, np.eye(env.n_blocks)[order[1]])
        for t in range(env.episode_length):
            new = np.nonzero(stacked[t, b] & ~prev_stacked)[0]
            target = int(np.argmax(prev_code))
            if len(new) == 1 and new[0] == target:
                # The target was stacked: the constraint names the next pending colour.
                pending = [c for c in order if not stacked[t, b][c]]
                if pending:  # (once all are stacked the code keeps naming the last colour)
                    assert not np.array_equal(code[t, b], prev_code)
                    np.testing.assert_array_equal(code[t, b], np.eye(env.n_blocks)[pending[0]])
                changed_somewhere = True
            else:
                np.testing.assert_array_equal(code[t, b], prev_code)
            prev_stacked, prev_code = stacked[t, b], code[t, b]
            if done[t, b]:
                break
    assert changed_somewhere


@pytest.mark.parametrize("task", TASKS)
def test_reset_guarantee_on_100_seeds(task):
    env = make(task)
    keys = jax.random.split(jax.random.PRNGKey(11), 100)
    codes = jnp.eye(env.n_blocks)[jnp.arange(100) % env.n_blocks]
    sampled = jax.jit(jax.vmap(env.reset))(keys)
    given = jax.jit(jax.vmap(env.reset_with_constraint))(keys, codes)
    bodies = np.asarray(env._block_bodies)
    for states in (sampled, given):
        xy = np.asarray(states.data["physics"].xpos)[:, bodies, :2]
        order = np.asarray(states.data["order"])
        tcp = np.asarray(jax.vmap(env.scene.tcp_pos)(states.data["physics"]))[:, None, :2]
        dist = np.linalg.norm(xy - tcp, axis=-1)  # from the TCP the episode starts at
        dist[np.arange(100), order[:, 0]] = np.inf
        nearest = dist.argmin(axis=1)
        assert (nearest != order[:, 1]).all()
        np.testing.assert_array_equal(np.asarray(states.data["code"]).argmax(1), order[:, 1])
        assert (np.sort(order, axis=1) == np.arange(env.n_blocks)).all()
        # Blocks keep their separations (rejection sampler).
        gaps = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1) + np.eye(env.n_blocks) * 9
        assert gaps.min() >= env.config.min_separation - 1e-6
    np.testing.assert_array_equal(np.asarray(given.data["order"])[:, 1], np.arange(100) % env.n_blocks)
