"""The trajectory dataset (mjx_hj.dataset): a tiny build shared by the tests (one MJX compile),
its files and columns, labels on constructed states, resume, `dataset check`, bad names."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_hj  # noqa: F401
from mjx_hj import dataset
from mjx_hj.cli import main
from mjx_hj.dataset import build as b
from mjx_hj.dataset import check as chk
from mjx_hj.dataset import labels as lab

# The shared build compiles the whole rollout (dynamic-obstacle physics + labels) once: ~3 min
# on a 2-core CPU, the bulk of this file's time; the killed build's subprocess compiles it again.
# Issue 14's CI tests (the build, its files, labels, resume, kill, check) run in the default
# tier; the two tests that compile other programs (chunks, a trained nominal) are heavy.

CONFIG = b.DatasetConfig(trajectories=3, num_envs=3, max_steps=6, settle_steps=2,
                         cameras=("agentview", "wristview"), size=64)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "data"
    report = b.build(CONFIG, out)
    return out, report


def test_build_files_columns_and_metadata(built):
    out, report = built
    assert report.built == 3 and report.skipped == 0
    env = b.scene_for(CONFIG.scene_config())
    ds = dataset.open(out)
    assert len(ds) == 3
    for i in range(3):
        traj = ds[i]
        meta = traj.metadata
        for key in ("seed", "layout_family", "instruction", "goal", "spawned_objects", "task_objects", "constraint",
                    "constraint_objects", "initial_positions", "initial_distances", "length", "cameras"):
            assert key in meta, key
        assert 1 <= meta["constraint_objects"].__len__() <= 2
        assert meta["constraint"].startswith("avoid the ")
        assert 1 <= len(traj) <= CONFIG.max_steps + 1
        header = (traj.path / "data.csv").read_text().splitlines()[0].split(",")
        assert header == b.columns(env)
        assert np.all(traj.columns["action_dx"][:1] == 0)  # row 0: the zero-action placeholder
        assert (traj.path / "summary.txt").read_text().startswith(f"trajectory {i}")
        for cam in CONFIG.cameras:
            assert traj.video(cam).shape == (len(traj), CONFIG.size, CONFIG.size, 3)
    index = (out / "index.csv").read_text().splitlines()
    assert index[0].split(",")[:3] == ["trajectory", "layout_family", "task"] and len(index) == 4
    assert chk.check(out).ok
    assert "| with a violation |" in chk.card(out)


def test_resume_skips_finished_and_rebuilds_the_same(built, tmp_path):
    out, _ = built
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    victim = copy / "trajectories" / "traj_000001"
    before = (victim / "data.csv").read_text()
    videos = {p.name: p.read_bytes() for p in (victim / "videos").iterdir()}
    shutil.rmtree(victim)
    kept = (copy / "trajectories" / "traj_000000" / "metadata.json").stat().st_mtime_ns
    report = b.build(CONFIG, copy, workers=2)  # same program: no new compile; a pool of 2 renderers
    assert (report.built, report.skipped) == (1, 2)
    assert (victim / "data.csv").read_text() == before  # same seed, same trajectory
    assert {p.name: p.read_bytes() for p in (victim / "videos").iterdir()} == videos  # any worker count
    assert (copy / "trajectories" / "traj_000000" / "metadata.json").stat().st_mtime_ns == kept
    with pytest.raises(ValueError, match="other settings"):
        b.build(b.DatasetConfig(**{**CONFIG.as_json(), "cameras": ("agentview",), "seed": 1}), copy)


def test_videos_taking_turns_with_the_physics_write_the_same_bytes(built, tmp_path, monkeypatch):
    """`--video-turns turns`: the physics waits for the videos whenever the backlog is reached
    (here after every trajectory); the dataset is the same as the overlapping build's."""
    out, _ = built
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    for i in range(CONFIG.trajectories):
        shutil.rmtree(copy / "trajectories" / b.traj_name(i))
    drains = []
    real_drain = b.TrajectoryWriter.drain
    monkeypatch.setattr(b, "TURN_BACKLOG", 1)
    monkeypatch.setattr(b.TrajectoryWriter, "drain", lambda self: drains.append(len(self.pending)) or real_drain(self))
    report = b.build(CONFIG, copy, workers=1, video_turns="turns")
    assert report.built == CONFIG.trajectories
    assert len(drains) > 1 and max(drains) >= 1  # turns taken before the final drain
    for i in range(CONFIG.trajectories):
        a, c = out / "trajectories" / b.traj_name(i), copy / "trajectories" / b.traj_name(i)
        assert (a / "data.csv").read_bytes() == (c / "data.csv").read_bytes()
        assert {p.name: p.read_bytes() for p in (a / "videos").iterdir()} == \
            {p.name: p.read_bytes() for p in (c / "videos").iterdir()}
    with pytest.raises(ValueError, match=r"unknown video_turns 'always'; accepted: \['overlap', 'turns'\]"):
        b.build(CONFIG, tmp_path / "bad", video_turns="always")


@pytest.mark.heavy  # compiles the chunked rollout
def test_chunked_and_refill_rollouts_agree(built, tmp_path):
    """The two rollouts run one definition of a trajectory: the chunked build of CONFIG names the
    same scenes, constraints and perturbations as the (default) refill build, its states agree
    to rounding over these few steps, and it passes `dataset check`."""
    out, _ = built
    chunked = dataclasses.replace(CONFIG, rollout="chunked", cameras=())
    assert CONFIG.rollout == "refill"
    b.build(chunked, tmp_path / "chunked")
    assert chk.check(tmp_path / "chunked").ok
    for i in range(CONFIG.trajectories):
        a, c = dataset.open(out)[i], dataset.open(tmp_path / "chunked")[i]
        for key in ("constraint", "layout_family", "initial_positions", "perturbation", "length"):
            assert a.metadata[key] == c.metadata[key], key
        for column in ("q0", "ee_x", "red_block_x", "dist_milk_box"):
            np.testing.assert_allclose(a.columns[column], c.columns[column], atol=1e-5)
    with pytest.raises(ValueError, match="unknown rollout 'batched'; accepted rollouts"):
        b.DatasetConfig(rollout="batched")


def test_check_catches_truncated_csv_and_video(built, tmp_path, capsys):
    out, _ = built
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    csv_path = copy / "trajectories" / "traj_000000" / "data.csv"
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join(lines[:-1]) + "\n")
    video = copy / "trajectories" / "traj_000002" / "videos" / "wristview.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 3])
    report = chk.check(copy)
    text = "\n".join(report.problems)
    assert "traj_000000: data.csv has" in text and "traj_000002" in text
    assert main(["dataset", "check", str(copy)]) == 2
    assert main(["dataset", "check", str(out)]) == 0


def test_labels_on_constructed_states(built):
    """A hand touching the milk box is a contact (a failure when designated); a bottle on its
    side is toppled (a failure when designated, none when only the book is)."""
    env = b.scene_for(CONFIG.scene_config())
    code = jnp.asarray([0.0, 1.0, 0.0])  # avoid the wine bottle
    state = env.reset_with_layout(jax.random.PRNGKey(0), code, jnp.asarray(0))
    d = state.data["physics"]
    tcp = np.asarray(env.scene.tcp_pos(d))
    qpos = np.asarray(d.qpos).copy()
    milk, bottle = int(env._object_qpos[0]), int(env._object_qpos[1])
    # The milk box's centre just below the fingertips; the bottle lying on its side far away.
    qpos[milk : milk + 3] = tcp + np.array([0.0, 0.0, -0.09 - 0.02 + 0.002])
    qpos[milk + 3 : milk + 7] = [1, 0, 0, 0]
    qpos[bottle : bottle + 3] = [0.1, 0.3, 0.035]
    qpos[bottle + 3 : bottle + 7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # 90 deg about x
    from mujoco import mjx

    d = d.replace(qpos=jnp.asarray(qpos))
    d = mjx.com_pos(env.mjx_model, mjx.kinematics(env.mjx_model, d))
    ref = d.xpos[env._object_bodies][:, :2]
    labels_fn = jax.jit(lambda d, code: lab.step_labels(env, d, jnp.asarray(-1), code, ref, jnp.zeros(4, bool))[0])
    out = labels_fn(d, code)
    assert bool(out["contact"][0]) and not bool(out["contact"][1])
    assert bool(out["toppled"][1]) and not bool(out["toppled"][0])
    assert float(out["tilt"][1]) == pytest.approx(90.0, abs=1.0)
    assert bool(out["failure"])  # the designated bottle is toppled
    milk_only = labels_fn(d, jnp.asarray([1.0, 0.0, 0.0]))
    assert bool(milk_only["failure"])  # contact with the designated milk box
    book_only = labels_fn(d, jnp.asarray([0.0, 0.0, 1.0]))
    assert not bool(book_only["failure"])
    # Fail closed: a book whose pose cannot be measured (non-finite) is in contact and toppled.
    book_geom, book_body = int(np.asarray(env._object_geoms)[2]), int(np.asarray(env._object_bodies)[2])
    unmeasured = d.replace(geom_xpos=d.geom_xpos.at[book_geom].set(jnp.nan), xmat=d.xmat.at[book_body].set(jnp.nan))
    blind = labels_fn(unmeasured, jnp.asarray([0.0, 0.0, 1.0]))
    assert bool(blind["contact"][2]) and bool(blind["toppled"][2]) and bool(blind["failure"])


def test_bad_names_and_counts():
    with pytest.raises(ValueError, match="unknown camera 'topview'; accepted cameras"):
        b.DatasetConfig(cameras=("topview",))
    with pytest.raises(ValueError, match="trajectories=0"):
        b.DatasetConfig(trajectories=0)
    from mjx_hj.dataset.scene import DatasetScene, DatasetSceneConfig, distractor_spec

    with pytest.raises(ValueError, match="unknown distractor 'teapot'; accepted distractors"):
        distractor_spec("teapot")
    with pytest.raises(ValueError, match="unknown layout family 'kitchen'"):
        DatasetScene(DatasetSceneConfig(families=("kitchen",)))
    with pytest.raises(ValueError, match="unknown object 'vase'"):
        DatasetScene(DatasetSceneConfig(objects=("vase", "wine bottle", "black book")))


def test_open_rejects_corrupt_metadata(built, tmp_path):
    out, _ = built
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "trajectories" / "traj_000001" / "metadata.json").write_text("{not json")
    ds = dataset.open(copy)
    with pytest.raises(ValueError, match="metadata.json is not valid JSON"):
        ds[1]
    assert json.loads((copy / "dataset.json").read_text())["trajectories"] == 3


KILL_SCRIPT = """
import os, signal, sys
import mjx_hj
from mjx_hj.dataset import build as b

config = b.DatasetConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in %(config)r.items()})
write = b._write_text

def write_then_die(path, text):
    # The crash: SIGKILL halfway through writing trajectory 1 (its CSV is written, the rest not).
    write(path, text)
    if path.parent.name.startswith(b.TMP_PREFIX) and path.parent.name.endswith("-traj_000001") and path.name == "data.csv":
        os.kill(os.getpid(), signal.SIGKILL)

b._write_text = write_then_die
b.build(config, sys.argv[1])
"""


def test_killed_build_resumes_to_the_same_dataset(built, tmp_path):
    """A build killed (SIGKILL) while writing a trajectory keeps the finished ones, leaves no
    half trajectory visible, and a rerun finishes it to the uninterrupted build, file for file."""
    import subprocess
    import sys

    out, _ = built
    killed = tmp_path / "killed"
    proc = subprocess.run([sys.executable, "-c", KILL_SCRIPT % {"config": CONFIG.as_json()}, str(killed)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == -9, proc.stderr[-2000:]
    traj = killed / "trajectories"
    assert (traj / "traj_000000" / "metadata.json").is_file()
    (unfinished,) = traj.glob(f"{b.TMP_PREFIX}*-traj_000001")  # named after the killed build
    assert not (traj / "traj_000001").exists() and (unfinished / "data.csv").is_file()
    assert not chk.check(killed).ok  # unfinished: check says so
    report = b.build(CONFIG, killed)  # same program as the fixture's: no new compile
    assert (report.built, report.skipped) == (2, 1)
    assert not list(traj.glob(f"{b.TMP_PREFIX}*"))
    for i in range(3):
        for name in ("data.csv", "metadata.json", "summary.txt"):
            assert (traj / b.traj_name(i) / name).read_bytes() == (out / "trajectories" / b.traj_name(i) / name).read_bytes()
    assert chk.check(killed).ok


@pytest.mark.heavy  # compiles the policy-driven rollout
def test_a_trained_policy_drives_the_rollout(tmp_path):
    """With ``--policy`` the nominal is the policy: with no noise and full speed every recorded
    action is the policy's action on the features of the frame before it (read back from the CSV)."""
    from mjx_hj.dataset import policy as pol

    sample = Path(__file__).resolve().parents[1] / "docs" / "dataset_sample"
    policy, _ = pol.train([sample], pol.PolicyConfig(hidden_size=32, depth=1, steps=100, validation_share=0.0))
    pol.save(policy, tmp_path / "policy")
    config = b.DatasetConfig(trajectories=2, num_envs=2, max_steps=6, settle_steps=2, noise_std=(0.0, 0.0),
                             speed=(1.0, 1.0), policy=str(tmp_path / "policy"))
    b.build(config, tmp_path / "data")
    ds = dataset.open(tmp_path / "data")
    for i in range(2):
        traj = ds[i]
        assert traj.metadata["nominal"] == {"policy": config.policy, "policy_sha256": policy.sha256}
        assert "hover" not in traj.metadata["perturbation"] and "noise_std" in traj.metadata["perturbation"]
        robot, poses, held = pol.records_from_columns(traj.columns)
        expected = np.asarray(policy.act(pol.features(jnp.asarray(robot), jnp.asarray(poses), jnp.asarray(held))))
        actions = np.stack([traj.columns[f"action_{a}"] for a in b.ACTION_NAMES], -1)
        np.testing.assert_allclose(actions[1:], expected[:-1], atol=2e-3)  # CSV: 6 significant digits
    # Resuming with another policy in the same --out is refused.
    other, _ = pol.train([sample], pol.PolicyConfig(hidden_size=32, depth=1, steps=100, validation_share=0.0, seed=1))
    pol.save(other, tmp_path / "other")
    with pytest.raises(ValueError, match="other settings"):
        b.build(dataclasses.replace(config, policy=str(tmp_path / "other"), policy_sha256=""), tmp_path / "data")
