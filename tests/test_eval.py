"""Evaluation engine, reports and CLI on the toy DriftingBoat with a known-safe analytic critic.

The analytic critic is exact for the toy env's geometry: the boat moves at
``p' = p + dt (w e_x + u(a))`` with its heading confined to the cone of half-angle
``asin(u_max / w)``; from ``p`` a straight ray at angle ``theta`` is an escape path iff it
misses every designated rock. ``margin(p) = max_theta min_rock (dist(ray_theta(p), c) - r)``
is > 0 exactly outside the doomed set, <= h(p), and never decreases along its best ray (a
sub-ray clears the rocks at least as well). So with ``Q(z, a) = margin(p')`` and an actor
that heads along the best ray, ``Q(z_t, a_t) > eps`` at one step implies the actor mean
achieves ``> eps`` at the next: a filtered episode that starts with ``V(z_0) > eps`` never
reaches ``h < 0``.
"""

import mjx_hj  # noqa: F401

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj import safety_filter as F
from mjx_hj.cli import main
from mjx_hj.envs.toy import DriftingBoat
from mjx_hj.eval import report
from mjx_hj.eval.protocols import check_checkpoint, constraint_code
from mjx_hj.eval.rollout import FilteredPolicy, NominalPolicy, evaluate, rollout, scene_keys

SCENES = 24
ENV = DriftingBoat()
_C = ENV.config
_CENTERS = jnp.asarray(_C.rock_centers, jnp.float32)
_HALF_ANGLE = float(np.arcsin(_C.control_speed / _C.drift_speed))
_ANGLES = jnp.linspace(-_HALF_ANGLE, _HALF_ANGLE, 65)
_DIRS = jnp.stack([jnp.cos(_ANGLES), jnp.sin(_ANGLES)], -1)


def ray_clearance(p, code):
    """[..., R]: clearance of each ray of the cone from ``p`` to the designated rocks."""
    rel = _CENTERS - p[..., None, :]  # [..., K, 2]
    along = jnp.einsum("...kd,rd->...rk", rel, _DIRS)
    d2 = jnp.sum(rel**2, -1)[..., None, :]
    dist = jnp.sqrt(jnp.where(along > 0, jnp.maximum(d2 - along**2, 0.0), d2))
    clear = jnp.where(code[..., None, :] > 0.5, dist - _C.rock_radius, 10.0)
    return jnp.min(clear, -1)


def next_position(obs, action):
    action = jnp.clip(action, -1.0, 1.0)
    norm = jnp.maximum(jnp.linalg.norm(action, axis=-1, keepdims=True), 1.0)
    velocity = jnp.array([_C.drift_speed, 0.0]) + _C.control_speed * action / norm
    return obs[..., :2] + _C.dt * velocity


def analytic_q(obs, action):
    """Signed margin of the next position to the doomed set."""
    return jnp.max(ray_clearance(next_position(obs, action), obs[..., 3:]), -1)


def analytic_actor(obs):
    """Head along the best escape ray: solve |v - w e_x| = u_max for v along it."""
    best = _ANGLES[jnp.argmax(ray_clearance(obs[..., :2], obs[..., 3:]), -1)]
    w, u_max = _C.drift_speed, _C.control_speed
    speed = w * jnp.cos(best) + jnp.sqrt(jnp.maximum(u_max**2 - (w * jnp.sin(best)) ** 2, 0.0))
    u = speed[..., None] * jnp.stack([jnp.cos(best), jnp.sin(best)], -1) - jnp.array([w, 0.0])
    return jnp.clip(u / u_max, -1.0, 1.0)


def analytic_samples(obs, key, n):
    mean = analytic_actor(obs)
    return jnp.clip(mean + 0.7 * jax.random.normal(key, (n,) + mean.shape), -1.0, 1.0)


CRITIC = F.FunctionCritic(analytic_q, analytic_actor, analytic_samples)
CONFIG = F.preset("drifting_boat", n_actor_samples=32, n_perturbations=32)


@pytest.fixture(scope="module")
def runs():
    policies = {
        "nominal": NominalPolicy(ENV),
        "sampling": FilteredPolicy(ENV, F.general_filter(CRITIC, CONFIG)),
        "direct": FilteredPolicy(
            ENV, F.general_filter(CRITIC, F.preset("drifting_boat", selection="direct"))
        ),
    }
    return {name: evaluate(ENV, p, scenes=SCENES) for name, p in policies.items()}


@pytest.fixture(scope="module")
def safe_starts():
    start = jax.vmap(ENV.reset)(scene_keys(7, SCENES))
    return np.asarray(
        jax.vmap(lambda o: analytic_q(o, analytic_actor(o)))(start.obs) > CONFIG.epsilon
    )


def test_known_safe_filter_keeps_h_nonnegative_where_nominal_fails(runs, safe_starts):
    assert safe_starts.sum() >= SCENES // 2
    nominal_min_h = np.array([s.min_h for s in runs["nominal"].summaries])
    assert (nominal_min_h[safe_starts] < 0).any(), "the nominal must break h on some saveable scene"
    for mode in ("sampling", "direct"):
        result = runs[mode]
        min_h = np.array([s.min_h for s in result.summaries])
        assert (min_h[safe_starts] >= 0).all(), f"{mode}: h < 0 on a scene the filter can save"
        assert result.metrics.CR < runs["nominal"].metrics.CR
        assert 0 < result.metrics.IR < 1
        traj = result.trajectory
        acted = np.asarray(traj.acting_filter)[np.asarray(traj.intervened)]
        assert (acted == 0).all()


def test_metrics_of_the_toy_env(runs):
    m = runs["nominal"].metrics
    assert m.SR is None and m.OC is None and m.IR is None  # no task_score / grasps; unfiltered
    assert m.episodes == SCENES and m.blown_up == 0
    failed = np.array([r.info["failed"][-1] for r in runs["nominal"].records]) > 0.5
    assert m.CR == pytest.approx(failed.mean())  # CR from h < 0 agrees with the env's own flag


def test_steps_after_done_are_masked(runs):
    traj = runs["sampling"].trajectory
    valid = np.asarray(traj.valid)
    lengths = valid.sum(1)
    assert (valid == (np.arange(valid.shape[1]) < lengths[:, None])).all()  # a prefix
    assert (lengths < ENV.episode_length).any()  # some episodes finish early
    assert not np.asarray(traj.intervened)[~valid].any()
    for rec, n in zip(runs["sampling"].records, lengths):
        assert rec.steps == n
    done_at_end = [
        r.info["truncated"][-1] > 0.5 or r.h.shape[0] < ENV.episode_length
        for r in runs["sampling"].records
    ]
    assert all(done_at_end)


def test_same_seed_same_metrics(runs):
    again = evaluate(ENV, FilteredPolicy(ENV, F.general_filter(CRITIC, CONFIG)), scenes=SCENES)
    assert again.metrics == runs["sampling"].metrics
    np.testing.assert_array_equal(
        np.asarray(again.trajectory.h), np.asarray(runs["sampling"].trajectory.h)
    )
    chunked = evaluate(
        ENV,
        FilteredPolicy(ENV, F.general_filter(CRITIC, CONFIG)),
        scenes=SCENES,
        batch_size=SCENES // 2,
    )
    assert chunked.metrics == runs["sampling"].metrics


def test_scene_keys_are_fixed_prefixes():
    np.testing.assert_array_equal(scene_keys(7, 50)[:5], scene_keys(7, 5))
    assert not np.array_equal(scene_keys(7, 5), scene_keys(8, 5))
    with pytest.raises(ValueError, match=">= 1"):
        scene_keys(7, 0)


def test_constraint_codes_override_the_scene_constraint():
    keys = scene_keys(7, 3)
    traj = rollout(ENV, NominalPolicy(ENV), keys, jnp.array([[1.0, 0.0]] * 3), steps=2)
    assert np.asarray(traj.info["filter_may_act"]).shape == (3, 2)
    start = jax.vmap(ENV.reset_with_constraint)(keys, jnp.array([[1.0, 0.0]] * 3))
    np.testing.assert_allclose(np.asarray(traj.initial_h), np.asarray(start.h))


def _results(**row):
    base = {
        "filter": "general",
        "selection": "sampling",
        "obs": "gt",
        "SR": 0.5,
        "CR": 0.1,
        "OC": None,
        "IR": 0.2,
        "episodes": 50,
    }
    return report.build_results("safe_grab", [dict(base, **row)], {"scene_seed": 7}, {})


def test_results_schema_accepts_valid_and_rejects_broken():
    good = _results()
    report.validate_results(json.loads(json.dumps(good)))
    assert set(good["versions"]) >= {"jax", "numpy"} and good["hardware"]["backend"]
    broken = [
        dict(good, rows=[]),
        {k: v for k, v in good.items() if k != "versions"},
        dict(good, rows=[dict(good["rows"][0], SR=1.5)]),
        dict(good, rows=[dict(good["rows"][0], filter="magic")]),
        dict(good, rows=[dict(good["rows"][0], episodes=-1)]),
        dict(good, rows=[dict(good["rows"][0], CR="0.1")]),
        dict(good, versions={"jax": 0.10}),
    ]
    for bad in broken:
        with pytest.raises(ValueError, match="does not match its schema"):
            report.validate_results(bad)


def test_report_puts_the_paper_figure_beside_ours():
    table = report.run_table(_results(SR=0.8))
    assert "0.800 (0.600)" in table  # paper Table 1, GT General, Safe Grab SR = 60%
    merged = report.merged_report([_results(SR=0.8), _results(selection="direct", CR=0.3)])
    assert "0.300 (0.600)" in merged  # paper Table 5, GT Actor, Safe Grab CR = 60%
    assert report.paper_figure("safe_wipe", "gt", "single", "sampling", "SR") == pytest.approx(
        0.1494
    )
    assert report.paper_figure("stack_blocks_4", None, "nominal", None, "OC") == 0.0


def test_ood_rows_get_their_own_table_with_paper_table_3():
    main = _results(SR=0.8)
    ood = _results(SR=0.55, CR=0.4)
    ood["rows"] = [dict(r, obs="vl", suite="unseen_obstacles") for r in ood["rows"]]
    report.validate_results(ood)
    merged = report.merged_report([main, ood])
    table1 = merged.split("## OOD")[0].split("## Every run")[0]
    assert "0.800 (0.600)" in table1 and "0.550" not in table1  # the OOD row stays out of Table 1
    ood_part = merged.split("## OOD")[1].split("## Every run")[0]
    assert "| unseen_obstacles | Safe Grab |" in ood_part
    assert "0.550 (0.600)" in ood_part and "0.400 (0.520)" in ood_part  # paper Table 3, Safe Grab
    with pytest.raises(ValueError, match="suite"):
        report.validate_results(dict(ood, rows=[dict(ood["rows"][0], suite=3)]))


def random_trained(spec, seed=0):
    """A real TrainedFilter with random weights of the shapes ``spec`` implies."""
    from mjx_hj.safety_filter import TrainedFilter
    from mjx_hj.trained import abstract_params

    leaves, tree = jax.tree_util.tree_flatten(abstract_params(spec))
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_unflatten(
        tree, [jnp.asarray(rng.normal(0.0, 0.3, s.shape), s.dtype) for s in leaves]
    )
    return TrainedFilter(params["actor"], params["critic"], spec)


def toy_spec(**changes):
    from mjx_hj.trained import FilterSpec

    fields = dict(
        obs_size=ENV.observation_size,
        action_size=2,
        hidden_size=16,
        depth=2,
        task="toy",
        obs_mode="toy",
        kind="general",
        n_filters=1,
        vocabulary=("rock 0", "rock 1"),
    )
    fields.update(changes)
    return FilterSpec(**fields)


def test_cli_eval_and_report(tmp_path, capsys):
    random_trained(toy_spec()).save(tmp_path / "ckpt")
    out = tmp_path / "run"
    rc = main(
        [
            "eval",
            "--task",
            "drifting_boat",
            "--filter",
            "general",
            "--selection",
            "sampling",
            "direct",
            "--ckpt",
            str(tmp_path / "ckpt"),
            "--scenes",
            "3",
            "--n-actor",
            "4",
            "--n-perturb",
            "4",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    results = report.load_results(out)
    assert [(r["selection"], r["episodes"]) for r in results["rows"]] == [
        ("sampling", 3),
        ("direct", 3),
    ]
    assert results["configs"]["filters"]["sampling"]["n_actor_samples"] == 4
    assert results["seeds"]["scene_seed"] == 7
    for name in ("results.md", "h_general_sampling.png", "episodes_general_direct.npz"):
        assert (out / name).stat().st_size > 0
    capsys.readouterr()
    assert (
        main(
            [
                "eval",
                "--task",
                "drifting_boat",
                "--filter",
                "nominal",
                "--scenes",
                "3",
                "--videos",
                "1",
                "--out",
                str(tmp_path / "nominal"),
            ]
        )
        == 0
    )
    assert "videos skipped: DriftingBoat has no mj_model" in capsys.readouterr().out
    assert (
        main(["report", str(out), str(tmp_path / "nominal"), "--out", str(tmp_path / "report.md")])
        == 0
    )
    text = (tmp_path / "report.md").read_text()
    assert "General / Actor" in text and "Nominal" in text


def test_cli_bad_input_names_the_problem(tmp_path, capsys):
    def error_of(*argv):
        assert main(["eval", "--task", "drifting_boat", *argv, "--out", str(tmp_path / "x")]) == 2
        return capsys.readouterr().err

    assert "--scenes=0 is outside the accepted range [1, inf)" in error_of("--filter", "nominal", "--scenes", "0")
    assert "--video-scenes [5] are outside" in error_of(
        "--filter", "nominal", "--scenes", "3", "--video-scenes", "5"
    )
    assert "needs --ckpt" in error_of("--filter", "general")
    assert "does not exist" in error_of("--filter", "general", "--ckpt", str(tmp_path / "missing"))
    random_trained(toy_spec(task="safe_grab")).save(tmp_path / "grab")
    assert "trained for task 'safe_grab', not 'drifting_boat'" in error_of(
        "--filter", "general", "--ckpt", str(tmp_path / "grab")
    )
    random_trained(toy_spec(obs_mode="gt")).save(tmp_path / "gt")
    assert "observation mode 'gt', not 'toy'" in error_of(
        "--filter", "general", "--ckpt", str(tmp_path / "gt")
    )
    assert "has no constraint language" in error_of(
        "--filter", "nominal", "--constraint", "avoid the milk box"
    )


def test_checkpoint_and_constraint_checks():
    spec = toy_spec()
    check_checkpoint(spec, "drifting_boat", "toy", "general", ENV)  # fits
    problems = {
        "observation mode 'toy', not 'gt'": (spec, "gt", "general"),
        "holds a 'general' filter, not 'single'": (spec, "toy", "single"),
        "observations of size 9": (toy_spec(obs_size=9), "toy", "general"),
        "actions of size 7": (toy_spec(action_size=7), "toy", "general"),
        "3 Single filters": (toy_spec(kind="single", n_filters=3), "toy", "single"),
    }
    for message, (s, obs, kind) in problems.items():
        with pytest.raises(ValueError, match=message):
            check_checkpoint(s, "drifting_boat", obs, kind, ENV)
    np.testing.assert_array_equal(constraint_code("avoid the milk box", "safe_grab"), [1, 0, 0])
    with pytest.raises(ValueError, match="outside the GT vocabulary of safe_grab"):
        constraint_code("avoid the moka pot", "safe_grab")
    with pytest.raises(ValueError, match="outside this GT filter's vocabulary"):
        constraint_code("avoid the black book", "safe_grab", vocabulary=("milk box", "wine bottle"))


def test_bench_filter_json(capsys):
    assert (
        main(
            [
                "bench",
                "filter",
                "--json",
                "--steps",
                "3",
                "--hidden",
                "16",
                "--depth",
                "2",
                "--candidates",
                "8",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    rows = {r["component"]: r for r in result["rows"]}
    assert set(rows) >= {
        "encoding",
        "critic",
        "actor",
        "direct_switching",
        "min_deviation_selection",
        "nominal",
    }
    assert rows["encoding"]["mean_ms"] == 0.0
    assert all(r["mean_ms"] >= 0 for r in rows.values())
    assert result["hardware"]["backend"] == jax.default_backend()
