"""A student distilled on ``gt`` latents is a GT filter (``mjx-hj as-gt``, trained.as_gt_filter):
converted, it decides on the env's observation as it did on the gt encoder's pooled latents."""

from __future__ import annotations

import dataclasses

import mjx_hj  # noqa: F401  (sets XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj import envs, safety_filter
from mjx_hj.cli import main
from mjx_hj.trained import FilterSpec, TrainedFilter, VLSpec, as_gt_filter, init_params
from mjx_hj.vl.encoders import make_encoder
from mjx_hj.vl.pooling import mean_pool


def student(env, **vl_changes) -> TrainedFilter:
    """A General filter shaped as `mjx-hj train --obs vl` saves one on gt latents (fresh weights)."""
    vl = VLSpec(encoder="gt", encoder_id="gt", encoder_weights_hash="none", pooling="mean", image_size=224,
                multisamples=0, views=("agentview", "wristview"), token_dim=env.observation_size, num_tokens=1)
    vl = dataclasses.replace(vl, **vl_changes)
    spec = FilterSpec(obs_size=vl.pooled_width, action_size=env.action_size, hidden_size=32, depth=2,
                      task="safe_wipe", obs_mode="vl", kind="general", n_filters=1,
                      vocabulary=tuple(env.vocabulary), storage_dtype="float16", vl=vl)
    actor, critic = init_params(spec, jax.random.key(0))
    return TrainedFilter(actor, critic, spec)


def test_the_converted_student_decides_on_the_observation_as_on_its_latents(tmp_path):
    env = envs.make("safe_wipe")
    vl_student = student(env)
    vl_student.save(tmp_path / "student")
    assert main(["as-gt", "--ckpt", str(tmp_path / "student"), "--out", str(tmp_path / "gt")]) == 0
    gt = safety_filter.load(str(tmp_path / "gt"))  # verified against its recorded hash
    assert (gt.spec.obs_mode, gt.spec.vl, gt.spec.kind) == ("gt", None, "general")
    stored = safety_filter.load(str(tmp_path / "student"))
    # Real observations (every constraint code of the task) through the gt encoder and mean pooling.
    codes = jnp.asarray(env.config.constraint_sets, jnp.float32)
    obs = jax.vmap(env.reset_with_constraint)(jax.random.split(jax.random.key(1), codes.shape[0]), codes).obs
    latents = make_encoder("gt", observation_size=env.observation_size).encode(None, None, np.asarray(obs))
    z = mean_pool(jnp.asarray(latents.tokens), jnp.asarray(latents.mask))
    actions = jax.random.uniform(jax.random.key(2), (obs.shape[0], env.action_size), minval=-1, maxval=1)
    np.testing.assert_allclose(np.asarray(gt.q(obs, actions)), np.asarray(stored.q(z, actions)), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(gt.mean_action(obs)), np.asarray(stored.mean_action(z)), rtol=0, atol=1e-6)
    assert gt.spec.params_sha256 == stored.spec.params_sha256  # the same weights, re-labelled


def test_only_a_gt_encoder_student_converts(tmp_path, capsys):
    env = envs.make("safe_wipe")
    with pytest.raises(ValueError, match=r"encoder 'default', pooling 'mean', 1 tokens"):
        as_gt_filter(student(env, encoder="default", encoder_id="mjx-hj-default-v1"))
    converted = as_gt_filter(student(env))
    with pytest.raises(ValueError, match=r"already a gt filter"):
        as_gt_filter(converted)
    assert main(["as-gt", "--ckpt", str(tmp_path / "missing"), "--out", str(tmp_path / "out")]) == 2
    assert "missing" in capsys.readouterr().err
