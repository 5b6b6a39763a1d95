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
