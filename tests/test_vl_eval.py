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


# ---- VL Single sets: each filter reads its own constraint -----------------------------------------

SHIPPED_SINGLE = ROOT / "checkpoints" / "safe_grab" / "single"
# one atomic and three compound constraints (milk box, wine bottle, black book)
CODES = np.asarray([[0, 1, 0], [1, 1, 0], [0, 1, 1], [1, 0, 1]], np.float32)


def test_vl_single_set_on_the_gt_encoder_acts_as_the_gt_single_set(env):
    """On the gt encoder (one token: the GT observation) filter k's own input is the observation
    with one_hot(k) as its constraint, which is what the GT composition feeds filter k; so the
    shipped GT Single set relabelled as VL must act exactly as the GT set, on compound
    constraints too. epsilon 1 makes every active filter trigger, so the lowest Q picks the
    acting filter and its own view samples the safe action: a member fed another's view shows."""
    import jax

    single = load(SHIPPED_SINGLE, kind="single")
    vl = as_vl(single)
    keys = jax.random.split(jax.random.PRNGKey(3), len(CODES))
    state = jax.jit(jax.vmap(env.reset_with_constraint))(keys, CODES)
    with VLObserver.for_filter(env, vl) as observer:
        assert observer.single_members == 3
        inputs = observer(state)
    obs = np.asarray(state.obs)
    k_count, d = CODES.shape[1], obs.shape[1]
    assert inputs.shape == (len(CODES), k_count * d + k_count)
    for k in range(k_count):
        np.testing.assert_array_equal(inputs[:, k * d:(k + 1) * d], safety.single_filter_observation(obs, k, k_count))
    np.testing.assert_array_equal(inputs[:, -k_count:], CODES)
    config = dataclasses.replace(protocols.filter_config("safe_grab", "sampling"), epsilon=1.0)
    a_nom = np.tile(np.asarray([0.0, 0.0, -1.0, 0, 0, 0, 0], np.float32), (len(CODES), 1))
    gt = safety.from_trained(single, config).batch(obs, a_nom, keys)
    out = safety.from_trained(vl, config).batch(inputs, a_nom, keys)
    assert np.asarray(gt.intervened).all()
    for field in ("action", "q_nominal", "acting_filter", "intervened"):
        np.testing.assert_array_equal(np.asarray(getattr(out, field)), np.asarray(getattr(gt, field)))
    assert len(set(np.asarray(gt.acting_filter).tolist())) > 1  # more than one member acted
    with pytest.raises(ValueError, match=r"has 174 entries \(\[z_0 .. z_2, code\]\), got 57"):
        safety.from_trained(vl, config)(obs[0], a_nom[0], keys[0])
    with pytest.raises(ValueError, match="takes pooled latents"):
        safety.from_trained(as_vl(single, pooling="attention"), config)
    with pytest.raises(ValueError, match="a VL Single set of 2 filters for safe_grab, whose constraints have 3 slots"):
        VLObserver(env, "gt", single_members=2)


@pytest.mark.slow
def test_vl_single_inputs_change_only_the_text_for_the_default_encoder(env):
    """Default encoder, modality pooling: filter k's input is the row's views and state with
    filter k's constraint as the text, so the image and state segments are every filter's and the
    row's own (General) ones, the text segment differs between filters, and the filter of the
    row's own atomic constraint reads exactly what a General filter reads."""
    import jax

    codes = CODES[:1]  # the wine bottle alone
    state = jax.jit(jax.vmap(env.reset_with_constraint))(jax.random.split(jax.random.PRNGKey(5), 1), codes)
    with VLObserver(env, "default", "modality", image_size=64) as general, \
            VLObserver(env, "default", "modality", image_size=64, single_members=3) as members:
        z = general(state)
        inputs = members(state)
    d = z.shape[1]
    images, text = slice(0, 128), slice(128, 256)  # the default encoder's modality segments (128 wide each)
    np.testing.assert_array_equal(inputs[:, d:2 * d], z)  # filter 1 guards the wine bottle: the row's own
    for k in (0, 2):
        own = inputs[:, k * d:(k + 1) * d]
        np.testing.assert_array_equal(own[:, images], z[:, images])
        np.testing.assert_array_equal(own[:, 256:], z[:, 256:])  # the robot state's segment
        assert not np.allclose(own[:, text], z[:, text])


# ---- demo and bench ---------------------------------------------------------------------------

def test_demo_obs_vl_without_a_vl_filter_says_how_to_make_one(tmp_path, capsys):
    missing = tmp_path / "vl_general"
    assert main(["demo", "--obs", "vl", "--checkpoint", str(missing), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "no VL filter at" in err and str(missing) in err and "mjx-hj latents" in err, err
    assert not (tmp_path / "out").exists()
