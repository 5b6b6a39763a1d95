"""VL filters trained offline on cached latents (train/offline.py, train/distill.py, --obs vl).

One real latent build per module (Safe Grab, the ``gt`` encoder, views rendered at 32 px in this
process): 2 shards of 8 envs x 128 steps of the plain scripted nominal (no exploration noise, no
recoveries), which drives through the designated objects in most scenes, so some rows have
``h < 0``; kept as tokens (so mean and attention pooling both train on it), plus one pooled shard
of the same behaviour (compiled once) for the pooled-only error. Every test here waits for the
module's Safe Grab compile, so all are marked slow.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import mjx_hj  # noqa: F401  (sets XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj import envs
from mjx_hj.cli import main
from mjx_hj.train.checkpoint import CheckpointError
from mjx_hj.train.config import TrainConfig
from mjx_hj.train.distill import teacher_q
from mjx_hj.train.offline import OfflineSource, check_source, load_table, train_offline
from mjx_hj.trained import check_encoder, init_params, load, read_spec
from mjx_hj.vl.latents import LatentBuildConfig, build_latents

pytestmark = pytest.mark.slow

BUILD = dict(task="safe_grab", encoder="gt", shard_size=1024, num_envs=8, steps=128, recovery="none",
             exploration_noise=0.0, image_size=32)
# One program shape for every run here (a process compiles it once per pooling and population size).
SHAPE = dict(grad_steps=100, batch_size=256, hidden_size=64, depth=2)
SHAPE_ARGS = ["--grad-steps", "100", "--batch-size", "256", "--hidden-size", "64", "--depth", "2"]
TEACHER = Path(__file__).resolve().parents[1] / "checkpoints" / "safe_grab" / "general"


@pytest.fixture(scope="module")
def latents(tmp_path_factory):
    root = tmp_path_factory.mktemp("vl_latents")
    build_latents(LatentBuildConfig(pooling="tokens", transitions=2048, **BUILD), root / "tokens", workers=0)
    build_latents(LatentBuildConfig(pooling="mean", transitions=1024, **BUILD), root / "mean", workers=0)
    return root


@pytest.fixture(scope="module")
def env():
    return envs.make("safe_grab")


def config(**change) -> TrainConfig:
    """1000 gradient steps. A short run's values are dominated by the initial critics' noise
    (~0.1, against c h ~ 0.01) amplified by the twin minimum over 1 / (1 - gamma) backups, so these
    tests bootstrap over a short horizon (gamma 0.5) with faster target critics (tau 0.05)."""
    return TrainConfig(**{**dict(task="safe_grab", obs_mode="vl", epochs=10, checkpoint_every=100,
                                 discount="constant:0.5", tau=0.05), **SHAPE, **change})


def q_by_sign(trained, table) -> tuple[float, float]:
    """Mean learned Q (dataset actions) over the valid rows with h < 0 and with h > 0."""
    z, a = jnp.asarray(table.z, jnp.float32), jnp.asarray(table.action, jnp.float32)
    q = np.asarray(trained.q(z, a))
    assert np.all(np.isfinite(q))
    h = table.h.astype(np.float32)
    return float(q[table.valid & (h < 0)].mean()), float(q[table.valid & (h > 0)].mean())


@pytest.fixture(scope="module")
def general_run(latents, env, tmp_path_factory):
    out = tmp_path_factory.mktemp("vl_runs") / "general"
    trained = train_offline(env, config(), OfflineSource(str(latents / "tokens")), out_dir=out, progress=False)
    return out, trained


def test_table_excludes_rows_without_successor(latents, env):
    table = load_table(OfflineSource(str(latents / "tokens")), env, "safe_grab")
    assert table.z.shape == (2048, env.observation_size) and table.z.dtype == np.float16
    # the gt encoder's mean-pooled latent is the GT observation itself
    np.testing.assert_array_equal(table.z, table.obs)
    terminal = table.terminal > 0.5
    no_successor = (table.next_row == np.arange(len(table))) & ~terminal
    # every segment's last step (8 envs x 2 segments) and every time-limit end lacks a successor
    assert no_successor.sum() >= 16 and not table.valid[no_successor].any()
    assert table.excluded["no_successor"] == pytest.approx(no_successor.mean())
    linked = table.valid & ~terminal
    np.testing.assert_array_equal(table.h[table.next_row[linked]], table.next_h[linked])
    assert (table.h[table.valid] < 0).sum() >= 10  # the nominal's collisions are in the data


def test_hj_critic_values_unsafe_rows_below_safe_ones(general_run, latents, env):
    out, trained = general_run
    loaded = load(out / "filter", task="safe_grab", obs_mode="vl", kind="general")
    assert loaded.spec.vl.encoder == "gt" and loaded.spec.vl.pooling == "mean"
    assert loaded.spec.obs_size == env.observation_size == loaded.spec.vl.token_dim
    assert loaded.spec.passthrough_dims == tuple(env.filter_passthrough)
    table = load_table(OfflineSource(str(latents / "tokens")), env, "safe_grab")
    unsafe, safe = q_by_sign(loaded, table)
    # Q is in units of c h (c = 0.1): a clear gap, not noise around one value
    assert unsafe < safe - 0.005, (unsafe, safe)
    history = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in history] == list(range(1, 11))
    assert all(h["metrics"]["gamma"] == [0.5] for h in history)
    recorded = json.loads(loaded.spec.config_json)["offline"]
    assert recorded["excluded"]["no_successor"] > 0 and recorded["valid_rows"] < recorded["rows"] == 2048


def test_check_encoder_names_both_encoders(general_run):
    out, _ = general_run
    spec = read_spec(out / "filter")
    check_encoder(spec, spec.vl)  # the same encoder passes
    other = dataclasses.replace(spec.vl, encoder="default", encoder_id="mjx-hj-default-v1", image_size=224)
    with pytest.raises(ValueError) as err:
        check_encoder(spec, other)
    assert "'gt'" in str(err.value) and "'default'" in str(err.value) and "image_size" in str(err.value)


def test_interrupted_training_resumes_to_the_same_filter(general_run, latents, env, tmp_path):
    _, whole = general_run
    out = tmp_path / "split"
    source = OfflineSource(str(latents / "tokens"))
    train_offline(env, config(), source, out_dir=out, progress=False, stop_after=1)
    with pytest.raises(FileExistsError, match="already holds checkpoints"):
        train_offline(env, config(), source, out_dir=out, progress=False)
    resumed = train_offline(env, config(), source, out_dir=out, resume=True, progress=False)
    for a, b in zip(jax.tree.leaves((whole.actor_params, whole.critic_params)),
                    jax.tree.leaves((resumed.actor_params, resumed.critic_params))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_cli_errors_are_one_clear_line(latents, tmp_path, capsys):
    base = ["train", "--task", "safe_grab", "--obs", "vl", "--out", str(tmp_path / "x"), *SHAPE_ARGS]
    cases = [
        (["--latents", str(tmp_path / "nowhere")], "no latent dataset there (directory missing)"),
        (["--latents", str(latents / "tokens"), "--encoder", "default"],
         "--encoder 'default' differs from the encoder 'gt'"),
        (["--latents", str(latents / "mean"), "--pooling", "attention"], "build with `mjx-hj latents --pooling tokens`"),
        (["--latents", str(latents / "tokens"), "--pooling", "max"],
         "--pooling 'max' is not one of ['mean', 'attention', 'modality']"),
        (["--latents", str(latents / "mean"), "--pooling", "modality"],
         "is trained on modality or tokens latents, but"),
        ([], "--obs vl needs --latents DIR"),
    ]
    for extra, message in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert main(["train", "--task", "safe_wipe", "--obs", "vl", "--latents", str(latents / "tokens"),
                 "--out", str(tmp_path / "y")]) == 2
    assert "of task 'safe_grab', not of --task 'safe_wipe'" in capsys.readouterr().err
    assert main(["train", "--task", "safe_grab", "--latents", str(latents / "tokens"), "--out", str(tmp_path / "z")]) == 2
    assert "--latents: only for --obs vl" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_attention_pooled_filter_trains_and_round_trips(latents, env, tmp_path, capsys):
    out = tmp_path / "attention"
    argv = ["train", "--task", "safe_grab", "--obs", "vl", "--latents", str(latents / "tokens"), "--encoder", "gt",
            "--pooling", "attention", "--out", str(out), "--epochs", "10", "--checkpoint-every", "100",
            "--discount", "constant:0.5", "--tau", "0.05", *SHAPE_ARGS]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "trained 10/10 epochs" in printed and "grad steps/s" in printed and "excluded: no successor" in printed
    loaded = load(out / "filter", obs_mode="vl")
    spec = loaded.spec
    assert spec.vl.pooling == "attention" and spec.input_shape == (1, env.observation_size + 1)
    assert "pool" in loaded.actor_params["params"] and "pool" in loaded.critic_params["params"]["heads"]
    table = load_table(OfflineSource(str(latents / "tokens"), pooling="attention"), env, "safe_grab")
    assert table.z.shape == (2048, 1, env.observation_size + 1)
    unsafe, safe = q_by_sign(loaded, table)
    assert unsafe < safe - 0.005, (unsafe, safe)
    # the runtime filter's calls: one state, and candidates against one state
    z = jnp.asarray(table.z[0], jnp.float32)
    assert loaded.q(z, jnp.zeros(7)).shape == () and loaded.sample_actions(z, jax.random.key(0), 5).shape == (5, 7)


def test_modality_pooled_filter_records_its_segments_and_round_trips(latents, env, tmp_path):
    """On the gt encoder's one token, a mean per modality is the mean: the same z, a filter
    whose spec records the segment and refuses the mean-pooled observer."""
    from mjx_hj.vl.observe import VLObserver

    source = OfflineSource(str(latents / "tokens"), pooling="modality")
    table = load_table(source, env, "safe_grab")
    np.testing.assert_array_equal(table.z, table.obs)
    assert table.vl.segments == (1,) and table.vl.pooled_width == env.observation_size
    train_offline(env, config(epochs=2), source, out_dir=tmp_path / "modality", progress=False)
    loaded = load(tmp_path / "modality" / "filter", obs_mode="vl")
    assert loaded.spec.vl.pooling == "modality" and loaded.spec.vl.segments == (1,)
    with VLObserver.for_filter(env, loaded) as observer:
        assert observer.pooling == "modality" and observer.vl_spec() == loaded.spec.vl
    mean_pooled = VLObserver(env, "gt", "mean", 32).vl_spec()
    with pytest.raises(ValueError, match="pooling: filter 'modality', given 'mean'"):
        check_encoder(loaded.spec, mean_pooled)


def test_single_filters_train_on_their_own_constraint(latents, env, tmp_path):
    source = OfflineSource(str(latents / "tokens"))
    trained = train_offline(env, config(filter_kind="single", epochs=1), source, out_dir=tmp_path / "s", progress=False)
    assert trained.spec.n_filters == env.constraint_size and trained.spec.kind == "single"
    loaded = load(tmp_path / "s" / "filter", kind="single", obs_mode="vl")
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(loaded.actor_params))
    table = load_table(source, env, "safe_grab")
    with pytest.raises(ValueError, match=r"no valid rows whose constraint code is one_hot\(0\)"):
        table.member_rows(np.zeros((1, env.constraint_size), np.float32), tuple(env.vocabulary), (0,))


@pytest.mark.parametrize("kind", ["general", "single"])
def test_distillation_moves_the_critic_to_the_teacher(latents, env, tmp_path, kind):
    """A General teacher, or the GT Single set composed (its value: the lowest named filter's)."""
    teacher_path = TEACHER.parent / kind
    source = OfflineSource(str(latents / "tokens"), distill_from=str(teacher_path))
    table = load_table(source, env, "safe_grab")
    teacher = load(teacher_path)
    rows = np.flatnonzero(table.valid)
    obs, z = jnp.asarray(table.obs[rows], jnp.float32), jnp.asarray(table.z[rows], jnp.float32)
    action = jnp.asarray(table.action[rows], jnp.float32)
    target = np.asarray(teacher_q(teacher, obs, action))

    def error(student) -> float:
        return float(np.mean(np.abs(np.asarray(student.q(z, action)) - target)))

    student = train_offline(env, config(), source, out_dir=tmp_path / "d", progress=False)
    actor_params, critic_params = init_params(student.spec, jax.random.key(7))
    fresh = student.replace(actor_params=actor_params, critic_params=critic_params)
    assert error(student) < 0.5 * error(fresh), (error(student), error(fresh))
    recorded = json.loads(read_spec(tmp_path / "d" / "filter").config_json)["offline"]["distill_from"]
    assert recorded == {"path": os.path.abspath(teacher_path), "params_sha256": teacher.spec.params_sha256,
                        "expectile": 0.5}


def test_a_distillation_resumes_only_with_its_own_expectile(latents, env, tmp_path):
    out = tmp_path / "d"
    tokens = str(latents / "tokens")
    train_offline(env, config(), OfflineSource(tokens, distill_from=str(TEACHER)), out_dir=out,
                  progress=False, stop_after=1)
    other = OfflineSource(tokens, distill_from=str(TEACHER), distill_expectile=0.2)
    with pytest.raises(CheckpointError, match="belongs to a different run.*distill_expectile"):
        train_offline(env, config(), other, out_dir=out, resume=True, progress=False)


def test_the_distillation_expectile_is_the_lower_expectile_of_an_ambiguous_target():
    """Where one student input stands for teacher values 0 and 1 alike (a latent that cannot
    tell the two states apart), the loss's minimiser is tau (the tau-expectile of {0, 1}),
    not the mean 0.5: tau < 0.5 errs low, on the side a safety threshold wants."""
    from mjx_hj.train.distill import expectile_weight

    np.testing.assert_allclose(expectile_weight(jnp.asarray([-1.0, 2.0]), 0.2), [1.6, 0.4])
    np.testing.assert_allclose(expectile_weight(jnp.asarray([-1.0, 2.0]), 0.5), [1.0, 1.0])
    targets = jnp.asarray([0.0, 1.0])

    def loss(q, tau):
        u = targets - q
        return jnp.mean(expectile_weight(u, tau) * u ** 2)

    for tau in (0.1, 0.25, 0.5):
        q = jnp.asarray(0.5)
        for _ in range(300):
            q = q - 0.5 * jax.grad(loss)(q, tau)
        assert abs(float(q) - tau) < 1e-3, (tau, float(q))


def test_the_distillation_expectile_needs_a_teacher_and_a_value_in_the_open_interval(tmp_path):
    with pytest.raises(ValueError, match="needs --distill-from"):
        OfflineSource(str(tmp_path), distill_expectile=0.2)
    with pytest.raises(ValueError, match=r"--distill-expectile 1.0 must lie in \(0, 1\)"):
        OfflineSource(str(tmp_path), distill_from=str(TEACHER), distill_expectile=1.0)


# --- rounds: fresh data collected with the current VL filter (mjx-hj latents --behaviour-filter) ---

# Every episode is the noiseless nominal through the VL filter (no nominal or actor share), so
# each recorded action shows what the filter decided on the latents observed in the loop.
# (Named "round" tests: select them with -k round.)
ROUND = {**BUILD, "recovery": "shipped", "behaviour_nominal": 0.0, "behaviour_actor": 0.0}


@pytest.fixture(scope="module")
def round_latents(general_run, tmp_path_factory):
    out, _ = general_run
    path = tmp_path_factory.mktemp("vl_round") / "round1"
    config = LatentBuildConfig(pooling="mean", transitions=1024, behaviour_filter=str(out / "filter"), **ROUND)
    return path, build_latents(config, path, workers=0)


def test_a_round_is_collected_by_the_vl_filter_on_its_own_latents(round_latents, general_run):
    from mjx_hj.safety_filter import from_trained
    from mjx_hj.vl.latents import open_latents

    path, report = round_latents
    filter_dir = general_run[0] / "filter"
    behaviour = report.metadata["behaviour"]
    sha = read_spec(filter_dir).params_sha256
    assert behaviour["mixture"] == "vl-filter" and behaviour["filter"] == os.path.abspath(filter_dir)
    assert behaviour["filter_params_sha256"] == sha == report.metadata["identity"]["behaviour_filter_sha256"]
    arrays = open_latents(path).arrays()
    # the gt encoder's pooled latent is the observation the filter was handed in the loop
    np.testing.assert_array_equal(arrays["latent"], arrays["obs"])
    z = jnp.asarray(arrays["latent"], jnp.float32)
    a_nom = jnp.clip(jnp.asarray(arrays["a_nom"], jnp.float32), -1, 1)
    out = from_trained(load(filter_dir)).batch(z, a_nom, jax.random.split(jax.random.key(0), len(z)))
    passed = np.all(np.asarray(arrays["action"]) == np.asarray(a_nom.astype(jnp.float16)), axis=1)
    trusted = ~np.asarray(out.intervened)
    # This small critic distrusts a_nom nearly everywhere, so the recorded actions are mostly the
    # filter's own, and they follow its judgement of a_nom row by row (a nominal-only build
    # would have passed == True on every row).
    assert trusted.mean() < 0.5 and passed.mean() < 0.5, (trusted.mean(), passed.mean())
    assert np.mean(passed == trusted) > 0.95, np.mean(passed == trusted)
    # same seed, same rows
    again = build_latents(LatentBuildConfig(**report.metadata["config"]), path.with_name("again"), workers=0)
    assert [s["sha256"] for s in again.metadata["shards"]] == [s["sha256"] for s in report.metadata["shards"]]


def test_training_pools_an_offline_set_and_a_round(latents, round_latents, env, tmp_path):
    offline, rnd = str(latents / "mean"), str(round_latents[0])
    first = load_table(OfflineSource(offline), env, "safe_grab")
    both = load_table(OfflineSource([offline, rnd]), env, "safe_grab")
    n = len(first)
    assert len(both) == n + len(load_table(OfflineSource(rnd), env, "safe_grab"))
    np.testing.assert_array_equal(both.z[:n], first.z)
    # each row's successor is in its own dataset, and it is the step that followed
    assert np.all(both.next_row[:n] < n) and np.all(both.next_row[n:] >= n)
    linked = both.valid & (both.terminal < 0.5)
    np.testing.assert_array_equal(both.h[both.next_row[linked]], both.next_h[linked])
    out = tmp_path / "pooled"
    assert main(["train", "--task", "safe_grab", "--obs", "vl", "--latents", offline, rnd, "--out", str(out),
                 "--epochs", "1", "--quiet", *SHAPE_ARGS]) == 0
    recorded = json.loads(read_spec(out / "filter").config_json)["offline"]
    assert recorded["latents"] == [os.path.abspath(offline), os.path.abspath(rnd)]
    assert recorded["rows"] == len(both) and len(recorded["latents_shards"]) == 2


def test_round_and_pooling_errors_are_one_clear_line(latents, general_run, tmp_path, capsys):
    filter_dir = str(general_run[0] / "filter")
    base = ["latents", "--task", "safe_grab", "--encoder", "gt", "--num-envs", "8", "--steps", "128",
            "--shard-size", "1024", "--transitions", "1024", "--workers", "0"]
    cases = [
        (["--size", "16", "--behaviour-filter", filter_dir], "image_size: filter 32, given 16"),
        (["--size", "32", "--behaviour-filter", str(TEACHER)], "is a 'gt' filter"),
        (["--size", "32", "--behaviour-filter", filter_dir, "--recovery", "none"], "leave recovery at 'shipped'"),
        (["--size", "32", "--behaviour-filter", str(tmp_path / "nowhere")], "nowhere"),
    ]
    for extra, message in cases:
        assert main(base + extra + ["--out", str(tmp_path / "r")]) == 2, extra
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "r").exists()
    # latents of other render settings do not pool
    small = tmp_path / "small"
    build_latents(LatentBuildConfig(**{**BUILD, "image_size": 16, "pooling": "mean", "transitions": 1024}), small,
                  workers=0)
    with pytest.raises(ValueError, match="image_size"):
        check_source(OfflineSource([str(latents / "mean"), str(small)]), "safe_grab")
    with pytest.raises(ValueError, match="given more than once"):
        OfflineSource([str(small), str(small)])
