"""Fail safe, fail loud: non-finite critics and damaged filters (issue "Fail safe, fail loud").

A NaN critic must make the filter intervene (and be counted), never wave the nominal through;
a damaged or non-finite saved filter must be refused on load with a one-line error.
"""

import mjx_hj  # noqa: F401

import dataclasses
import json
import shutil
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from mjx_hj import safety_filter as F
from mjx_hj import trained as T

A = 3
EPS = 0.05
GRID = jnp.stack(jnp.meshgrid(*[jnp.linspace(-1, 1, 5)] * A, indexing="ij"), -1).reshape(-1, A)
CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


def fixed_mean(obs):
    return jnp.broadcast_to(jnp.array([0.9, -0.9, 0.9]), obs.shape[:-1] + (A,))


def nan_mean(obs):
    return jnp.full(obs.shape[:-1] + (A,), jnp.nan)


def grid_samples(obs, key, n):
    return jnp.broadcast_to(GRID[:n], (n,) + obs.shape[:-1] + (A,))


def nan_q(obs, a):
    return jnp.full(a.shape[:-1], jnp.nan)


NAN_CRITIC = F.FunctionCritic(nan_q, fixed_mean, grid_samples)
NAN_EVERYTHING = F.FunctionCritic(nan_q, nan_mean, grid_samples)
CONFIG = F.FilterConfig(epsilon=EPS, n_actor_samples=20, n_perturbations=20, perturbation_std=0.3)
filter_jit = jax.jit(F.filter_action, static_argnums=(4,))


def batch(n=16, seed=0):
    ko, ka, kk = jax.random.split(jax.random.PRNGKey(seed), 3)
    obs = jax.random.uniform(ko, (n, 6), minval=-1, maxval=1)
    a_nom = jax.random.uniform(ka, (n, A), minval=-1, maxval=1)
    return obs, a_nom, jax.random.split(kk, n)


@pytest.mark.parametrize("selection", F.SELECTIONS)
def test_a_nan_critic_intervenes_on_every_step_with_a_finite_flagged_action(selection):
    config = dataclasses.replace(CONFIG, selection=selection)
    obs, a_nom, keys = batch()
    out = jax.jit(F.general_filter(NAN_CRITIC, config).batch)(obs, a_nom, keys)
    assert bool(out.intervened.all())
    assert bool(out.nonfinite_q.all())
    assert bool(jnp.isfinite(out.action).all())
    assert bool((out.acting_filter == 0).all())
    # No candidate can qualify, so the actor mean runs (a fallback under sampling; the
    # intended action under direct selection).
    np.testing.assert_array_equal(out.action, fixed_mean(obs))
    assert bool(out.fallback.all()) == (selection == "sampling")


def test_finite_critics_are_never_flagged_non_finite_and_fallback_means_no_candidate_qualified():
    def ball_q(obs, a):  # safe ball of radius obs[3] around obs[:3]
        return obs[..., 3] ** 2 - jnp.sum((a - obs[..., :3]) ** 2, axis=-1)

    critic = F.FunctionCritic(ball_q, fixed_mean, grid_samples)
    obs, a_nom, keys = batch(32, seed=1)
    obs = obs.at[:, 3].set(jnp.abs(obs[:, 3]) * 0.6)
    out = jax.vmap(lambda o, a, k: F.filter_action(critic, o, a, k, CONFIG))(obs, a_nom, keys)
    assert not bool(out.nonfinite_q.any())
    assert 0 < int(out.intervened.sum()) < 32
    assert not bool((out.fallback & ~out.intervened).any())
    assert 0 < int(out.fallback.sum()) < int(out.intervened.sum())
    chose = out.intervened & ~out.fallback  # a qualifying candidate was found
    assert bool(jnp.all(ball_q(obs, out.action)[chose] > EPS))
    np.testing.assert_array_equal(out.action[out.fallback], fixed_mean(obs)[out.fallback])


@pytest.mark.parametrize("selection", F.SELECTIONS)
def test_a_non_finite_actor_mean_falls_back_to_the_hold_action(selection):
    """Zero motion, with the pass-through entry (the gripper) taken from a_nom."""
    config = dataclasses.replace(CONFIG, selection=selection, passthrough=(2,))
    obs, a_nom, keys = batch()
    out = jax.vmap(lambda o, a, k: F.filter_action(NAN_EVERYTHING, o, a, k, config))(obs, a_nom, keys)
    assert bool(out.intervened.all() and out.nonfinite_q.all() and out.fallback.all())
    expected = jnp.zeros_like(a_nom).at[:, 2].set(a_nom[:, 2])
    np.testing.assert_array_equal(out.action, expected)


def test_a_non_finite_nominal_action_is_never_executed():
    obs = jnp.zeros(6)
    a_nom = jnp.array([jnp.nan, 0.5, jnp.inf])
    safe_everywhere = F.FunctionCritic(lambda o, a: jnp.ones(a.shape[:-1]), fixed_mean, grid_samples)
    out = filter_jit(safe_everywhere, obs, a_nom, jax.random.PRNGKey(0), CONFIG)
    assert bool(out.intervened) and bool(jnp.isfinite(out.action).all())
    gated = filter_jit(safe_everywhere, obs, a_nom, jax.random.PRNGKey(0), CONFIG, 0.0)
    assert not bool(gated.intervened)
    np.testing.assert_array_equal(gated.action, [0.0, 0.5, 0.0])  # non-finite entries held at 0


def test_a_critic_nan_on_some_candidates_picks_the_closest_finite_qualifying_one():
    """Q is NaN (or +inf) near a_nom, finite and qualifying further out: the closest
    *finite* qualifying candidate wins, and the step is not a fallback."""
    a_nom = jnp.array([0.1, 0.1, 0.1])
    dist2 = lambda a: jnp.sum((a - a_nom) ** 2, -1)  # noqa: E731

    def q(obs, a):
        d = dist2(a)
        return jnp.where(d < 0.3, jnp.nan, jnp.where(d < 0.6, jnp.inf, 1.0))

    critic = F.FunctionCritic(q, fixed_mean, grid_samples)
    config = F.FilterConfig(epsilon=EPS, n_actor_samples=GRID.shape[0], n_perturbations=0)
    out = filter_jit(critic, jnp.zeros(6), a_nom, jax.random.PRNGKey(0), config)
    assert bool(out.intervened) and bool(out.nonfinite_q) and not bool(out.fallback)
    d = np.asarray(dist2(GRID))
    expected = np.asarray(GRID)[np.argmin(np.where(d >= 0.6, d, np.inf))]
    np.testing.assert_array_equal(out.action, expected)


def test_non_finite_candidate_actions_never_qualify():
    """An actor whose samples are NaN except one: only the finite one can be chosen."""
    good = jnp.array([-0.5, 0.5, -0.5])

    def samples(obs, key, n):
        return jnp.full((n,) + obs.shape[:-1] + (A,), jnp.nan).at[n - 1].set(good)

    critic = F.FunctionCritic(lambda o, a: jnp.ones(a.shape[:-1]), fixed_mean, samples)
    config = F.FilterConfig(epsilon=EPS, n_actor_samples=8, n_perturbations=0)
    out = filter_jit(critic, jnp.zeros(6), jnp.array([jnp.nan, 0.0, 0.0]), jax.random.PRNGKey(0), config)
    assert bool(out.intervened) and not bool(out.fallback)
    np.testing.assert_array_equal(out.action, good)


def _single(k, value, mean):
    """Single filter k: Q = value on its own view (one_hot(k) in the code), +10 otherwise."""

    def q(obs, a):
        own = jnp.all(obs[..., -3:] == jax.nn.one_hot(k, 3), axis=-1)
        return jnp.where(own, value, 10.0) + 0.0 * a[..., 0]

    return F.FunctionCritic(q, lambda o: jnp.broadcast_to(jnp.asarray(mean), o.shape[:-1] + (2,)), None)


def test_composition_a_nan_single_filter_triggers_and_acts():
    direct = F.FilterConfig(epsilon=EPS, selection="direct")
    critics = [_single(0, -0.5, [0.1, 0.1]), _single(1, jnp.nan, [0.2, 0.2]), _single(2, -2.0, [0.3, 0.3])]
    a_nom = jnp.array([-1.0, 1.0])
    obs = jnp.array([0.5, 0.5, 1.0, 1.0, 0.0])  # filters 0 and 1 active
    run = jax.jit(lambda o, cs: F.single_filters(cs, direct)(o, a_nom, jax.random.PRNGKey(0)), static_argnums=1)
    out = run(obs, tuple(critics))
    # Nothing is known where Q is NaN: that filter ranks lowest and acts.
    assert bool(out.intervened) and bool(out.nonfinite_q) and int(out.acting_filter) == 1
    np.testing.assert_allclose(out.action, [0.2, 0.2])
    assert np.isnan(float(out.q_nominal))
    # A NaN filter alone (the others judge a_nom safe) still triggers.
    critics[0] = _single(0, 0.5, [0.1, 0.1])
    out = run(obs, tuple(critics))
    assert bool(out.intervened) and int(out.acting_filter) == 1
    # A NaN on an inactive filter is not consulted: a_nom passes, unflagged.
    out = run(jnp.array([0.5, 0.5, 1.0, 0.0, 0.0]), tuple(critics))
    assert not bool(out.intervened) and not bool(out.nonfinite_q)
    np.testing.assert_array_equal(out.action, a_nom)
    # All critics NaN, actor means NaN too: the hold action, flagged as a fallback.
    nan_all = tuple(_single(k, jnp.nan, [jnp.nan, jnp.nan]) for k in range(3))
    out = run(obs, nan_all)
    assert bool(out.intervened and out.nonfinite_q and out.fallback)
    np.testing.assert_array_equal(out.action, [0.0, 0.0])


def test_eval_on_the_toy_env_counts_every_nan_step_as_an_intervention():
    from mjx_hj.envs import make
    from mjx_hj.eval import FilteredPolicy, evaluate
    from mjx_hj.eval.metrics import warnings_for

    env = make("toy", episode_length=12)
    critic = F.FunctionCritic(nan_q, lambda o: jnp.zeros(o.shape[:-1] + (2,)), lambda o, k, n: jnp.zeros((n,) + o.shape[:-1] + (2,)))
    config = F.preset("toy", n_actor_samples=4, n_perturbations=4)
    result = evaluate(env, FilteredPolicy(env, F.general_filter(critic, config)), scenes=3)
    valid_steps = int(np.asarray(result.trajectory.valid).sum())
    assert valid_steps > 0
    assert result.metrics.nonfinite_q_steps == valid_steps
    assert result.metrics.fallback_steps == valid_steps  # nothing can qualify
    assert result.metrics.IR == 1.0
    assert np.isfinite(np.asarray(result.trajectory.h)).all()
    (warning,) = warnings_for({"filter": "general", "selection": "sampling", **result.metrics.as_dict()})
    assert f"not finite on {valid_steps} step(s)" in warning


# --------------------------------------------------------------------------------------
# Saved filters: integrity on load


def toy_spec(**changes):
    fields = dict(obs_size=5, action_size=2, hidden_size=16, depth=1, task="toy", obs_mode="toy",
                  kind="general", n_filters=1, vocabulary=("rock 0", "rock 1"))
    return T.FilterSpec(**{**fields, **changes})


def toy_filter(spec=None, fill=None):
    spec = spec or toy_spec()
    actor, critic = T.init_params(spec, jax.random.PRNGKey(0))
    if fill is not None:
        critic = jax.tree.map(lambda x: jnp.full_like(x, fill), critic)
    return T.TrainedFilter(actor, critic, spec)


def test_save_records_the_hash_and_load_verifies_it_without_warning(tmp_path):
    toy_filter().save(tmp_path / "f")
    recorded = json.loads((tmp_path / "f" / "spec.json").read_text())["params_sha256"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", T.UnverifiedFilterWarning)
        loaded = T.load(tmp_path / "f")
    assert loaded.spec.params_sha256 == recorded
    assert loaded.spec == toy_spec()  # the hash is not part of the static spec
    assert T.params_sha256({"a": jnp.zeros(3)}) != T.params_sha256({"a": jnp.zeros(3, jnp.float16)})
    assert T.params_sha256({"a": jnp.zeros(3)}) != T.params_sha256({"b": jnp.zeros(3)})
    assert T.params_sha256({"a": jnp.zeros(3)}) != T.params_sha256({"a": jnp.zeros((3, 1))})


def test_params_changed_behind_the_specs_back_are_refused(tmp_path):
    """Valid orbax files whose values differ from the recorded ones (what flipped bytes that
    still decode give): the hash check is what catches them."""
    path = tmp_path / "f"
    original = toy_filter()
    original.save(path)
    other = toy_filter(fill=0.5)
    params = {"actor": other.actor_params, "critic": other.critic_params}
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(path / "params", params, force=True)
        checkpointer.wait_until_finished()
    with pytest.raises(ValueError, match="params do not match their recorded hash: the file is damaged") as err:
        T.load(path)
    assert "\n" not in str(err.value)


def test_a_byte_flipped_copy_of_a_shipped_filter_is_refused_in_one_line(tmp_path):
    copy = tmp_path / "safe_grab"
    shutil.copytree(CHECKPOINTS / "safe_grab" / "general", copy)
    largest = max((p for p in (copy / "params").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(largest.read_bytes())
    rng = np.random.default_rng(0)
    for i in rng.choice(len(data), 5000, replace=False):
        data[i] ^= 0xFF
    largest.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="recorded hash: the file is damaged|params are corrupt") as err:
        T.load(copy)
    message = str(err.value)
    assert "\n" not in message and "TensorStore details" not in message, message
    assert len(message) < 400, message


def test_a_non_finite_filter_with_a_consistent_hash_is_refused(tmp_path):
    toy_filter(fill=np.nan).save(tmp_path / "nan")
    with pytest.raises(ValueError, match=r"params are not all finite \(\['critic'\]") as err:
        T.load(tmp_path / "nan")
    assert "\n" not in str(err.value)


def test_a_filter_without_a_hash_loads_with_an_unverified_warning(tmp_path):
    path = tmp_path / "old"
    toy_filter().save(path)
    spec = json.loads((path / "spec.json").read_text())
    del spec["params_sha256"]
    (path / "spec.json").write_text(json.dumps(spec))
    with pytest.warns(T.UnverifiedFilterWarning, match="unverified"):
        loaded = T.load(path)
    assert loaded.spec.params_sha256 is None


def test_a_file_given_as_the_filter_directory_is_a_clear_error(tmp_path):
    file = tmp_path / "filter.ckpt"
    file.write_text("not a directory")
    with pytest.raises(NotADirectoryError, match=f"{file} is a file, not a trained filter"):
        T.load(file)


@pytest.mark.parametrize(
    "edit,why",
    [
        (lambda text: text[: len(text) // 2], "Expecting|Unterminated"),  # truncated JSON
        (lambda text: json.dumps({**json.loads(text), "obs_size": "5"}), "obs_size='5' must be an integer"),
        (lambda text: json.dumps({**json.loads(text), "vocabulary": "rock"}), "vocabulary='rock' must be a list"),
        (lambda text: json.dumps({**json.loads(text), "depth": 1.5}), "depth=1.5 must be an integer"),
        (lambda text: json.dumps({**json.loads(text), "params_sha256": 7}), "params_sha256=7 must be 64"),
        (lambda text: json.dumps({**json.loads(text), "passthrough_dims": [-1]}), "passthrough_dims entry=-1"),
        (lambda text: json.dumps([json.loads(text)]), "JSON object, got list"),
        (lambda text: b"\xff\xfe".decode("latin-1"), "spec.json is corrupt"),
    ],
)
def test_a_corrupt_spec_json_is_a_clear_error(tmp_path, edit, why):
    path = tmp_path / "f"
    toy_filter().save(path)
    spec_file = path / "spec.json"
    spec_file.write_text(edit(spec_file.read_text()))
    with pytest.raises(ValueError, match="spec.json is corrupt") as err:
        T.load(path)
    assert "\n" not in str(err.value)
    import re

    assert re.search(why, str(err.value)), str(err.value)


# --------------------------------------------------------------------------------------
# Filter config and presets


def test_filter_config_numbers_are_validated():
    for bad, match in [
        (dict(epsilon=float("nan")), "epsilon=nan must be a finite number"),
        (dict(epsilon=float("inf")), "epsilon=inf must be a finite number"),
        (dict(epsilon=-1.0), "epsilon must be > 0"),
        (dict(perturbation_std=float("nan")), "perturbation_std=nan must be a finite number"),
        (dict(perturbation_std=-0.1), r"perturbation_std=-0.1 is outside the accepted range \[0, inf\)"),
        (dict(n_actor_samples=-1), r"n_actor_samples=-1 is outside the accepted range \[0, inf\)"),
        (dict(n_perturbations=2.5), "n_perturbations=2.5 must be an integer"),
    ]:
        with pytest.raises(ValueError, match=match):
            F.FilterConfig(**bad)


def test_preset_accepts_registry_aliases():
    from mjx_hj.envs import ALIASES

    assert "toy" not in F.PRESETS  # one entry per canonical name
    assert F.preset("toy") == F.preset("drifting_boat") == F.PRESETS[ALIASES["toy"]]
    with pytest.raises(ValueError, match="no filter preset for task 'boat'"):
        F.preset("boat")
