"""Sweeps evaluate each variant with the filter it would deploy (pass-through respected) and
flag rows whose numbers are not finite. No training: filters with fresh random parameters."""

import mjx_hj  # noqa: F401

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj import safety_filter as safety
from mjx_hj.envs import make
from mjx_hj.eval.rollout import FilteredPolicy, evaluate, scene_keys
from mjx_hj.train import sweep
from mjx_hj.trained import FilterSpec, TrainedFilter, init_params

STEPS = 4
SCENES = 2


def random_filter(env, task, obs_mode, critic_shift=0.0, seed=0):
    """A real TrainedFilter with fresh parameters; ``critic_shift`` is added to Q (its output bias)."""
    spec = FilterSpec(
        obs_size=env.observation_size, action_size=env.action_size, hidden_size=16, depth=1, task=task,
        obs_mode=obs_mode, kind="general", n_filters=1, vocabulary=tuple(f"c{i}" for i in range(env.constraint_size)),
        passthrough_dims=env.filter_passthrough,
    )
    actor, critic = init_params(spec, jax.random.PRNGKey(seed))
    critic = jax.tree_util.tree_map_with_path(
        lambda path, x: x + critic_shift if jax.tree_util.keystr(path).endswith("['out']['bias']") else x, critic
    )
    return TrainedFilter(actor, critic, spec)


@pytest.fixture(scope="module")
def safe_grab():
    env = make("safe_grab", episode_length=STEPS)
    # Q is 10 below any epsilon: the filter overrides a_nom at every step it may act.
    return env, random_filter(env, "safe_grab", "gt", critic_shift=-10.0)


@pytest.mark.slow  # two MJX compiles of Safe Grab: about 2-4 min on a busy 2-core CPU
def test_safe_grab_sweep_member_never_drives_the_gripper(safe_grab):
    env, trained = safe_grab
    # The sweep's own evaluation (evaluate_variant's), kept with its states so that one rollout
    # compile serves both halves.
    evaluation = sweep.variant_evaluation(env, trained, seed=7, episodes=SCENES, keep_states=True)
    columns = sweep.evaluation_columns(evaluation, "filtered")
    assert columns["intervention_rate"] == 1.0  # the filter acted at every step...
    policy, traj = evaluation.policy, evaluation.result.trajectory  # ... with the policy it ran
    keys = scene_keys(7, SCENES)
    first = jax.vmap(env.reset)(keys)
    before = jax.tree_util.tree_map(lambda s0, s: jnp.concatenate([s0[:, None], s[:, :-1]], axis=1), first, traj.states)

    def step_actions(state):
        out = policy(state, jax.random.PRNGKey(0))  # direct switching draws no noise
        return out.action, out.intervened, env.nominal_action(state), trained.mean_action(state.obs)

    executed, intervened, a_nom, actor = jax.jit(jax.vmap(jax.vmap(step_actions)))(before)
    executed, a_nom, actor = np.asarray(executed), np.asarray(a_nom), np.asarray(actor)
    assert np.asarray(intervened).all() and np.asarray(traj.intervened).all()
    np.testing.assert_array_equal(executed[..., 6], a_nom[..., 6])  # the gripper is always the nominal's
    np.testing.assert_allclose(executed[..., :6], actor[..., :6], atol=1e-5)  # the arm is the actor's
    # The actor's own gripper command differs: the sweep's former copy of direct switching
    # (actor mean for the whole action) executed it.
    assert not np.allclose(actor[..., 6], a_nom[..., 6])


def test_toy_variant_evaluation_is_the_deployed_filters_evaluation():
    env = make("toy")
    trained = random_filter(env, "toy", "toy", seed=3)
    columns = sweep.evaluate_variant(env, trained, seed=7, episodes=8)
    deployed = safety.from_trained(trained, safety.preset("toy", selection="direct"))
    direct = evaluate(env, FilteredPolicy(env, deployed), seed=7, scenes=8)
    assert columns["intervention_rate"] == direct.metrics.IR
    assert 0.0 < columns["intervention_rate"] < 1.0  # random critic: some steps pass, some not
    assert columns["filtered_task_score"] is None  # the toy env scores no task
    min_h = np.minimum(np.asarray(direct.trajectory.initial_h), [s.min_h for s in direct.summaries])
    assert columns["filtered_failure_rate"] == np.mean(min_h < 0)


def test_nonfinite_rows_are_flagged_and_written_as_valid_json(tmp_path, capsys):
    good = sweep.flag_nonfinite({"variant": 0, "label": "seed=1", "critic_loss": 0.5, "intervention_rate": 0.1})
    bad = sweep.flag_nonfinite(
        {"variant": 1, "label": "seed=2", "critic_loss": float("nan"), "intervention_rate": float("inf")}
    )
    assert good["nonfinite"] is False and bad["nonfinite"] is True
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["warning: sweep variant 1 (seed=2): not finite: critic_loss, intervention_rate"]
    counted = sweep.flag_nonfinite({"variant": 2, "label": "x", "critic_loss": 0.1, "nonfinite_q_steps": 3})
    assert counted["nonfinite"] is True
    sweep.write_table([good, bad], tmp_path, {"variants": 2, "train_wall_s": 1.0, "eval_seed": 7, "eval_episodes": 2})
    rows = json.loads((tmp_path / "sweep.json").read_text())["rows"]
    assert rows[1]["critic_loss"] is None and rows[1]["nonfinite"] is True
    assert "| nonfinite |" in (tmp_path / "sweep.md").read_text()
