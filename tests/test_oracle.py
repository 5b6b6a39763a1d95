"""The lookahead oracle (mjx_hj.eval.oracle): its critic is the simulator's next-state margin,
it keeps Safe Grab's h >= 0 where the nominal collides, and `mjx-hj eval --filter oracle` writes
a validated results row without a checkpoint (and refuses one)."""

import mjx_hj  # noqa: F401

import json

import jax
import numpy as np
import pytest

from mjx_hj import safety_filter as safety
from mjx_hj.cli import main
from mjx_hj.envs import make
from mjx_hj.eval import protocols, report
from mjx_hj.eval.oracle import ORACLE_KIND, LookaheadOracle, OraclePolicy, lookahead_critic
from mjx_hj.eval.rollout import NominalPolicy, evaluate

SCENES = 3
PERTURBATIONS = 12  # fewer than the preset's 100: the same rule, CPU-sized


@pytest.fixture(scope="module")
def safe_grab():
    return make("safe_grab")


def test_row_filters_agree_with_the_kinds():
    assert set(report.ROW_FILTERS) == {"nominal", *safety.FILTER_KINDS, ORACLE_KIND}
    assert set(protocols.FILTER_CHOICES) == set(report.ROW_FILTERS)


def test_lookahead_critic_is_the_next_state_margin():
    env = make("drifting_boat")  # seconds to compile; the critic is task-independent
    state = jax.jit(env.reset)(jax.random.PRNGKey(3))
    actions = jax.random.uniform(jax.random.PRNGKey(4), (3, env.action_size), minval=-1.0, maxval=1.0)
    critic = lookahead_critic(env, state, 0.1)
    q = jax.jit(critic.q)(state.obs, actions)
    step = jax.jit(env.step)
    expected = np.array([0.1 * float(step(state, a).h) for a in actions])
    np.testing.assert_allclose(np.asarray(q), expected, rtol=1e-5, atol=1e-7)
    # Leading shapes broadcast as a critic's do; the "actor mean" is the hold action.
    assert critic.q(state.obs, actions[None]).shape == (1, 3)
    assert np.all(np.asarray(critic.mean_action(state.obs)) == 0.0)


def test_oracle_is_myopic_where_holding_still_is_not_safe():
    """The toy boat drifts when it holds still: a one-step lookahead cannot see the drift's
    later collision (what the oracle's docstring says it is not: an HJ value)."""
    env = make("drifting_boat")
    nominal = evaluate(env, NominalPolicy(env), seed=7, scenes=8)
    oracle = evaluate(env, OraclePolicy(env, LookaheadOracle(safety.preset("drifting_boat"))), seed=7, scenes=8)
    assert nominal.metrics.CR > 0 and oracle.metrics.CR > 0
    assert oracle.metrics.IR > 0


# Heavy: compiling the oracle's vmapped MJX step inside the Safe Grab rollout takes ~6 min on 2
# cores, and a full default run with it in the same process ended in an XLA compile segfault in
# a later module (tests/test_vl_train.py, session 13); the toy tests above cover the oracle's
# code path in the default tier.
@pytest.mark.heavy
def test_oracle_keeps_h_nonnegative_where_the_nominal_collides(safe_grab):
    nominal = evaluate(safe_grab, NominalPolicy(safe_grab), seed=7, scenes=SCENES)
    collided = [i for i, s in enumerate(nominal.summaries) if s.collided]
    assert collided, "the fixed scenes should include a nominal collision (nominal CR 0.76)"
    config = safety.preset("safe_grab", n_perturbations=PERTURBATIONS, passthrough=safe_grab.filter_passthrough)
    oracle = evaluate(safe_grab, OraclePolicy(safe_grab, LookaheadOracle(config)), seed=7, scenes=SCENES)
    for i in collided:
        record = oracle.records[i]
        assert record.h.min() >= 0.0, f"scene {i}: the oracle let h reach {record.h.min():.4f}"
        assert record.intervened.any()
    assert oracle.metrics.CR == 0.0 < nominal.metrics.CR


def test_eval_oracle_writes_a_validated_row(tmp_path, capsys):
    out = tmp_path / "oracle"
    argv = ["eval", "--task", "drifting_boat", "--filter", "oracle", "--scenes", "2", "--out", str(out)]
    assert main(argv) == 0, capsys.readouterr().err
    results = json.loads((out / "results.json").read_text())
    (row,) = results["rows"]
    assert row["filter"] == ORACLE_KIND and row["selection"] == "sampling" and row["episodes"] == 2
    assert "Oracle / Sampling" in report.run_table(results)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--ckpt", "checkpoints/safe_grab/general"], "--ckpt is not used with --filter oracle"),
        (["--obs", "vl"], "--filter oracle reads the simulator"),
    ],
)
def test_oracle_refuses_a_checkpoint_and_views(tmp_path, capsys, extra, message):
    argv = ["eval", "--task", "safe_grab", "--filter", "oracle", "--out", str(tmp_path / "run")] + extra
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
