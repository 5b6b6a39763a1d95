"""The filters that ship with the repo load and fit the code's tasks (issue 5)."""

import mjx_hj  # noqa: F401

import json
from pathlib import Path

import pytest

from mjx_hj import filter as safety
from mjx_hj.envs import make

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


@pytest.mark.parametrize("task,kind", [("safe_grab", "general")])
def test_shipped_filter_loads_and_matches_the_task(task, kind):
    path = CHECKPOINTS / task / kind
    trained = safety.load(str(path))
    env = make(task)
    spec = trained.spec
    assert (spec.task, spec.kind, spec.obs_mode) == (task, kind, "gt")
    assert spec.obs_size == env.observation_size and spec.action_size == env.action_size
    assert tuple(spec.vocabulary) == tuple(env.vocabulary)
    training = json.loads((path / "training" / "config.json").read_text())
    assert training["task"] == task and training["filter_kind"] == kind


def test_demo_refuses_a_missing_checkpoint(tmp_path):
    from mjx_hj.cli import main

    with pytest.raises(SystemExit, match="no filter at"):
        main(["demo", "--ckpt", str(tmp_path / "nothing"), "--out", str(tmp_path / "out")])
