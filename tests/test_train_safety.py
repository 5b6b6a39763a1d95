"""Training fails safe and loud: bad values are refused before any work, a run never
overwrites a trained filter or another run, non-finite training stops without saving, a
damaged checkpoint is skipped on resume, and a failing command leaves no empty directories.

All runs use one tiny toy-env program (compiled once for the module)."""

import mjx_hj  # noqa: F401

import dataclasses
import math
import os
import re
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from mjx_hj.cli import main
from mjx_hj.envs import make
from mjx_hj.errors import NonFiniteError
from mjx_hj.train import TrainConfig, train
from mjx_hj.train.checkpoint import CheckpointFallbackWarning

REPO = Path(__file__).resolve().parents[1]
SHAPE = dict(num_envs=8, collect_steps=4, grad_steps=8, batch_size=16, buffer_capacity=1024, hidden_size=16, depth=1)
TINY = TrainConfig(task="toy", obs_mode="toy", **SHAPE, epochs=4, checkpoint_every=1)
TINY_ARGS = [a for k, v in SHAPE.items() for a in ("--" + k.replace("_", "-"), str(v))]
# Finite settings that blow up after a few epochs: the critic's AdamW steps of size ~300 grow
# its outputs past float32 (critic loss inf in epoch 3 here, NaN after).
EXPLODES = dataclasses.replace(TINY, critic_lr=300.0, epochs=8)


@pytest.fixture(scope="module")
def env():
    return make("toy")


def params(trained):
    return jax.tree.leaves((trained.actor_params, trained.critic_params))


def snapshot(directory: Path) -> dict[str, bytes]:
    """Every file under ``directory`` with its bytes."""
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def corrupt(orbax_dir: Path) -> None:
    """Delete the array data of an orbax checkpoint (metadata stays): a partial write."""
    for name in ("d", "ocdbt.process_0"):
        shutil.rmtree(orbax_dir / name, ignore_errors=True)


# --- invalid values: refused where the config is built, naming field, value and range ---------

@pytest.mark.parametrize(
    "change, message",
    [
        (dict(critic_lr=math.nan), "critic_lr=nan must be a finite number in (0, "),
        (dict(actor_lr=0.0), "actor_lr=0.0 is outside the accepted range (0, "),
        (dict(alpha_lr=-1e-3), "alpha_lr=-0.001 is outside the accepted range (0, "),
        (dict(critic_lr=1e39), "critic_lr=1e+39 is outside the accepted range (0, 3.40282e+38]"),  # inf in float32
        (dict(cost_scale=math.nan), "cost_scale=nan must be a finite number in (0, "),
        (dict(cost_scale=0.0), "cost_scale=0.0 is outside the accepted range (0, "),
        (dict(tau=math.nan), "tau=nan must be a finite number in (0, 1]"),
        (dict(tau=1.5), "tau=1.5 is outside the accepted range (0, 1]"),
        (dict(filter_threshold=math.nan), "filter_threshold=nan must be a finite number"),
        (dict(exploration_noise=-0.1), "exploration_noise=-0.1 is outside the accepted range [0, "),
        (dict(weight_decay=-1.0), "weight_decay=-1.0 is outside the accepted range [0, "),
        (dict(grad_clip_norm=0.0), "grad_clip_norm=0.0 is outside the accepted range (0, "),
        (dict(init_alpha=math.inf), "init_alpha=inf must be a finite number in (0, "),
        (dict(log_alpha_min=-math.inf), "log_alpha_min=-inf must be a finite number"),
        (dict(target_entropy=math.nan), "target_entropy=nan must be a finite number"),
        (dict(behaviour_actor=1.5), "behaviour_actor=1.5 is outside the accepted range [0, 1]"),
        (dict(twin_min_weight=-0.5), "twin_min_weight=-0.5 is outside the accepted range [0, 1]"),
        (dict(behaviour_nominal=math.nan), "behaviour_nominal=nan must be a finite number in [0, 1]"),
        (dict(total_env_steps=-1), "total_env_steps=-1 is outside the accepted range [1, inf)"),
        (dict(total_env_steps=0), "total_env_steps=0 is outside the accepted range [1, inf)"),
        (dict(epochs=0), "epochs=0 is outside the accepted range [1, inf)"),
        (dict(depth=-1), "depth=-1 is outside the accepted range [0, inf)"),
        (dict(seed=-1), "seed=-1 is outside the accepted range [0, "),
        (dict(seed=2**32), "seed=4294967296 is outside the accepted range [0, "),
        (dict(filter_kind="single", single_constraints=(1, 1)), "names a constraint twice"),
        (dict(filter_kind="single", single_constraints=(-1,)), "single_constraints entry=-1 is outside"),
    ],
)
def test_invalid_configs_name_the_field_value_and_range(change, message):
    with pytest.raises(ValueError) as err:
        dataclasses.replace(TINY, **change)
    assert message in str(err.value)


def test_valid_edges_are_accepted():
    config = dataclasses.replace(TINY, tau=1.0, exploration_noise=0.0, weight_decay=0.0, behaviour_nominal=1.0,
                                 behaviour_actor=0.0, target_entropy=-2.0, depth=0, total_env_steps=1)
    assert config.num_epochs == 1


@pytest.mark.parametrize(
    "options, message",
    [
        (["--critic-lr", "nan", "--actor-lr", "nan"], "actor_lr=nan must be a finite number"),
        (["--exploration-noise", "-0.5"], "exploration_noise=-0.5 is outside"),
        (["--total-env-steps", "-1"], "total_env_steps=-1 is outside"),
        (["--stop-after", "0"], "--stop-after=0 is outside the accepted range [1, inf)"),
        (["--stop-after", "-1"], "--stop-after=-1 is outside the accepted range [1, inf)"),
        (["--time-limit", "-1"], "--time-limit=-1.0 is outside the accepted range (0, inf)"),
        (["--time-limit", "0"], "--time-limit=0.0 is outside the accepted range (0, inf)"),
        (["--time-limit", "nan"], "--time-limit=nan must be a finite number"),
    ],
)
def test_cli_refuses_bad_values_before_any_work(tmp_path, capsys, options, message):
    out = tmp_path / "run"
    assert main(["train", "--task", "toy", "--out", str(out), *options, *TINY_ARGS]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mjx-hj train: error: ") and message in err and err.count("\n") == 1
    assert not out.exists()  # nothing written


def test_api_refuses_stop_after_zero_and_negative_limits(env, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=r"stop_after=0 is outside the accepted range \[1, inf\)"):
        train(env, TINY, out_dir=out, progress=False, stop_after=0)
    with pytest.raises(ValueError, match="time_limit_s=-1.0 is outside"):
        train(env, TINY, out_dir=out, progress=False, time_limit_s=-1.0)
    assert not out.exists()


# --- output directories: checked first, never overwriting, never left empty ------------------

def test_out_that_is_a_file_is_one_line(tmp_path, capsys):
    path = tmp_path / "taken.txt"
    path.write_text("keep me")
    assert main(["train", "--task", "toy", "--out", str(path), *TINY_ARGS]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err and "is an existing file, not a directory" in err
    assert path.read_text() == "keep me"


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root may write anywhere")
def test_out_that_is_not_writable_is_one_line(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        assert main(["train", "--task", "toy", "--out", str(locked / "run"), *TINY_ARGS]) == 2
        assert "is not writable" in capsys.readouterr().err
    finally:
        locked.chmod(0o700)


def test_fresh_run_refuses_a_shipped_filter_and_leaves_it_unchanged(env, tmp_path, capsys):
    shipped = tmp_path / "general"
    shutil.copytree(REPO / "checkpoints" / "safe_grab" / "general", shipped)
    before = snapshot(shipped)
    assert main(["train", "--task", "toy", "--out", str(shipped), "--epochs", "1", *TINY_ARGS]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already holds a trained filter (spec.json)" in err
    assert "--resume" in err and "another --out" in err
    with pytest.raises(FileExistsError, match=r"a trained filter \(spec.json\)"):
        train(env, TINY, out_dir=shipped, progress=False)
    assert snapshot(shipped) == before  # byte for byte


@pytest.mark.parametrize("existing", ["filter/spec.json", "history.jsonl", "run.json", "config.json"])
def test_fresh_run_refuses_another_runs_files(env, tmp_path, existing):
    out = tmp_path / "run"
    (out / existing).parent.mkdir(parents=True, exist_ok=True)
    (out / existing).write_text("{}")
    before = snapshot(out)
    name = existing.split("/")[0] + ("/" if "/" in existing else "")
    with pytest.raises(FileExistsError, match=re.escape(name)):
        train(env, TINY, out_dir=out, progress=False)
    assert snapshot(out) == before


def test_failing_run_leaves_no_empty_directories(env, tmp_path):
    out = tmp_path / "new" / "run"
    with pytest.raises(FileNotFoundError, match="no trained filter"):
        train(env, dataclasses.replace(TINY, init_from=str(tmp_path / "missing")), out_dir=out, progress=False)
    assert not (tmp_path / "new").exists()
    kept = tmp_path / "kept"
    kept.mkdir()  # made by the caller: stays, but no empty checkpoints/ inside
    with pytest.raises(FileNotFoundError, match="no checkpoint to resume from"):
        train(env, TINY, out_dir=kept, resume=True, progress=False)
    assert list(kept.iterdir()) == []


# --- non-finite training stops, keeping the last good checkpoint ------------------------------

def test_non_finite_training_stops_without_saving(env, tmp_path, capsys):
    out = tmp_path / "run"
    with pytest.raises(NonFiniteError) as err:
        train(env, EXPLODES, out_dir=out, progress=False)
    message = str(err.value)
    match = re.search(r"non-finite (\w+) in epoch (\d+) \(member 0\)", message)
    assert match, message
    metric, epoch = match.group(1), int(match.group(2))
    assert metric in ("critic_loss", "actor_loss", "alpha_loss") and epoch >= 2  # some good epochs first
    assert f"the last good checkpoint (epoch {epoch - 1})" in message
    assert not (out / "filter").exists()
    kept = sorted(int(p) for p in os.listdir(out / "checkpoints"))
    assert kept == [e for e in (epoch - 2, epoch - 1) if e >= 1]  # the NaN epoch is not saved
    history = [line for line in (out / "history.jsonl").read_text().splitlines() if line]
    assert len(history) == epoch  # the failing epoch is logged, for a person to see
    assert main(["train", "--task", "toy", "--out", str(tmp_path / "cli"), "--critic-lr", "300", "--epochs", "8",
                 "--checkpoint-every", "1", "--quiet", *TINY_ARGS]) == 2
    err_line = capsys.readouterr().err
    assert err_line.startswith("mjx-hj train: error: training produced a non-finite") and err_line.count("\n") == 1


# --- resume falls back past a damaged checkpoint ----------------------------------------------

@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_resume_falls_back_to_the_newest_intact_checkpoint(env, tmp_path):
    whole = train(env, TINY, out_dir=tmp_path / "whole", progress=False)
    split = tmp_path / "split"
    train(env, TINY, out_dir=split, progress=False, stop_after=3)
    assert sorted(os.listdir(split / "checkpoints")) == ["2", "3"]
    corrupt(split / "checkpoints" / "3" / "state")
    with pytest.warns(CheckpointFallbackWarning, match=r"checkpoints/3 is incomplete or corrupt.*epoch 2"):
        resumed = train(env, TINY, out_dir=split, resume=True, progress=False)
    for a, b in zip(params(whole), params(resumed), strict=True):
        np.testing.assert_array_equal(a, b)  # exactly the uninterrupted run
    assert sorted(os.listdir(split / "checkpoints")) == ["3", "4"]
    assert (split / "corrupt_checkpoints" / "3").is_dir()  # set aside, not deleted


# --- the summary: shown by default, hidden by --quiet (time limit or not) ----------------------

def test_summary_shown_by_default_and_hidden_when_quiet(tmp_path, capsys):
    base = ["train", "--task", "toy", "--epochs", "2", *TINY_ARGS]
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    assert "trained 2/2 epochs" in capsys.readouterr().out
    assert main([*base, "--out", str(tmp_path / "b"), "--quiet"]) == 0
    assert "trained" not in capsys.readouterr().out
    assert main([*base, "--out", str(tmp_path / "c"), "--quiet", "--time-limit", "600"]) == 0
    out = capsys.readouterr().out
    assert "trained" not in out and "filter saved to" in out
    assert main([*base, "--out", str(tmp_path / "d"), "--time-limit", "600"]) == 0
    assert "trained 2/2 epochs" in capsys.readouterr().out


def test_a_state_with_an_empty_env_leaf_sharded_over_envs_resumes(tmp_path):
    """An MJX env state holds zero-size leaves (``mjx.Data.act`` of a model without activations)
    sharded over envs like every env leaf; its checkpoint restores (it did not: the stand-in
    kept the env sharding, which needs two dimensions, so every MJX-task resume failed)."""
    from flax import struct
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from mjx_hj.train.checkpoint import RunCheckpoints

    @struct.dataclass
    class Members:
        act: jax.Array
        qpos: jax.Array
        epoch: jax.Array

    mesh = Mesh(np.asarray(jax.devices()[:1]), ("data",))
    per_env = NamedSharding(mesh, PartitionSpec(None, "data"))
    state = Members(act=jax.device_put(np.zeros((2, 8, 0), np.float32), per_env),
                    qpos=jax.device_put(np.arange(48, dtype=np.float32).reshape(2, 8, 3), per_env),
                    epoch=jax.numpy.full((2,), 3, np.int32))
    checkpoints = RunCheckpoints(str(tmp_path), {"configs": [{"task": "empty leaves"}], "vocabulary": []})
    checkpoints.save(3, state)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state)
    restored = checkpoints.restore(abstract)
    assert restored.act.shape == (2, 8, 0)
    np.testing.assert_array_equal(np.asarray(restored.qpos), np.asarray(state.qpos))
