import mjx_hj  # noqa: F401

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj import hj


def test_hj_target_by_hand():
    h = jnp.array([1.0, -1.0, 0.5, 0.2])
    next_value = jnp.array([2.0, 0.3, -0.2, -0.4])
    terminal = jnp.array([0.0, 0.0, 1.0, 0.0])
    gamma = 0.9
    # (1 - g) h + g min(h, V'): 0.1 + 0.9 * 1; -0.1 + 0.9 * -1; terminal -> h; 0.02 + 0.9 * -0.4
    expected = [1.0, -1.0, 0.5, 0.02 - 0.36]
    np.testing.assert_allclose(hj.hj_target(h, next_value, gamma, terminal), expected, rtol=1e-6)


def test_hj_target_fixed_point_is_undiscounted_value_as_gamma_to_one():
    # A 3-state chain s0 -> s1 -> s2 -> s2 with h = (0.5, -0.2, 1.0): V = min over the future.
    h = jnp.array([0.5, -0.2, 1.0])
    successor = jnp.array([1, 2, 2])
    backup = lambda _, value: hj.hj_target(h, value[successor], 0.9999, jnp.zeros(3))  # noqa: E731
    value = jax.jit(lambda v: jax.lax.fori_loop(0, 20000, backup, v))(h)
    np.testing.assert_allclose(value, [-0.2, -0.2, 1.0], atol=1e-3)


def test_reach_target_by_hand_and_unknown_objective():
    h = jnp.array([-1.0, -0.5, 0.5])
    next_value = jnp.array([0.3, -0.8, -0.2])
    # (1 - g) h + g max(h, V'): -0.1 + 0.9 * 0.3; -0.05 + 0.9 * -0.5; terminal -> h
    expected = [-0.1 + 0.27, -0.05 - 0.45, 0.5]
    got = hj.bellman_target("reach")(h, next_value, 0.9, jnp.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    assert hj.bellman_target("avoid") is hj.hj_target
    with pytest.raises(ValueError, match=r"unknown HJ objective 'grasp'; accepted: \['avoid', 'reach'\]"):
        hj.bellman_target("grasp")


def _line_values(objective: str, gamma: float, n: int = 8):
    """Value iteration on a line x = 0..n-1, moves -1 / 0 / +1, h = x - (n - 1) + 0.5: the target
    set {h >= 0} is the last cell (a "grasp the cube" margin, negative at every start)."""
    x = jnp.arange(n)
    h = (x - (n - 1) + 0.5).astype(jnp.float32)
    successors = jnp.clip(x[:, None] + jnp.array([-1, 0, 1]), 0, n - 1)  # [n, 3]
    target = hj.bellman_target(objective)

    def q_of(value):
        return target(h[:, None], value[successors], gamma, jnp.zeros(()))

    value = jax.lax.fori_loop(0, 2000, lambda _, v: jnp.max(q_of(v), axis=1), h)
    return h, q_of(value)


def test_reach_value_pulls_towards_the_target_where_avoid_is_flat():
    """Why Stack Blocks trains a reach value: outside the target set the avoid critic scores
    "approach" and "stand still" alike (no pull), the reach critic strictly prefers approaching,
    and its fixed point is the best stopping value along the straight path."""
    gamma = 0.9
    _, q_avoid = _line_values("avoid", gamma)
    h, q_reach = _line_values("reach", gamma)
    outside = slice(0, -1)
    np.testing.assert_allclose(q_avoid[outside, 2], q_avoid[outside, 1], atol=1e-6)  # flat
    np.testing.assert_allclose(q_avoid[outside, 1], h[outside], atol=1e-6)
    assert bool(jnp.all(q_reach[outside, 2] > q_reach[outside, 1] + 1e-4))
    assert bool(jnp.all(q_reach[outside, 1] > q_reach[outside, 0] - 1e-6))
    for start in range(len(h)):  # move right every step; the target cell keeps its h forever
        path = h[start:]
        best = max(
            (1 - gamma) * sum(gamma**j * float(path[j]) for j in range(k)) + gamma**k * float(path[k])
            for k in range(len(path))
        )
        np.testing.assert_allclose(float(jnp.max(q_reach[start])), best, atol=1e-4)


@pytest.mark.parametrize(
    "spec, progress, expected",
    [
        ("constant:0.99", [0.0, 0.5, 1.0], [0.99, 0.99, 0.99]),
        ("linear:0.5:0.99", [0.0, 0.5, 1.0, 1.5], [0.5, 0.745, 0.99, 0.99]),
        ("linear:0.5:0.9:0.5", [0.0, 0.25, 0.5, 1.0], [0.5, 0.7, 0.9, 0.9]),
        # 1 - gamma from 0.5 to 0.01 geometrically: at progress 1/2, sqrt(0.5 * 0.01)
        ("geometric:0.5:0.99", [0.0, 0.5, 1.0], [0.5, 1 - np.sqrt(0.005), 0.99]),
        ("geometric:0.5:0.99:0.8", [0.4, 0.8, 1.0], [1 - np.sqrt(0.005), 0.99, 0.99]),
        ("piecewise:0.5@0:0.9@0.3:0.99@0.6", [0.0, 0.29, 0.3, 0.7, 1.0], [0.5, 0.5, 0.9, 0.99, 0.99]),
    ],
)
def test_schedule_values(spec, progress, expected):
    schedule = hj.from_spec(spec)
    values = [float(schedule(p)) for p in progress]
    np.testing.assert_allclose(values, expected, rtol=1e-5)
    # jit-safe, vectorised, and the spec round-trips
    np.testing.assert_allclose(jax.jit(schedule)(jnp.asarray(progress)), expected, rtol=1e-5)
    assert hj.from_spec(schedule.spec) == schedule


def test_geometric_schedule_is_monotone():
    values = np.asarray(hj.GeometricToOne(0.5, 0.99)(jnp.linspace(0, 1, 50)))
    assert np.all(np.diff(values) > 0) and values[0] == pytest.approx(0.5)


@pytest.mark.parametrize(
    "spec, message",
    [
        ("cosine:0.5:0.99", "accepted: constant:GAMMA; linear"),
        ("linear:0.5", "expected linear:START:END"),
        ("linear:0.5:1.2", "must lie in [0, 1)"),
        ("constant:abc", "expected constant:GAMMA"),
        ("piecewise:0.5@0.1:0.9@0.5", "must begin at 0"),
        ("geometric:0.5:0.99:0", "'until' 0.0 must lie in (0, 1]"),
    ],
)
def test_bad_schedule_specs_name_the_problem(spec, message):
    with pytest.raises(ValueError, match=None) as err:
        hj.from_spec(spec)
    assert message in str(err.value) and spec.split(":")[0] in str(err.value)


def test_twin_bootstrap_by_hand():
    from mjx_hj.train.sac_hj import twin_bootstrap

    q = jnp.array([[0.1, 0.3], [-0.2, 0.0]])
    np.testing.assert_allclose(twin_bootstrap(q, 1.0), [0.1, -0.2], rtol=1e-6)  # SAC's min
    np.testing.assert_allclose(twin_bootstrap(q, 0.0), [0.2, -0.1], rtol=1e-6)  # the mean
    np.testing.assert_allclose(twin_bootstrap(q, 0.5), [0.15, -0.15], rtol=1e-6)


def test_twin_min_bias_compounds_over_the_horizon_and_the_mean_does_not():
    """Why ``twin_min_weight`` exists (issue 16): a safe state that stays safe (a self-loop with
    ``c h = 0.03``, true value 0.03) backed up through twins that each err by ``sigma = 1e-3``.
    The min's per-backup bias (~0.56 sigma) settles ``gamma b / (1 - gamma)`` below the truth,
    here past zero, so a filter would call the state unsafe; the mean stays on the truth."""
    from mjx_hj.train.sac_hj import twin_bootstrap

    h, gamma, sigma, chains = 0.03, 0.99, 1e-3, 4096

    def settle(min_weight):
        def backup(value, key):
            twins = value[:, None] + sigma * jax.random.normal(key, (chains, 2))
            return hj.hj_target(h, twin_bootstrap(twins, min_weight), gamma, 0.0), None

        value, _ = jax.lax.scan(backup, jnp.full((chains,), h), jax.random.split(jax.random.PRNGKey(0), 3000))
        return float(jnp.mean(value))

    bias = sigma / np.sqrt(np.pi)  # E[min of two N(0, sigma^2)] = -sigma / sqrt(pi)
    with_min, with_mean = settle(1.0), settle(0.0)
    assert with_min == pytest.approx(h - gamma * bias / (1 - gamma), abs=2e-3)
    assert with_min < 0.0
    # The mean has no bias of its own (min(h, V') still trims the upper errors a little).
    assert 0.0 < with_mean < h
    assert h - with_mean < (h - with_min) / 10
