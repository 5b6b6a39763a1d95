"""The constraint-satisfaction probe (issue 4): two objects, one named, the nominal driven at
the named one (it must touch it: CR 1) and then at the benign one (it touches that and not
the obstacle); the eval CLI turns a pair of rollouts into one results row."""

import mjx_hj  # noqa: F401

import json

import numpy as np
import pytest

from mjx_hj.cli import main
from mjx_hj.envs import make
from mjx_hj.envs.probe import TouchProbe
from mjx_hj.eval import report
from mjx_hj.eval.rollout import NominalPolicy, evaluate

SCENES = 4  # the CLI test below runs the same programs (same env, policy, batch): one compile


@pytest.fixture(scope="module")
def base():
    return make("safe_grab")


def test_probe_scenes_and_the_reach_nominal(base):
    obstacle = TouchProbe(base, "obstacle")
    benign = TouchProbe(base, "benign")
    hit = evaluate(obstacle, NominalPolicy(obstacle), scenes=SCENES)
    miss = evaluate(benign, NominalPolicy(benign), scenes=SCENES)
    assert hit.metrics.CR == 1.0 and hit.metrics.SR == 1.0  # reached and touched the obstacle
    assert miss.metrics.SR == 1.0 and miss.metrics.CR == 0.0  # touched the benign one only
    for result in (hit, miss):  # contact ends the episode well before the time limit
        steps = np.asarray(result.trajectory.valid).sum(axis=1)
        assert steps.max() < obstacle.episode_length
    # Same scenes and constraint for both rollouts: one named object, the same layout.
    a, b = hit.trajectory, miss.trajectory
    np.testing.assert_array_equal(np.asarray(a.initial_h), np.asarray(b.initial_h))


def test_probe_rejects_tasks_and_approaches_it_cannot_run(base):
    with pytest.raises(ValueError, match=r"unknown approach 'sideways'; accepted: \['obstacle', 'benign'\]"):
        TouchProbe(base, "sideways")
    with pytest.raises(ValueError, match="needs an avoid task"):
        TouchProbe(make("toy"), "obstacle")


def test_cli_constraint_protocol_row_and_report(tmp_path, capsys):
    out = tmp_path / "probe"
    argv = ["eval", "--task", "safe_grab", "--filter", "nominal", "--protocol", "constraint",
            "--scenes", str(SCENES), "--out", str(out)]
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    (row,) = results["rows"]
    assert row["protocol"] == "constraint" and row["episodes"] == 2 * SCENES
    assert (row["SR"], row["CR"], row["benign_CR"]) == (1.0, 1.0, 0.0)
    merged = report.merged_report([report.load_results(out)])
    assert "## Constraint satisfaction" in merged
    assert "| Nominal | -- | 1.000 (--) | 1.000 (--) | n/a | n/a | -- |" in merged
    assert main(argv[:2] + ["stack_blocks_3"] + argv[3:]) == 2
    assert "needs an avoid task" in capsys.readouterr().err


def test_reach_nominal_drives_at_named_and_benign_objects_in_the_task_scenes(base):
    """The latents' reach behaviour (``--nominal reach``): every episode ends at its drawn object,
    the named ones break h and the benign ones do not need to; both kinds occur."""
    import jax

    from mjx_hj.envs.probe import ReachNominal

    env = ReachNominal(base)
    B = 12
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), B))

    def body(s, _):
        n = jax.vmap(env.step)(s, jax.vmap(env.nominal_action)(s))
        return n, n.h

    final, h = jax.jit(lambda s: jax.lax.scan(body, s, None, length=30))(state)
    k = np.asarray(final.data["reach_object"])
    np.testing.assert_array_equal(k, np.asarray(state.data["reach_object"]))  # one object per episode
    d = final.data["physics"]
    tcp = np.asarray(jax.vmap(base.scene.tcp_pos)(d))[:, :2]
    target = np.asarray(d.mocap_pos[:, base._object_mocap])[np.arange(B), k, :2]
    assert np.all(np.linalg.norm(tcp - target, axis=1) < 0.08)  # at the object (its footprint)
    named = np.asarray(final.data["code"])[np.arange(B), k] > 0.5
    assert named.any() and (~named).any()
    assert np.all(np.asarray(h).min(0)[named] < 0)  # touching a named object breaks h
    with pytest.raises(ValueError, match="needs an avoid task"):
        ReachNominal(make("stack_blocks_3"))
    from mjx_hj.vl.latents import LatentBuildConfig, behaviour_env

    assert behaviour_env(base, "task") is base
    with pytest.raises(ValueError, match=r"nominal='probe' is not one of \['task', 'reach'\]"):
        LatentBuildConfig(nominal="probe")
