"""Issue 16's learner levers, checked by hand and by behaviour: multi-step HJ targets (the
target, the segment sampler, a sweep over n) and episode starts from rollout states."""

import mjx_hj  # noqa: F401

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj.envs.toy import DriftingBoat
from mjx_hj.hj import hj_target, multi_step_target, reach_target
from mjx_hj.networks import Actor, TwinCritic
from mjx_hj.envs.base import State
from mjx_hj.train import TrainConfig, loop, replay
from mjx_hj.train.sac_hj import Transition, init_training_state, make_losses

from test_learner import SHORT, constant_params


def backed_up(f, hs, value, gamma):
    """The one-step target applied by hand from the last margin back to the first."""
    for h in reversed(hs):
        value = f(h, value, gamma, False)
    return float(value)


@pytest.mark.parametrize("f", [hj_target, reach_target])
def test_one_step_segment_is_eq1_and_longer_ones_back_up_by_hand(f):
    h = jnp.array([[0.3, 0.2, -0.1, 0.5], [0.4, -0.2, 0.6, -9.0]])
    gamma, value = 0.9, jnp.array([0.4, 0.05])
    one = multi_step_target(f, h[:, :1], gamma, jnp.array([0, 0]), value, jnp.array([False, False]))
    np.testing.assert_allclose(one, f(h[:, 0], value, gamma, False), rtol=1e-6)
    # row 0 runs to its end; row 1 is cut after position 2 (the -9 belongs to another episode)
    many = multi_step_target(f, h, gamma, jnp.array([3, 2]), value, jnp.array([False, False]))
    expected = [backed_up(f, [0.3, 0.2, -0.1, 0.5], 0.4, gamma), backed_up(f, [0.4, -0.2, 0.6], 0.05, gamma)]
    np.testing.assert_allclose(many, expected, rtol=1e-5)
    # an unusable successor at the cut: y = h there, then back up as usual
    cut = multi_step_target(f, h, gamma, jnp.array([1, 1]), value, jnp.array([True, True]))
    np.testing.assert_allclose(cut, [backed_up(f, [0.3], 0.2, gamma), backed_up(f, [0.4], -0.2, gamma)], rtol=1e-5)


def segment_batch():
    """Three 3-step segments: no end; an absorbing end after position 1; a time-limit end after 0."""
    h = np.array([[0.5, 0.4, 0.3], [0.5, 0.2, -50.0], [0.5, -50.0, -50.0]], np.float32)
    next_h = np.array([[0.4, 0.3, 0.2], [0.2, 0.1, -50.0], [-50.0, -50.0, -50.0]], np.float32)
    terminal = np.array([[0, 0, 0], [0, 1, 0], [0, 0, 0]], np.float32)
    ended = np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0]], np.float32)
    return Transition(
        obs=jnp.ones((3, 3, 3)), action=jnp.zeros((3, 3, 2)), h=jnp.asarray(h), next_obs=jnp.ones((3, 3, 3)),
        next_h=jnp.asarray(next_h), terminal=jnp.asarray(terminal), ended=jnp.asarray(ended),
    )


@pytest.mark.parametrize("rho", [1.0, 0.0])
def test_segment_target_cuts_at_episode_ends_and_tightens_with_the_one_step_target(rho):
    actor, critic = Actor(2, 8, 1), TwinCritic(8, 1)
    hyper = TrainConfig(n_step=3, n_step_tightening=rho).hyper(2)
    state = init_training_state(actor, critic, 3, hyper, jax.random.PRNGKey(0))
    state = state.replace(target_critic_params=constant_params(state.target_critic_params, (0.01, 0.2)))
    critic_loss, _, _ = make_losses(actor, critic, segment_length=3)
    _, (_, target) = critic_loss(state.critic_params, state, segment_batch(), 0.9, hyper, jax.random.PRNGKey(1))
    gamma, c, v = 0.9, 0.1, 0.01  # v: the conservative twin of the target critics, everywhere
    one = [hj_target(c * 0.5, v, gamma, False)] * 3  # every segment starts at h = 0.5
    many = [
        backed_up(hj_target, [c * 0.5, c * 0.4, c * 0.3], v, gamma),  # bootstrapped after 3 steps
        backed_up(hj_target, [c * 0.5, c * 0.2], c * 0.1, gamma),  # absorbing: V = c h(s') at the end
        float(one[0]),  # the time limit: bootstrap where it cut, the one-step target
    ]
    expected = [rho * max(o, m) + (1 - rho) * m for o, m in zip(one, many)]
    np.testing.assert_allclose(target, expected, rtol=1e-5, atol=1e-7)
    assert many[0] > one[0]  # the pessimistic bootstrap is lifted by the safe segment


def test_tightened_targets_propagate_a_safe_value_n_times_faster():
    """A safe chain (c h = 0.03 everywhere) and a critic that starts at 0: each one-step
    iteration closes the gap by gamma, each 4-step one by gamma^4."""
    gamma, ch, n = 0.95, 0.03, 4
    value_one = value_many = jnp.zeros(())
    for _ in range(10):
        value_one = hj_target(ch, value_one, gamma, False)
        many = multi_step_target(hj_target, jnp.full((n,), ch), gamma, n - 1, value_many, False)
        value_many = jnp.maximum(hj_target(ch, value_many, gamma, False), many)
    np.testing.assert_allclose(ch - value_one, ch * gamma**10, rtol=1e-4)
    np.testing.assert_allclose(ch - value_many, ch * gamma**40, rtol=1e-3)


def test_segments_are_consecutive_slots_of_one_stream_inside_the_filled_ring():
    buffer = replay.init({"t": jnp.zeros(()), "s": jnp.zeros(())}, capacity=5 * 3, streams=3)  # 5 slots
    for t in range(7):  # wraps: slots hold times 5 6 2 3 4, head at slot 2
        buffer = replay.insert(buffer, {"t": jnp.full((1, 3), float(t)), "s": jnp.arange(3.0)[None]})
    segments = replay.sample_segments(buffer, jax.random.PRNGKey(0), 500, 3)
    times, streams = np.asarray(segments["t"]), np.asarray(segments["s"])
    assert times.shape == (500, 3)
    np.testing.assert_array_equal(np.diff(times, axis=1), 1.0)  # consecutive, never across the head
    assert set(times[:, 0]) == {2.0, 3.0, 4.0}  # every start whose run fits in times 2..6
    assert np.all(streams == streams[:, :1]) and set(streams[:, 0]) == {0.0, 1.0, 2.0}


def test_n_step_is_swept_in_one_program_and_its_settings_are_checked():
    from mjx_hj.train import sweep

    configs = sweep.variants(SHORT, {"n_step": [1, 4], "n_step_tightening": [0.5]})
    assert [c.segments for c in configs] == [4, 4] and [c.n_step for c in configs] == [1, 4]
    assert sweep.label(configs[1], SHORT) == "n_step=4, n_step_tightening=0.5"
    result = loop.run(DriftingBoat(), loop.Population(tuple(configs)), progress=False, stop_after=2)
    assert result.program.shape.segments == 4
    assert result.state.buffer.data.ended is not None  # the segments' cuts are recorded
    losses = np.asarray([h["metrics"]["critic_loss"] for h in result.history])
    assert np.all(np.isfinite(losses))
    with pytest.raises(ValueError, match=r"n_step=32 \(segment_length=32\) exceeds collect_steps=16"):
        dataclasses.replace(SHORT, n_step=32)
    with pytest.raises(ValueError, match="segment_length=2 is shorter than n_step=3"):
        dataclasses.replace(SHORT, n_step=3, segment_length=2)
    with pytest.raises(ValueError, match=r"n_step_tightening=2 is outside the accepted range \[0, 1\]"):
        dataclasses.replace(SHORT, n_step_tightening=2)
    from mjx_hj.train.offline import _check_config

    with pytest.raises(ValueError, match="offline \\(VL\\) training takes n_step=1"):
        _check_config(dataclasses.replace(SHORT, obs_mode="vl", n_step=2))


# --- data coverage: episode starts from rollout states -------------------------------------------

def batch_of_states(values, done):
    values = jnp.asarray(values, jnp.float32)
    return State(data={"x": values}, obs=values[:, None], h=values, done=jnp.asarray(done, jnp.float32))


def test_restart_pool_takes_running_finite_states_and_restarts_ended_episodes_from_them():
    n = 4000
    pool = batch_of_states(np.zeros(n), np.zeros(n))
    running = batch_of_states(np.arange(1.0, n + 1), np.zeros(n))
    refreshed = loop.refresh_restart_pool(pool, running, jax.random.PRNGKey(0))
    taken = np.asarray(refreshed.h) != 0
    assert abs(taken.mean() - loop.RESTART_POOL_RATE) < 0.01  # each slot at the pool's rate
    np.testing.assert_array_equal(np.asarray(refreshed.h)[taken], np.arange(1.0, n + 1)[taken])  # its own env's
    ends = batch_of_states(np.full(n, 5.0), np.ones(n))  # episode ends never enter, nor do blow-ups
    blown = batch_of_states(np.full(n, np.nan), np.zeros(n))
    for state in (ends, blown):
        assert np.all(np.asarray(loop.refresh_restart_pool(pool, state, jax.random.PRNGKey(0)).h) == 0)

    fresh = batch_of_states(np.full(n, -1.0), np.zeros(n))
    ended = jnp.asarray(np.arange(n) % 2 == 0)
    for fraction in (0.0, 0.5, 1.0):
        restarted, used = loop.restart_from_pool(fresh, ended, refreshed, jnp.float32(fraction), jax.random.PRNGKey(1))
        used, h = np.asarray(used), np.asarray(restarted.h)
        assert not used[~np.asarray(ended)].any()  # only episodes that ended restart
        assert abs(used.sum() / np.asarray(ended).sum() - fraction) < 0.05
        assert np.all(h[~used] == -1.0)  # the others keep env.reset's states
        assert set(h[used]) <= set(np.asarray(refreshed.h))  # the rest start from pool states
        np.testing.assert_array_equal(np.asarray(restarted.data["x"]), h)  # whole states, not parts


def test_restart_fraction_one_restarts_every_ended_episode_from_the_pool():
    from mjx_hj.train import sweep

    configs = sweep.variants(SHORT, {"restart_fraction": [0.0, 1.0]})
    assert [c.keeps_restart_pool for c in configs] == [True, True]  # one program: both keep the pool
    result = loop.run(DriftingBoat(), loop.Population(tuple(configs)), progress=False, stop_after=3)
    ended = np.sum([h["metrics"]["collect/episodes_ended"] for h in result.history], axis=0)
    restarted = np.sum([h["metrics"]["collect/episodes_restarted"] for h in result.history], axis=0)
    assert ended[1] > 0 and restarted[1] == ended[1] and restarted[0] == 0
    assert not TrainConfig().keeps_restart_pool  # the default run keeps no pool
    with pytest.raises(ValueError, match="restart_fraction=0.5 needs the pool"):
        TrainConfig(restart_fraction=0.5, restart_pool=False)


@pytest.mark.parametrize("spread", [0.0, 0.5, 1.0])
def test_noise_spread_runs_the_envs_from_full_noise_down_to_a_nearly_clean_nominal(spread):
    n, draws = 8, 20_000
    hyper = TrainConfig(exploration_noise=0.2, exploration_noise_spread=spread).hyper(2)
    expected = 0.2 * (1.0 - spread * (np.arange(n) + 0.5) / n)
    np.testing.assert_allclose(np.asarray(loop.noise_scales(n, hyper)), expected, rtol=1e-6)
    # what the behaviour adds to a nominal inside the action box: each env at its own level
    keys = jax.random.split(jax.random.PRNGKey(0), draws)
    noisy = jax.vmap(lambda k: loop.noisy_nominal(jnp.zeros((n, 2)), hyper, k))(keys)
    np.testing.assert_allclose(np.asarray(noisy).std(axis=(0, 2)), expected, rtol=0.03)
    with pytest.raises(ValueError, match="exploration_noise_spread"):
        TrainConfig(exploration_noise_spread=1.5)


@pytest.mark.slow
def test_at_the_default_noise_the_safe_grab_nominal_never_grasps_and_spread_envs_do():
    """The measurement behind the lever (train/config.py): white noise of std 0.3 on the 7-D
    action keeps the nominal from ever grasping; with a spread of 1, the quiet envs finish."""
    from mjx_hj import envs

    env = envs.make("safe_grab")
    n = 8

    @jax.jit
    def held_and_done(hyper):
        state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), n))

        def step(state, key):
            action = loop.noisy_nominal(jax.vmap(env.nominal_action)(state), hyper, key)
            nxt = jax.vmap(env.step)(state, action)
            success = (nxt.done > 0.5) & (nxt.info["truncated"] < 0.5)
            return nxt, (state.data["latched"] >= 0, success)

        _, (held, success) = jax.lax.scan(step, state, jax.random.split(jax.random.PRNGKey(4), 110))
        return held.any(0), success.any(0)

    def run(spread):
        return map(np.asarray, held_and_done(TrainConfig(exploration_noise_spread=spread).hyper(env.action_size)))

    held, success = run(0.0)
    assert not held.any() and not success.any()
    held, success = run(1.0)
    assert success[-2:].all() and not held[:2].any()  # the quietest envs finish, the loudest never grasp
