"""The dataset's trained nominal (mjx_hj.dataset.policy), default tier (no rollout is compiled):
its features on a hand-made state, the CSV read back into the build's records, behaviour cloning
on the shipped sample that beats the mean action, save and load, and the errors of a bad policy."""

from __future__ import annotations

import csv
import io
import json
import shutil
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import mjx_hj  # noqa: F401  (XLA flags before jax)
from mjx_hj.cli import main
from mjx_hj.dataset import build as b
from mjx_hj.dataset import policy as pol
from mjx_hj.envs.objects import BLOCK_HALF

SAMPLE = Path(__file__).resolve().parents[1] / "docs" / "dataset_sample"


def test_features_of_a_hand_made_state():
    robot = np.zeros(23)
    robot[14:17] = (0.5, 0.1, 0.3)  # TCP
    robot[17:21] = (0.0, 1.0, 0.0, 0.0)  # w, x, y, z: 180 deg about x (fingers down)
    robot[21:23] = (0.02, 0.03)
    yaw = 0.4
    poses = np.zeros((4, 7))
    poses[0] = (0.6, -0.1, BLOCK_HALF, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))  # the block, yawed
    poses[1] = (0.4, 0.2, 0.001, 1, 0, 0, 0)  # the goal
    f = np.asarray(pol.features(jnp.asarray(robot), jnp.asarray(poses), jnp.asarray(True)))
    assert f.shape == (pol.FEATURE_SIZE,)
    np.testing.assert_allclose(f[:3], (0.5, 0.1, 0.3), atol=1e-7)
    np.testing.assert_allclose(f[3:9], (1, 0, 0, 0, -1, 0), atol=1e-6)  # x axis kept, y axis flipped
    np.testing.assert_allclose(f[9:12], (0.02, 0.03, 1.0), atol=1e-7)
    np.testing.assert_allclose(f[12:18], (0.6, -0.1, BLOCK_HALF, 0.1, -0.2, BLOCK_HALF - 0.3), atol=1e-6)
    np.testing.assert_allclose(f[18:20], (np.cos(yaw), np.sin(yaw)), atol=1e-6)
    place = np.array([0.4, 0.2, BLOCK_HALF])
    np.testing.assert_allclose(f[20:23], place - robot[14:17], atol=1e-6)
    np.testing.assert_allclose(f[23:26], place - poses[0, :3], atol=1e-6)
    # The same for a batch, and q and -q give the same orientation code.
    flipped = robot.copy()
    flipped[17:21] *= -1
    batch = np.asarray(pol.features(jnp.asarray(np.stack([robot, flipped])), jnp.asarray(np.stack([poses] * 2)),
                                    jnp.asarray([True, True])))
    np.testing.assert_allclose(batch[0], f, atol=1e-6)
    np.testing.assert_allclose(batch[1], f, atol=1e-6)


def test_csv_reads_back_into_the_build_records():
    """``records_from_columns`` inverts the build's CSV writer (``build.table``) for what the policy sees."""
    env = b.scene_for(b.DatasetConfig().scene_config())
    rng = np.random.default_rng(0)
    T, n = 5, len(env.object_names)
    quat = lambda k: (q := rng.normal(size=(T, k, 4))) / np.linalg.norm(q, axis=-1, keepdims=True)
    robot = rng.normal(size=(T, 23))
    robot[:, 17:21] = quat(1)[:, 0]
    poses = np.concatenate([rng.normal(size=(T, n, 3)), quat(n)], -1)
    k = len(env.obstacle_names)
    rec = dict(robot=robot, poses=poses, action=rng.uniform(-1, 1, (T, 7)), grasped=np.array([0, 1, 1, 0, 1]),
               grasped_object=np.array([-1, 0, 0, -1, 0]), two_finger=np.zeros((T, 1 + k)),
               distance=rng.uniform(0, 1, (T, k)), contact=np.zeros((T, k)), contact_held=np.zeros((T, k)),
               contact_pushed=np.zeros((T, k)), tilt=np.zeros((T, k)), toppled=np.zeros((T, k)),
               displaced=np.zeros((T, k)), h=np.zeros(T), success=np.zeros(T), failure=np.zeros(T))
    rows = b.table(env, rec, T)
    text = io.StringIO()
    csv.writer(text).writerows([b.columns(env), *rows])
    header, *body = list(csv.reader(io.StringIO(text.getvalue())))
    columns = {h: np.asarray([r[j] for r in body], dtype=(str if h == "grasped_object" else float))
               for j, h in enumerate(header)}
    r2, p2, held = pol.records_from_columns(columns)
    np.testing.assert_allclose(r2, robot, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(p2, poses[:, :2], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(held, rec["grasped"] > 0)
    with pytest.raises(ValueError, match="lacks columns"):
        pol.records_from_columns({k: v for k, v in columns.items() if k != "ee_qw"})


@pytest.fixture(scope="module")
def cloned(tmp_path_factory):
    # 8 trajectories are few: which 2 are held out matters (the 200-trajectory clone of
    # docs/DATASET.md has a validation error of 0.09 of the mean action's; this split's is 0.2).
    config = pol.PolicyConfig(hidden_size=64, depth=2, steps=600, batch_size=256, validation_share=0.25, seed=1)
    policy, report = pol.train([SAMPLE], config)
    out = pol.save(policy, tmp_path_factory.mktemp("policy") / "bc")
    return policy, report, out


def test_behaviour_cloning_on_the_sample_beats_the_mean_action(cloned):
    policy, report, _ = cloned
    assert report["train_trajectories"] == 6 and report["validation_trajectories"] == 2
    assert report["final_loss"] < 0.3 * report["first_loss"]
    # The clone explains most of the actions, also on trajectories it did not see.
    assert report["train_mse"] < 0.25 * report["train_mse_mean_action"]
    assert report["validation_mse"] < 0.5 * report["validation_mse_mean_action"]
    a = np.asarray(policy.act(jnp.zeros((3, pol.FEATURE_SIZE))))
    assert a.shape == (3, 7) and np.all(np.abs(a) <= 1)


def test_saved_policy_loads_the_same_and_refuses_damage(cloned, tmp_path):
    policy, _, out = cloned
    loaded = pol.load(out)
    x = np.random.default_rng(1).normal(size=(4, pol.FEATURE_SIZE)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(loaded.act(x)), np.asarray(policy.act(x)))
    assert loaded.sha256 == policy.sha256 and loaded.spec["training"]["pairs"] > 0
    with pytest.raises(FileNotFoundError, match="mjx-hj dataset policy"):
        pol.load(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="not empty"):
        pol.save(policy, out)
    # An altered spec (another feature version), a corrupt one, a missing params folder.
    for name, edit in (("version", lambda s: {**s, "feature_version": 99}), ("kind", lambda s: {**s, "kind": "x"})):
        copy = tmp_path / name
        shutil.copytree(out, copy)
        spec = json.loads((copy / pol.SPEC_FILE).read_text())
        (copy / pol.SPEC_FILE).write_text(json.dumps(edit(spec)))
        with pytest.raises(ValueError, match="features version 99|is corrupt"):
            pol.load(copy)
    copy = tmp_path / "json"
    shutil.copytree(out, copy)
    (copy / pol.SPEC_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="policy.json is corrupt"):
        pol.load(copy)
    # Other weights under the same spec: the recorded hash no longer matches.
    copy = tmp_path / "swapped"
    shutil.copytree(out, copy)
    spec = json.loads((copy / pol.SPEC_FILE).read_text())
    (copy / pol.SPEC_FILE).write_text(json.dumps({**spec, "params_sha256": "0" * 64}))
    with pytest.raises(ValueError, match="recorded hash"):
        pol.load(copy)
    shutil.rmtree(copy / "params")
    with pytest.raises(ValueError, match="incomplete"):
        pol.load(copy)


def test_dataset_config_records_the_policy_and_refuses_a_changed_one(cloned, tmp_path):
    policy, _, out = cloned
    config = b.DatasetConfig(policy=str(out))
    assert config.policy == str(out.resolve()) and config.policy_sha256 == policy.sha256
    assert b.DatasetConfig.from_json(config.as_json()) == config
    # A build recorded with the policy, resumed when the policy's weights are other ones.
    ref = b.DatasetConfig(policy=str(out), policy_sha256="f" * 64).policy_ref()
    with pytest.raises(ValueError, match="changed since the build recorded it"):
        ref.policy()
    with pytest.raises(ValueError, match="without a policy directory"):
        b.DatasetConfig(policy_sha256="f" * 64)
    with pytest.raises(FileNotFoundError, match="no policy at"):
        b.DatasetConfig(policy=str(tmp_path / "missing"))
    # Builds made before the trained nominal existed read as scripted.
    old = {k: v for k, v in config.as_json().items() if k not in ("policy", "policy_sha256")}
    assert b.DatasetConfig.from_json(old).policy_ref() is None


def test_policy_cli_trains_and_reports(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["dataset", "policy", "--data", str(SAMPLE), "--out", str(out), "--steps", "50",
                 "--hidden-size", "32", "--depth", "1"]) == 0
    printed = capsys.readouterr().out
    assert "pairs from 7 trajectories" in printed and "validation" in printed
    assert pol.load(out).spec["hidden_size"] == 32
    assert main(["dataset", "policy", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "q")]) == 2
    assert "dataset.json is missing" in capsys.readouterr().err


def test_shipped_policy_loads_and_reproduces_the_sample():
    """checkpoints/dataset_policy (docs/DATASET.md: cloned from the 200 trajectories of seeds 0-3)."""
    shipped = pol.load(Path(__file__).resolve().parents[1] / "checkpoints" / "dataset_policy")
    assert shipped.spec["training"]["validation_mse"] < 0.1 * shipped.spec["training"]["validation_mse_mean_action"]
    from mjx_hj import dataset

    ds = dataset.open(SAMPLE)
    x, y = pol.behaviour_pairs([ds[i].columns for i in range(len(ds))])
    error = float(np.mean((np.asarray(shipped.act(jnp.asarray(x))) - y) ** 2))
    assert error < 0.15 * float(np.mean((y - y.mean(0)) ** 2))
