"""A GT Single set as a distillation teacher (train/distill.py): its value is the runtime
composition's, its policy the most binding named filter's; a set of the wrong size is refused."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mjx_hj  # noqa: F401  (sets XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj import envs
from mjx_hj.networks import mean_action
from mjx_hj.safety_filter import from_trained, single_filter_observation
from mjx_hj.train.distill import load_teacher, teacher_policy, teacher_q
from mjx_hj.trained import TrainedFilter

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


@pytest.fixture(scope="module")
def setup():
    env = envs.make("safe_wipe")
    teacher = load_teacher(CHECKPOINTS / "safe_wipe" / "single", env, "safe_wipe")
    # Real states: a reset under each of the task's constraint codes (singles and pairs).
    codes = jnp.asarray(env.config.constraint_sets, jnp.float32)
    keys = jax.random.split(jax.random.key(3), codes.shape[0])
    obs = jax.vmap(env.reset_with_constraint)(keys, codes).obs
    actions = jax.random.uniform(jax.random.key(4), (2, obs.shape[0], env.action_size), minval=-1, maxval=1)
    return env, teacher, obs, actions


def test_a_single_sets_value_is_the_lowest_over_the_named_slots(setup):
    env, teacher, obs, actions = setup
    k = env.constraint_size
    q = np.asarray(teacher_q(teacher, obs, actions))  # [2, B]
    members = np.stack([np.asarray(teacher.single(i).q(single_filter_observation(obs, i, k), actions))
                        for i in range(k)])  # [K, 2, B]
    code = np.asarray(obs[:, -k:]) > 0.5
    assert code.sum(1).min() >= 1 and code.sum(1).max() >= 2  # singles and pairs
    for b in range(obs.shape[0]):
        np.testing.assert_allclose(q[:, b], members[code[b], :, b].min(0), rtol=1e-6)
    # The runtime composition ranks the nominal action by the same value.
    composed = from_trained(teacher)
    out = composed.batch(obs, actions[0], jax.random.split(jax.random.key(5), obs.shape[0]))
    np.testing.assert_allclose(np.asarray(out.q_nominal), q[0], rtol=1e-6)


def test_a_single_sets_policy_is_its_most_binding_named_filters(setup):
    env, teacher, obs, _ = setup
    k = env.constraint_size
    mu, log_std = teacher_policy(teacher, obs)
    code = np.asarray(obs[:, -k:]) > 0.5
    for b in range(obs.shape[0]):
        values = {}
        for i in np.flatnonzero(code[b]):
            member = teacher.single(int(i))
            o = single_filter_observation(obs[b], int(i), k)
            mu_i, log_std_i = member.spec.actor().apply(member.actor_params, o)
            values[int(i)] = (float(member.q(o, mean_action(mu_i))), mu_i, log_std_i)
        binding = min(values, key=lambda i: values[i][0])
        np.testing.assert_allclose(mu[b], values[binding][1], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(log_std[b], values[binding][2], rtol=1e-5, atol=1e-6)


def test_a_general_teacher_is_unchanged_and_a_foreign_set_is_refused(setup):
    env, _, obs, actions = setup
    general = load_teacher(CHECKPOINTS / "safe_wipe" / "general", env, "safe_wipe")
    np.testing.assert_array_equal(np.asarray(teacher_q(general, obs, actions)), np.asarray(general.q(obs, actions)))
    sb4 = envs.make("stack_blocks_4")
    with pytest.raises(ValueError, match="does not match"):
        load_teacher(CHECKPOINTS / "safe_wipe" / "single", sb4, "stack_blocks_4")


def test_a_single_set_with_a_filter_per_slot_missing_is_refused(setup, tmp_path):
    """Two filters for Safe Wipe's three constraint slots: composing them would leave a slot unguarded."""
    env, teacher, _, _ = setup
    spec = dataclasses.replace(teacher.spec, n_filters=2, params_sha256=None)
    take = lambda x: x[:2]  # noqa: E731
    TrainedFilter(jax.tree.map(take, teacher.actor_params), jax.tree.map(take, teacher.critic_params),
                  spec).save(tmp_path / "two")
    with pytest.raises(ValueError, match=r"has 2 filters; composing it for safe_wipe needs one per constraint slot \(3\)"):
        load_teacher(tmp_path / "two", env, "safe_wipe")
