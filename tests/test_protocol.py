"""The env protocol of ``mjx_hj.envs.base``: one registry lookup, declared members, wrappers.

- ``default_config(name)`` is the config ``make(name)`` builds from (Stack Blocks-4 had the
  3-block config before the registry kept one lookup);
- every registered env (and the probe) is a ConstrainedEnv whose declared members agree with
  each other and with what ``reset`` / ``reset_with_constraint`` / ``nominal_action`` return
  (shapes by ``jax.eval_shape``, cheap; the code's values in ``obs`` by a jitted reset, slow
  for the MJX tasks);
- a Wrapper forwards what it does not override, and nothing undeclared;
- WithConstraint resets with its code, also through ``reset_where_done``.
"""

import mjx_hj  # noqa: F401  (sets XLA_FLAGS before jax)

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_hj import envs, hj
from mjx_hj.envs.base import ConstrainedEnv, Env, State, Wrapper, reset_where_done
from mjx_hj.envs.probe import ProbeConfig, TouchProbe
from mjx_hj.envs.toy import DriftingBoat
from mjx_hj.envs.wrappers import WithConstraint
from mjx_hj.train import loop

NAMES = (*envs.TASKS, *envs.ALIASES)
PROBE = "safe_grab+probe"  # TouchProbe(make("safe_grab"), "obstacle")
PANDA = set(envs.TASK_NAMES) | {PROBE}


def build(name: str) -> ConstrainedEnv:
    if name == PROBE:
        return TouchProbe(envs.make("safe_grab"), "obstacle")
    return envs.make(name)


# ---- the registry ----------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_default_config_is_the_config_make_builds_from(name):
    assert envs.default_config(name) == envs.make(name).config


def test_stack_blocks_4_has_four_blocks_and_280_steps():
    for config in (envs.default_config("stack_blocks_4"), envs.make("stack_blocks_4").config):
        assert len(config.colors) == 4 and config.episode_length == 280
    env = envs.make("stack_blocks_4", episode_length=300)  # overrides apply to the 4-block config
    assert env.constraint_size == 4 and env.episode_length == 300


def test_unknown_names_list_the_registered_ones():
    with pytest.raises(ValueError, match=r"unknown task 'nope'; accepted tasks: \[.*'stack_blocks_4'.*'toy'\]"):
        envs.default_config("nope")
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        envs.make("nope")


# ---- every registered env declares the protocol ---------------------------------------------

@pytest.fixture(scope="module", params=(*envs.TASKS, PROBE))
def env(request):
    return request.param, build(request.param)


def test_every_registered_env_is_a_constrained_env_with_consistent_members(env):
    name, env = env
    assert isinstance(env, ConstrainedEnv)
    assert len(env.vocabulary) == env.constraint_size > 0
    assert all(isinstance(word, str) for word in env.vocabulary)
    assert env.episode_length == env.config.episode_length > 0
    assert dataclasses.is_dataclass(env.config) and hash(env.config) == hash(dataclasses.replace(env.config))
    assert all(0 <= i < env.action_size for i in env.filter_passthrough)
    assert env.hj_objective in hj.OBJECTIVES
    assert isinstance(env.name, str) and env.name
    assert isinstance(env.physics_substeps, int) and env.physics_substeps >= 1
    if name in PANDA:
        assert isinstance(env.mj_model, mujoco.MjModel) and env.physics_substeps == 5
    else:
        assert env.mj_model is None and env.physics_substeps == 1

    # Shapes by tracing only (step's are checked by the rollouts of test_envs / test_stack_blocks).
    state = jax.eval_shape(env.reset_with_constraint, jax.random.PRNGKey(0), jnp.zeros(env.constraint_size))
    assert state.obs.shape == (env.observation_size,)
    assert jax.eval_shape(env.nominal_action, state).shape == (env.action_size,)


def _reset_codes(env: ConstrainedEnv):
    """obs of ``reset_with_constraint`` under each one-hot code, and of ``reset``, one compile."""
    codes = jnp.eye(env.constraint_size)
    keys = jax.random.split(jax.random.PRNGKey(1), env.constraint_size)
    return codes, jax.vmap(env.reset_with_constraint)(keys, codes).obs, jax.vmap(env.reset)(keys).obs


@pytest.mark.parametrize("name", ["drifting_boat"] + [
    pytest.param(n, marks=pytest.mark.slow) for n in (*envs.TASK_NAMES, PROBE)
])
def test_reset_with_constraint_puts_the_code_at_the_end_of_obs(name):
    env = build(name)
    codes, constrained, drawn = (np.asarray(x) for x in jax.jit(lambda: _reset_codes(env))())
    np.testing.assert_array_equal(constrained[:, -env.constraint_size:], codes)
    tail = drawn[:, -env.constraint_size:]  # reset draws its own code: a multi-hot
    assert set(np.unique(tail)) <= {0.0, 1.0} and (tail.sum(-1) >= 1).all()


# ---- Wrapper ----------------------------------------------------------------------------------

class TunedBoat(DriftingBoat):
    """The toy env with every defaulted member set to something else (to see it forwarded)."""

    filter_passthrough = (1,)
    hj_objective = "reach"
    physics_substeps = 3


class ZeroNominal(Wrapper):
    """Overrides only the nominal and the name; everything else must be the wrapped env's."""

    def nominal_action(self, state: State) -> jax.Array:
        return jnp.zeros(self.action_size)

    @property
    def name(self) -> str:
        return "ZeroNominal"


def test_a_wrapper_forwards_what_it_does_not_override():
    inner = TunedBoat()
    env = ZeroNominal(inner)
    assert isinstance(env, ConstrainedEnv) and env.unwrapped is inner
    assert ZeroNominal(env).unwrapped is inner
    for member in ("observation_size", "action_size", "constraint_size", "vocabulary", "config",
                   "episode_length", "filter_passthrough", "hj_objective", "mj_model", "physics_substeps"):
        assert getattr(env, member) == getattr(inner, member), member
    assert (env.filter_passthrough, env.hj_objective, env.physics_substeps) == ((1,), "reach", 3)
    assert env.name == "ZeroNominal" != inner.name

    @jax.jit
    def both(key, code, action):
        """(wrapper, inner) results of every function, one compile."""
        def run(e):
            state = e.reset(key)
            return (state.obs, e.reset_with_constraint(key, code).obs, e.step(state, action).obs,
                    e.nominal_action(state))
        return run(env), run(inner)

    wrapped, plain = both(jax.random.PRNGKey(2), jnp.array([0.0, 1.0]), jnp.array([0.3, -0.7]))
    for a, b in zip(wrapped[:3], plain[:3]):  # reset, reset_with_constraint, step: the inner env's
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(wrapped[3], jnp.zeros(2))
    assert np.abs(np.asarray(plain[3])).sum() > 0  # the overridden nominal is what changed


def test_a_wrapper_forwards_nothing_undeclared_and_wraps_only_constrained_envs():
    env = ZeroNominal(DriftingBoat())
    assert hasattr(env.env, "true_safe")
    with pytest.raises(AttributeError):
        env.true_safe  # noqa: B018  (not part of the protocol: no __getattr__ forwarding)

    class Unconstrained(Env):
        config = None
        reset = step = nominal_action = lambda *a: None  # noqa: E731
        observation_size = action_size = 1

    with pytest.raises(TypeError, match="wraps a ConstrainedEnv, got Unconstrained"):
        ZeroNominal(Unconstrained())
    with pytest.raises(ValueError, match="not a ConstrainedEnv"):
        loop.constraint_size(Unconstrained())


def test_touch_probe_overrides_config_length_and_name_and_forwards_the_rest():
    base = envs.make("safe_grab")
    probe = TouchProbe(base, "benign", ProbeConfig(episode_length=33))
    assert isinstance(probe, Wrapper) and not hasattr(TouchProbe, "__getattr__")
    assert probe.config == ProbeConfig(episode_length=33) and probe.episode_length == 33
    assert probe.name == "SafeGrabProbe[benign]"
    assert probe.mj_model is base.mj_model and probe.filter_passthrough == base.filter_passthrough == (6,)
    assert (probe.vocabulary, probe.observation_size) == (base.vocabulary, base.observation_size)
    assert probe == TouchProbe(base, "benign", ProbeConfig(episode_length=33))  # shares compiled rollouts
    assert probe != TouchProbe(base, "obstacle", ProbeConfig(episode_length=33))


# ---- WithConstraint -----------------------------------------------------------------------------

def test_with_constraint_resets_with_its_code_also_under_auto_reset():
    inner, code = DriftingBoat(), jnp.array([0.0, 1.0])
    env = WithConstraint(inner, code)
    assert loop.WithConstraint is WithConstraint and env.unwrapped is inner
    keys = jax.random.split(jax.random.PRNGKey(3), 16)
    done = (jnp.arange(16) % 2).astype(jnp.float32)

    @jax.jit
    def run():
        drawn = jax.vmap(inner.reset)(keys).obs
        fixed = jax.vmap(env.reset)(keys).obs
        # Auto-reset: episodes of another constraint, half of them done, restart with the code.
        other = jax.vmap(inner.reset_with_constraint)(keys, jnp.broadcast_to(jnp.array([1.0, 0.0]), (16, 2)))
        after = reset_where_done(env, other.replace(done=done), jax.random.split(keys[0], 16))
        return drawn, fixed, other.obs, after.obs

    drawn, fixed, other, after = (np.asarray(x) for x in run())
    assert not (drawn[:, -2:] == code).all(axis=-1).all()  # a plain reset draws other codes ...
    np.testing.assert_array_equal(fixed[:, -2:], np.broadcast_to(code, (16, 2)))  # ... this one not
    restarted = np.asarray(done) == 1
    np.testing.assert_array_equal(after[restarted, -2:], np.broadcast_to(code, (8, 2)))
    np.testing.assert_array_equal(after[~restarted], other[~restarted])  # the others go on


def test_learner_reads_the_declared_members():
    env = TunedBoat()
    assert env.vocabulary == ("constraint_0", "constraint_1")
    spec = loop.filter_spec(env, loop.TrainConfig(task="toy", obs_mode="toy"), 1)
    assert (spec.vocabulary, spec.passthrough_dims, spec.objective) == (env.vocabulary, (1,), "reach")
    # Envs of one class and config share compiled programs; a wrapper is its own key.
    assert loop._env_key(DriftingBoat()) == loop._env_key(DriftingBoat()) != loop._env_key(TunedBoat())
    wrapped = WithConstraint(env, jnp.array([1.0, 0.0]))
    assert loop._env_key(wrapped) is wrapped
