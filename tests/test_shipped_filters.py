"""The filters that ship with the repo load, fit the code's tasks, and work (issue 5)."""

import mjx_hj  # noqa: F401

import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from mjx_hj import safety_filter as safety
from mjx_hj import shipped, trained
from mjx_hj.envs import make
from mjx_hj.train.config import TrainConfig

CHECKPOINTS = shipped.ROOT
SHIPPED = [(p.parent.name, p.name) for p in shipped.filters()]
BUDGET_MB = 80  # issue 13: all shipped weights together (GT and VL filters, the encoder); issue 5 had 25


def first_grasps(traj) -> list:
    """Per episode of a Stack Blocks rollout: whether its first grasp was the named block (None:
    no grasp)."""
    import jax
    import numpy as np

    info = jax.device_get(traj.info)
    grasped, correct = info["new_grasp"] > 0, info["new_grasp_correct"] > 0
    return [bool(correct[e][np.argmax(grasped[e])]) if grasped[e].any() else None for e in range(grasped.shape[0])]


def test_the_safe_grab_general_filter_ships_and_all_fit_the_budget():
    assert ("safe_grab", "general") in SHIPPED
    total = sum(f.stat().st_size for f in CHECKPOINTS.rglob("*") if f.is_file())
    assert total < BUDGET_MB * 2**20, f"{total / 2**20:.1f} MB"


@pytest.mark.parametrize("task,kind", SHIPPED)
def test_shipped_filter_loads_and_matches_the_task(task, kind):
    # (The shipped filters were saved on a GPU: loading them here is also the regression test
    # for restoring onto this process's device, mjx_hj.trained.load.)
    path = CHECKPOINTS / task / kind
    vl = kind.startswith(shipped.VL_PREFIX)
    obs_mode, kind = ("vl", kind.removeprefix(shipped.VL_PREFIX)) if vl else ("gt", kind)
    with warnings.catch_warnings():  # the params match the hash recorded in spec.json
        warnings.simplefilter("error", trained.UnverifiedFilterWarning)
        loaded = safety.load(str(path))
    env = make(task)
    spec = loaded.spec
    assert spec.params_sha256 is not None
    assert (spec.task, spec.kind, spec.obs_mode) == (task, kind, obs_mode)
    assert spec.obs_size == (env.observation_size if obs_mode == "gt" else spec.vl.pooled_width)
    assert spec.action_size == env.action_size
    assert tuple(spec.vocabulary) == tuple(env.vocabulary)
    assert spec.n_filters == (1 if kind == "general" else env.constraint_size)
    # The training config is one this code accepts, for this task and kind.
    config = json.loads((path / "config.json").read_text())
    config.pop("offline", None)  # a VL filter's record of its latents (train/offline.py)
    config = TrainConfig.from_dict(config)
    assert (config.task, config.filter_kind) == (task, kind)
    assert (config.hidden_size, config.depth) == (spec.hidden_size, spec.depth)
    assert (path / "training").is_dir()
    # Trained under the task's current rules: what the filter steers and which HJ value it learned.
    assert spec.passthrough_dims == tuple(env.filter_passthrough)
    assert spec.objective == env.hj_objective


def test_short_demo_run_and_the_filter_collides_less_than_the_nominal(tmp_path, capsys):
    """The README's main job on 4 of the fixed scenes: table, video, and the shipped filter's
    collision rate below the nominal's (a behaviour test on a fixed subset)."""
    from mjx_hj.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--scenes", "4", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| Nominal |" in printed and "General / Sampling" in printed
    rows = {r["filter"]: r for r in json.loads((out / "results.json").read_text())["rows"]}
    assert rows["nominal"]["CR"] > 0.5  # the nominal runs into designated objects ...
    assert rows["general"]["CR"] < rows["nominal"]["CR"]  # ... the filter keeps it off more often
    (video,) = out.glob("demo_scene*.mp4")
    assert video.stat().st_size > 10_000


def test_demo_refuses_a_missing_checkpoint(tmp_path, capsys):
    from mjx_hj.cli import main

    assert main(["demo", "--ckpt", str(tmp_path / "nothing"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no filter at" in err[0]
    assert not (tmp_path / "out").exists()


def test_shipped_stack_blocks_filter_grasps_the_target_where_the_nominal_grasps_the_wrong_block():
    """Stack Blocks-3 on 4 fixed scenes, first 100 steps: the nominal reaches for the nearest
    block, which reset makes a wrong one; the shipped General filter steers it to the target."""
    from mjx_hj.eval import FilteredPolicy, NominalPolicy, rollout, scene_keys

    env = make("stack_blocks_3")
    keys = scene_keys(n=4)
    policy = FilteredPolicy(env, safety.from_trained(safety.load(str(CHECKPOINTS / "stack_blocks_3" / "general"))))

    nominal = first_grasps(rollout(env, NominalPolicy(env), keys, steps=100))
    filtered = first_grasps(rollout(env, policy, keys, steps=100))
    assert nominal == [False] * 4, nominal
    assert sum(g is True for g in filtered) >= 3 and False not in filtered, filtered


def test_shipped_stack_blocks_4_filter_reaches_the_target_with_its_preset_fallback():
    """Stack Blocks-4 on 4 fixed scenes, first 70 steps: with its preset (fallback best_q) the
    shipped General filter's first grasp is the named block in at least 3; with the paper's
    actor-mean fallback the same critic and actor grasp nothing by then (the actor barely moves)."""
    import dataclasses

    from mjx_hj.eval import FilteredPolicy, rollout, scene_keys

    env = make("stack_blocks_4")
    keys = scene_keys(n=4)
    preset = safety.preset("stack_blocks_4")
    assert preset.fallback == "best_q"
    shipped = safety.load(str(CHECKPOINTS / "stack_blocks_4" / "general"))

    def filtered(config):
        return first_grasps(rollout(env, FilteredPolicy(env, safety.from_trained(shipped, config)), keys, steps=70))

    with_preset = filtered(preset)
    assert sum(g is True for g in with_preset) >= 3 and False not in with_preset, with_preset
    paper = filtered(dataclasses.replace(preset, fallback="actor_mean"))
    assert paper.count(None) >= 3, paper


def test_every_shipped_filter_records_its_params_hash():
    """scripts/hash_shipped_filters.py --check: each spec.json's hash matches the stored params
    (what the script wrote; it never rewrites the params files)."""
    script = Path(__file__).resolve().parents[1] / "scripts" / "hash_shipped_filters.py"
    done = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.count(": verified") == len(SHIPPED), done.stdout


@pytest.mark.heavy  # the VL loop is checked against the GT rollout in test_vl_eval
@pytest.mark.slow
def test_shipped_vl_filter_collides_less_than_the_nominal(tmp_path, capsys):
    """`mjx-hj demo --obs vl` on 2 of the fixed scenes: the shipped VL Safe Grab filter, seeing
    only its two rendered views, the constraint text and the robot state, collides less than
    the nominal (which runs into the named object in these scenes)."""
    from mjx_hj.cli import main

    out = tmp_path / "demo_vl"
    assert main(["demo", "--obs", "vl", "--scenes", "2", "--no-video", "--out", str(out)]) == 0
    rows = {r["filter"]: r for r in json.loads((out / "results.json").read_text())["rows"]}
    assert rows["general"]["obs"] == "vl"
    assert rows["nominal"]["CR"] > 0
    assert rows["general"]["CR"] < rows["nominal"]["CR"]
