"""VL filters evaluated with live observations (mjx_hj.vl.observe + mjx_hj.eval.vl_rollout) on Safe Grab, CPU.

Every rollout test shares one env (``make("safe_grab")``), one batch of 2 scenes and filters of
the shipped General filter's shapes, so the file pays one compile of the VL step and one of the
GT rollout. The VL filters are real ``TrainedFilter``s: the shipped
GT filter's networks relabelled as a VL filter on the ``gt`` encoder, whose one token is the GT
observation, so its mean-pooled ``z`` is the observation itself and the VL loop must give the
jitted GT loop's episodes exactly.
"""

from __future__ import annotations

import dataclasses
import types
from pathlib import Path

import mjx_hj  # noqa: F401  (XLA flags before jax)
import numpy as np
import pytest

from mjx_hj import safety_filter as safety
from mjx_hj.cli import main
from mjx_hj.envs import make
from mjx_hj.envs.render import FILTER_VIEWS
from mjx_hj.eval import protocols
from mjx_hj.trained import TrainedFilter, VLSpec, load
from mjx_hj.vl.observe import VLObserver

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "checkpoints" / "safe_grab" / "general"
SCENES = 2


def gt_vl_spec(obs_size: int, **changes) -> VLSpec:
    fields = dict(encoder="gt", encoder_id="gt", encoder_weights_hash="none", pooling="mean", image_size=224,
                  multisamples=0, views=FILTER_VIEWS, token_dim=obs_size, num_tokens=1)
    return VLSpec(**{**fields, **changes})


def as_vl(trained: TrainedFilter, actor=None, critic=None, **vl_changes) -> TrainedFilter:
    """``trained``'s networks (or fresh ones) as a VL filter on the gt encoder."""
    spec = dataclasses.replace(trained.spec, obs_mode="vl", vl=gt_vl_spec(trained.spec.obs_size, **vl_changes),
                               params_sha256=None)
    return TrainedFilter(trained.actor_params if actor is None else actor,
                         trained.critic_params if critic is None else critic, spec)


@pytest.fixture(scope="module")
def shipped():
    return load(SHIPPED)


@pytest.fixture(scope="module")
def env():
    return make("safe_grab")


def vl_eval(env, trained, scenes=SCENES, protocol="main"):
    config = protocols.filter_config("safe_grab", "sampling")
    with VLObserver.for_filter(env, trained) as observer:
        return protocols.evaluate_protocol(env, safety.from_trained(trained, config), protocol,
                                           scenes=scenes, observer=observer)


# ---- bad input: before any rollout ----------------------------------------------------------

def test_gt_checkpoint_with_obs_vl_and_vl_with_obs_gt_are_clear_errors(tmp_path, capsys, shipped):
    assert main(["eval", "--task", "safe_grab", "--obs", "vl", "--checkpoint", str(SHIPPED),
                 "--scenes", "1", "--out", str(tmp_path / "a")]) == 2
    assert "observation mode 'gt', not 'vl' (pass --obs gt" in capsys.readouterr().err
    path = tmp_path / "vl_filter"
    as_vl(shipped).save(path)
    assert main(["eval", "--task", "safe_grab", "--obs", "gt", "--checkpoint", str(path),
                 "--scenes", "1", "--out", str(tmp_path / "b")]) == 2
    assert "observation mode 'vl', not 'gt' (pass --obs vl" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.parametrize("changes, message", [
    (dict(encoder_weights_hash="0" * 64), "encoder_weights_hash: filter '0000"),
    (dict(encoder_id="siglip-x"), "encoder_id: filter 'siglip-x', given 'gt'"),
    (dict(encoder="hf:/no/such/encoder", encoder_id="siglip-x"), "encoder 'hf:/no/such/encoder' (siglip-x) is not available"),
    (dict(pooling="attention"), "parameters do not match spec.json"),  # the spec implies pooling layers
])
def test_encoder_mismatch_or_missing_is_a_clear_error(tmp_path, capsys, shipped, changes, message):
    path = tmp_path / "vl_filter"
    as_vl(shipped, **changes).save(path)
    assert main(["eval", "--task", "safe_grab", "--obs", "vl", "--checkpoint", str(path),
                 "--scenes", "1", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not (tmp_path / "run").exists()


def test_for_filter_refuses_gt_filters(env, shipped):
    with pytest.raises(ValueError, match="takes a VL filter"):
        VLObserver.for_filter(env, shipped)


# ---- rollouts ---------------------------------------------------------------------------------

@pytest.mark.slow
def test_vl_loop_on_the_gt_encoder_equals_the_gt_rollout(env, shipped):
    config = protocols.filter_config("safe_grab", "sampling")
    gt = protocols.evaluate_protocol(env, safety.from_trained(shipped, config), scenes=SCENES)
    vl = vl_eval(env, as_vl(shipped))
    assert vl.metrics == gt.metrics
    again = vl_eval(env, as_vl(shipped))  # determinism: same seed, same steps and metrics
    assert again.metrics == vl.metrics
    for a, b in zip(vl.result.records, again.result.records):
        np.testing.assert_array_equal(a.h, b.h)
        np.testing.assert_array_equal(a.intervened, b.intervened)
    assert gt.metrics["IR"] > 0  # the filter acted: the comparison covers its interventions
    traj_gt, traj_vl = gt.result.trajectory, vl.result.trajectory
    assert np.asarray(traj_vl.valid).shape == np.asarray(traj_gt.valid).shape
    # The same steps; not bit for bit: the physics compiled alone (VL: one jitted step) and inside
    # the GT loop's scan round differently (measured: h within 1.1e-5 m over 120 steps).
    for a, b in zip(gt.result.records, vl.result.records):
        assert len(a.h) == len(b.h)
        np.testing.assert_allclose(b.h, a.h, rtol=0, atol=1e-4)
        np.testing.assert_array_equal(b.intervened, a.intervened)
        for k in a.info:
            np.testing.assert_allclose(b.info[k], a.info[k], rtol=0, atol=1e-4)
    valid = np.asarray(traj_gt.valid)
    np.testing.assert_allclose(np.asarray(traj_vl.q_nominal)[valid], np.asarray(traj_gt.q_nominal)[valid],
                               rtol=1e-3, atol=1e-4)


# ---- one definition: deployment observations equal the latents training reads ------------------

@pytest.mark.slow
def test_observer_equals_the_latent_build_on_the_same_states(tmp_path):
    from mjx_hj.vl import latents

    # The behaviour of tests/test_latents.py's builds (4 envs x 4 steps, shipped recoveries):
    # one compile serves both files in a test session.
    config = latents.LatentBuildConfig(task="safe_grab", encoder="default", transitions=16, shard_size=16,
                                       num_envs=4, steps=4, image_size=64, encode_batch=8)
    build_env = make("safe_grab")
    latents.build_latents(config, tmp_path / "latents", workers=0)
    stored = latents.open_latents(tmp_path / "latents").shard(0)
    # the same rows again (the build's segment 0 of shard 0), as states with a leading batch axis
    rows = latents.behaviour_for(build_env, config).segment(latents.segment_key(config.seed, 0, 0))
    flat = {k: v.reshape(config.segment_size, *v.shape[2:]) for k, v in rows.items()}
    np.testing.assert_array_equal(flat["obs"].astype(np.float16), stored["obs"])
    states = types.SimpleNamespace(**{k: flat[k] for k in
                                      ("obs", "qpos", "qvel", "act", "mocap_pos", "mocap_quat", "time")})
    with VLObserver(build_env, "default", "mean", image_size=64, multisamples=config.multisamples) as observer:
        z = observer(states)
        assert observer.vl_spec().encoder_id == "mjx-hj-default-v1" and observer.vl_spec().token_dim == 128
    assert z.shape == (16, 128) and z.dtype == np.float32 and np.isfinite(z).all()
    np.testing.assert_array_equal(z.astype(np.float16), stored["latent"])
    assert not np.allclose(z[0], z[-1])  # different states, different observations


# ---- demo and bench ---------------------------------------------------------------------------

def test_demo_obs_vl_without_a_vl_filter_says_how_to_make_one(tmp_path, capsys):
    missing = tmp_path / "vl_general"
    assert main(["demo", "--obs", "vl", "--checkpoint", str(missing), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "no VL filter at" in err and str(missing) in err and "mjx-hj latents" in err, err
    assert not (tmp_path / "out").exists()
