"""mjx_hj.vl.latents: latent dataset builds (Safe Grab at 32x32, 4 envs x 4 steps, 2 shards).

One compiled behaviour segment (real MJX physics with the shipped GT filter) is shared by every
build here (module-scoped), and views render in this process (workers 0), so the file pays
one Safe Grab compile. The interrupted build is a real interruption inside the second shard
(the progress callback raises while its temp files are half written), then resumed.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys

import mjx_hj  # noqa: F401  (sets XLA flags before jax)
import numpy as np
import pytest

from mjx_hj.cli import main
from mjx_hj.vl.latents import (METADATA, LatentBuildConfig, build_latents, open_latents,
                               shard_name)

SMALL = dict(task="safe_grab", transitions=32, shard_size=16, num_envs=4, steps=4, image_size=32)


def npy_files(directory) -> dict[str, bytes]:
    out = {}
    for shard in sorted(p for p in os.listdir(directory) if p.startswith("shard_")):
        for name in sorted(os.listdir(os.path.join(directory, shard))):
            with open(os.path.join(directory, shard, name), "rb") as f:
                out[f"{shard}/{name}"] = f.read()
    return out


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("latents") / "whole"
    report = build_latents(LatentBuildConfig(**SMALL), out, workers=0)
    return out, report


def test_shards_shapes_and_dtypes(built):
    out, report = built
    data = open_latents(out)
    assert len(data) == 32 and len(data.shards) == 2
    shard = data.shard(0)
    obs_size = shard["obs"].shape[1]
    assert shard["latent"].shape == (16, obs_size) and shard["latent"].dtype == np.float16
    for name in ("obs", "action", "a_nom", "h", "next_h", "done", "truncated", "flags"):
        assert shard[name].dtype == np.float16, name
        assert len(shard[name]) == 16
    assert shard["action"].shape == (16, 7) and shard["flags"].shape == (16, 4)
    assert shard["next_index"].dtype == np.int64
    # gt: the latent is the GT observation (mean of one token)
    np.testing.assert_array_equal(shard["latent"], shard["obs"])
    assert np.all(np.abs(shard["action"].astype(np.float32)) <= 1.0)
    # the two shards come from different keys
    assert not np.array_equal(data.shard(0)["obs"], data.shard(1)["obs"])
    assert report.built_rows == 32 and all(not s.skipped for s in report.shards)


def test_next_index_follows_done_and_segments(built):
    out, _ = built
    data = open_latents(out)
    for i in range(2):
        s = data.shard(i)
        nxt, done = s["next_index"], s["done"]
        rows = np.arange(16)
        last_step = rows >= 12  # t == steps - 1 (row t * num_envs + e)
        assert np.all(nxt[last_step | (done > 0.5)] == -1)
        linked = nxt >= 0
        assert np.all(nxt[linked] == rows[linked] + 4)  # same env, next step
        assert np.all(linked == (~last_step & (done <= 0.5)))
        # the next row's state is the step's result: its h is the row's next_h
        np.testing.assert_array_equal(s["h"][nxt[linked]], s["next_h"][linked])
    whole = data.arrays()
    assert np.all(whole["next_index"][16:][whole["next_index"][16:] >= 0] >= 16)


def test_metadata_complete(built):
    out, _ = built
    meta = json.loads((out / METADATA).read_text())
    assert meta["encoder"]["encoder_id"] == "gt" and meta["encoder"]["weights_hash"] == "none"
    assert meta["render"]["size"] == [32, 32] and meta["render"]["cameras"] == ["agentview", "wristview"]
    assert meta["render"]["multisamples"] == 0 and meta["render"]["gl_backend"]
    assert meta["seeds"]["seed"] == 0 and "fold_in" in meta["seeds"]["segment_key"]
    assert meta["behaviour"]["mixture"] == "shipped" and meta["behaviour"]["filter_params_sha256"]
    assert meta["config"]["num_envs"] == 4 and meta["pooling"] == "mean"
    assert [s["name"] for s in meta["shards"]] == [shard_name(0), shard_name(1)]
    assert all(len(s["sha256"]) == 64 for s in meta["shards"])
    assert meta["transitions_written"] == 32
    per = meta["bytes_per_transition"]
    assert per["pooled"] == per["rest"] + 2 * 57 and per["this"] == per["pooled"]


# A build process that dies abruptly (SIGKILL: no exception handlers, no clean-up) in the middle
# of its second shard. It compiles the same behaviour as the `built` fixture, so in a test
# session it loads the compiled program from the session's XLA cache (tests/conftest.py).
KILLED_BUILD = """
import os, signal, sys
import mjx_hj
from mjx_hj.vl.latents import LatentBuildConfig, build_latents

def die(event, info):
    if event == "chunk" and info["shard"] == 1:
        os.kill(os.getpid(), signal.SIGKILL)

build_latents(LatentBuildConfig(**{small!r}), sys.argv[1], workers=0, progress=die)
"""


@pytest.mark.heavy  # a subprocess recompiles the build; test_cli_builds_and_resumes covers resume
def test_killed_build_resumes_to_the_same_files(built, tmp_path):
    whole, _ = built
    out = tmp_path / "resumed"
    done = subprocess.run([sys.executable, "-c", KILLED_BUILD.format(small=SMALL), str(out)],
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == -signal.SIGKILL, done.stderr[-2000:]
    assert (out / shard_name(0)).is_dir() and (out / (shard_name(1) + ".tmp")).is_dir()
    assert not (out / shard_name(1)).exists()
    first = os.stat(out / shard_name(0) / "obs.npy")
    report = build_latents(LatentBuildConfig(**SMALL), out, workers=0)
    assert [s.skipped for s in report.shards] == [True, False]
    assert not (out / (shard_name(1) + ".tmp")).exists()
    again = os.stat(out / shard_name(0) / "obs.npy")
    assert (again.st_ino, again.st_mtime_ns) == (first.st_ino, first.st_mtime_ns)  # not rewritten
    assert npy_files(out) == npy_files(whole)  # bitwise the uninterrupted build
    shards = lambda d: json.loads((d / METADATA).read_text())["shards"]  # noqa: E731
    assert [s["sha256"] for s in shards(out)] == [s["sha256"] for s in shards(whole)]
    # a finished build run again rewrites nothing
    report = build_latents(LatentBuildConfig(**SMALL), out, workers=0)
    assert all(s.skipped for s in report.shards)


def test_config_mismatch_and_corrupt_shard_are_clear_errors(built, tmp_path):
    whole, _ = built
    with pytest.raises(ValueError, match="seed: existing 0, asked 1"):
        build_latents(LatentBuildConfig(**{**SMALL, "seed": 1}), whole, workers=0)
    copy = tmp_path / "copy"
    shutil.copytree(whole, copy)
    path = copy / shard_name(1) / "action.npy"
    raw = bytearray(path.read_bytes())
    raw[-1] ^= 1
    path.write_bytes(bytes(raw))
    with pytest.raises(OSError, match="do not match"):
        build_latents(LatentBuildConfig(**SMALL), copy, workers=0)


def test_a_build_from_before_the_newer_fields_resumes_and_they_are_checked(built, tmp_path):
    whole, _ = built
    copy = tmp_path / "old"
    shutil.copytree(whole, copy)
    meta = json.loads((copy / METADATA).read_text())
    for name in ("behaviour_filter", "exploration_noise_spread"):  # what older builds recorded
        del meta["identity"][name]
    (copy / METADATA).write_text(json.dumps(meta))
    report = build_latents(LatentBuildConfig(**SMALL), copy, workers=0)  # made with their defaults
    assert all(s.skipped for s in report.shards)
    with pytest.raises(ValueError, match="exploration_noise_spread: existing 0.0, asked 1.0"):
        build_latents(LatentBuildConfig(**{**SMALL, "exploration_noise_spread": 1.0}), copy, workers=0)
    with pytest.raises(ValueError, match="exploration_noise_spread"):
        LatentBuildConfig(**{**SMALL, "exploration_noise_spread": 1.5})


def test_hf_tokens_and_pooled(built, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    from test_vl_encoders import build_tiny

    from mjx_hj.vl import mean_pool, modality_pool

    whole, _ = built
    model = build_tiny("siglip", str(tmp_path / "siglip"))
    one = {**SMALL, "transitions": 16, "encoder": f"hf:{model}"}
    tokens = build_latents(LatentBuildConfig(**one, pooling="tokens"), tmp_path / "tokens", workers=0)
    build_latents(LatentBuildConfig(**one, pooling="mean"), tmp_path / "pooled", workers=0)
    modality = build_latents(LatentBuildConfig(**one, pooling="modality"), tmp_path / "modality", workers=0)
    t, p = open_latents(tmp_path / "tokens").arrays(), open_latents(tmp_path / "pooled").arrays()
    meta = tokens.metadata
    num_tokens, dim = meta["encoder"]["num_tokens"], meta["encoder"]["token_dim"]
    assert (num_tokens, dim) == (2 * 16 + 64, 32)
    assert t["latent"].shape == (16, num_tokens, dim) and t["latent"].dtype == np.float16
    assert t["latent_mask"].dtype == np.bool_ and t["latent_mask"][:, :32].all()
    assert p["latent"].shape == (16, dim) and p["latent"].dtype == np.float16
    assert np.all(np.isfinite(p["latent"]))
    expected = np.asarray(mean_pool(t["latent"].astype(np.float32), t["latent_mask"]))
    np.testing.assert_allclose(p["latent"].astype(np.float32), expected, atol=2e-2, rtol=1e-2)
    # the same behaviour and seeds as the gt build: the same transitions
    np.testing.assert_array_equal(t["obs"], open_latents(whole).shard(0)["obs"])
    per = meta["bytes_per_transition"]
    assert per["tokens"] - per["pooled"] == 2 * num_tokens * dim + num_tokens - 2 * dim
    # modality: a mean per recorded segment (image, text) of the same tokens
    assert modality.metadata["encoder"]["segments"] == meta["encoder"]["segments"] == [["image", 32], ["text", 64]]
    m = open_latents(tmp_path / "modality").arrays()["latent"]
    assert m.shape == (16, 2 * dim) and modality.metadata["bytes_per_transition"]["this"] == per["pooled"] + 2 * dim
    expected = np.asarray(modality_pool(t["latent"].astype(np.float32), t["latent_mask"], [32, 64]))
    np.testing.assert_allclose(m.astype(np.float32), expected, atol=2e-2, rtol=1e-2)
    assert meta["encoder"]["weights_hash"] != "none" and meta["encoder"]["encoder_id"] == "hf:siglip:siglip"
    assert meta["robot_state"].startswith("obs[:23]")


@pytest.mark.parametrize("option, message", [
    (["--pooling", "attention"], "pooling='attention' is not one of ['mean', 'modality', 'tokens']"),
    (["--task", "nowhere"], "unknown task 'nowhere'"),
    (["--transitions", "0"], "transitions=0 is outside"),
    (["--colors", "red", "blue", "green"], "unknown config field(s) ['colors'] for 'safe_grab'; accepted: ["),
    (["--task", "stack_blocks_3", "--colors", "red", "blue"], "stack_blocks_3 has 3 blocks"),
    (["--task", "stack_blocks_3", "--colors", "red", "blue", "mauve"], "unknown colour 'mauve'; accepted colours: ["),
])
def test_cli_one_line_errors(tmp_path, capsys, option, message):
    assert main(["latents", "--out", str(tmp_path / "x"), *option]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mjx-hj latents: error: ") and message in err and "\n" not in err
    assert not (tmp_path / "x").exists()


def test_cli_builds_and_resumes(built, tmp_path, capsys):
    whole, _ = built
    out = tmp_path / "cli"
    args = ["latents", "--task", "safe_grab", "--encoder", "gt", "--transitions", "16", "--shard-size", "16",
            "--num-envs", "4", "--steps", "4", "--size", "32", "--workers", "0", "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[0].startswith("started in ") and printed[1].startswith("shard 1/1: 16 transitions")
    assert "physics" in printed[-1] and "render" in printed[-1] and "encode" in printed[-1]
    assert "bytes/transition 280 (mean; mean 280, modality 280, tokens 281)" in printed[-1]
    assert npy_files(out)[f"{shard_name(0)}/obs.npy"] == npy_files(whole)[f"{shard_name(0)}/obs.npy"]
    assert main(args) == 0
    assert "(1 kept from before)" in capsys.readouterr().out


def test_a_build_of_other_colours_shows_and_names_them_and_keeps_the_slot_codes():
    """``colors`` changes the looks and the text of every scene, not the task: the env the build
    renders has the given colours in its model and its constraint text, the slot codes (the GT
    observation's layout, so the GT teacher) are the task's, and the identity records them."""
    from mjx_hj.envs import make
    from mjx_hj.envs.objects import COLORS

    config = LatentBuildConfig(**{**SMALL, "task": "stack_blocks_3", "colors": ["orange", "cyan", "green"]})
    env, task = config.make_env(), make("stack_blocks_3")
    code = np.array([0.0, 1.0, 0.0])  # slot 1
    assert env.constraint_text(code) == "grasp the cyan cube"
    assert task.constraint_text(code) == "grasp the blue cube"

    def drawn(model, colour):
        return bool(np.isclose(model.geom_rgba, COLORS[colour], atol=1e-6).all(axis=1).any())

    assert drawn(env.mj_model, "cyan") and not drawn(env.mj_model, "blue")
    assert drawn(task.mj_model, "blue") and not drawn(task.mj_model, "cyan")
    assert (env.observation_size, env.constraint_size) == (task.observation_size, task.constraint_size)
    assert config.identity()["colors"] == ["orange", "cyan", "green"]
    assert LatentBuildConfig(**SMALL).identity()["colors"] == []  # the task's own (older builds: the same)
