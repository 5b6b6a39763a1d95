"""mjx-hj envs as brax envs: brax's wrappers agree with our env step for step, and brax's PPO trains on one."""

import functools

import mjx_hj  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo

from mjx_hj.envs import make
from mjx_hj.envs.base import State
from mjx_hj.envs.brax_env import BraxEnv, safety_reward, unsafe, wrap_for_training

NUM_ENVS = 16
STEPS = 75  # past the toy env's 60-step time limit: every env ends (and restarts) at least once


@pytest.fixture(scope="module")
def toy():
    return make("toy")


def test_wrapped_env_agrees_with_ours_step_for_step(toy):
    """brax's training wrappers over BraxEnv give our env's obs, done, time-limit flag and the
    documented reward for the same keys and actions, auto-reset included, with no NaN."""
    wrapped = brax_training.wrap(BraxEnv(toy), episode_length=toy.episode_length)
    keys = jax.random.split(jax.random.PRNGKey(3), NUM_ENVS)
    actions = jax.random.uniform(jax.random.PRNGKey(4), (STEPS, NUM_ENVS, toy.action_size), minval=-1.0, maxval=1.0)
    # Half the boats steer against the current (slowest drift): they reach the time limit
    # before the finish line, the others mostly finish first (a terminal end).
    actions = actions.at[:, : NUM_ENVS // 2, 0].set(-1.0)

    def brax_rollout(keys, actions):
        def body(state, action):
            state = wrapped.step(state, action)
            return state, (state.obs, state.reward, state.done, state.info["truncation"], state.info["steps"])

        first = wrapped.reset(keys)
        return first.obs, jax.lax.scan(body, first, actions)[1]

    def our_rollout(keys, actions):
        first = jax.vmap(toy.reset)(keys)

        def body(state, action):
            stepped = jax.vmap(toy.step)(state, action)
            ended = stepped.done > 0.5
            restarted = jax.tree_util.tree_map(
                lambda f, s: jnp.where(ended.reshape(ended.shape + (1,) * (s.ndim - 1)), f, s), first, stepped
            )
            reward = jax.vmap(safety_reward)(state, stepped)
            return restarted, (restarted.obs, reward, stepped.done, stepped.info["truncated"])

        return first.obs, jax.lax.scan(body, first, actions)[1]

    brax_first, (obs, reward, done, truncation, steps) = jax.jit(brax_rollout)(keys, actions)
    our_first, (our_obs, our_reward, our_done, our_truncated) = jax.jit(our_rollout)(keys, actions)

    np.testing.assert_allclose(brax_first, our_first, atol=1e-6)
    np.testing.assert_allclose(obs, our_obs, atol=1e-5)  # after an end: the episode's first obs
    np.testing.assert_array_equal(done, our_done)
    np.testing.assert_array_equal(truncation, our_truncated)
    np.testing.assert_allclose(reward, our_reward, atol=1e-6)
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(reward))
    # The run covers both kinds of end, and some steps inside a rock (a nonzero reward).
    terminal = (np.asarray(our_done) > 0.5) & (np.asarray(our_truncated) < 0.5)
    assert terminal.any() and (np.asarray(our_truncated) > 0.5).any()
    assert (np.asarray(reward) < 0).any()
    # brax's step count restarts with each episode and never passes our time limit.
    assert np.asarray(steps).max() == toy.episode_length


def test_ppo_trains_on_the_toy_env(toy):
    """brax's PPO runs a few iterations on BraxEnv(toy) and returns finite params and metrics."""
    env = BraxEnv(toy)
    make_policy, params, metrics = ppo.train(
        environment=env,
        wrap_env_fn=wrap_for_training,
        episode_length=env.episode_length,
        num_timesteps=2 * 8 * 10 * 2,  # two training steps
        num_envs=8,
        batch_size=8,
        num_minibatches=2,
        unroll_length=10,
        num_updates_per_batch=1,
        num_evals=1,  # one training epoch, then one evaluation
        num_eval_envs=8,
        seed=1,
        network_factory=functools.partial(
            ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(16,), value_hidden_layer_sizes=(16,)
        ),
    )
    leaves = [x for x in jax.tree_util.tree_leaves(params) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    assert leaves and all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    for key in ("eval/episode_reward", "eval/episode_unsafe", "training/total_loss", "training/policy_loss"):
        assert np.isfinite(metrics[key]), key
    # the reward is minus the unsafe steps on the toy env (no task score)
    assert metrics["eval/episode_reward"] == pytest.approx(-metrics["eval/episode_unsafe"])
    policy = make_policy(params, deterministic=True)
    action, _ = policy(toy.reset(jax.random.PRNGKey(0)).obs[None], jax.random.PRNGKey(1))
    assert action.shape == (1, toy.action_size) and bool(jnp.all(jnp.abs(action) <= 1.0))


def test_unsafe_fails_closed():
    h = jnp.array([0.5, 0.0, -0.1, jnp.nan, jnp.inf, -jnp.inf])
    state = State(data={}, obs=jnp.zeros(1), h=h, done=jnp.zeros(()))
    np.testing.assert_array_equal(unsafe(state), [0.0, 0.0, 1.0, 1.0, 0.0, 1.0])


def test_unsupported_uses_fail_loud(toy):
    env = BraxEnv(toy)
    with pytest.raises(ValueError, match="episode_length 100 differs.*episode_length=60"):
        wrap_for_training(env, episode_length=100)
    with pytest.raises(ValueError, match="action_repeat 2"):
        wrap_for_training(env, episode_length=60, action_repeat=2)
    with pytest.raises(ValueError, match="randomization_fn"):
        wrap_for_training(env, episode_length=60, randomization_fn=lambda sys: (sys, None))
    with pytest.raises(AttributeError, match="no brax System"):
        env.sys  # noqa: B018
    vector_reward = BraxEnv(toy, reward_fn=lambda previous, current: current.obs[:2])
    first = jax.eval_shape(vector_reward.reset, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"one scalar per env.*\(2,\)"):
        jax.eval_shape(vector_reward.step, first, jnp.zeros(toy.action_size))
    assert env.observation_size == toy.observation_size and env.action_size == toy.action_size
