"""Issue 2: over the paper's 50 fixed scenes the nominal's order-correctness is 0% on both
Stack Blocks tasks: it grasps the nearest non-base block, which reset makes sure is never the
target. OC is decided by the first grasp (at ~50 control steps), so 90 steps suffice; a full
Stack Blocks-4 episode of 50 scenes would cost CI ~10 minutes more on 2 cores."""

import mjx_hj  # noqa: F401

import numpy as np
import pytest

from mjx_hj.envs import make
from mjx_hj.eval.metrics import compute_metrics
from mjx_hj.eval.rollout import NominalPolicy, episode_records, rollout, scene_keys

STEPS = 90


@pytest.mark.slow
@pytest.mark.parametrize("task", ["stack_blocks_3", "stack_blocks_4"])
def test_nominal_order_correctness_is_zero_on_the_fixed_scenes(task):
    env = make(task)
    traj = rollout(env, NominalPolicy(env), scene_keys(7, 50), steps=STEPS)
    metrics = compute_metrics(episode_records(traj), filtered=False)
    grasped = np.asarray(traj.info["new_grasp"]).any(axis=1)
    assert grasped.mean() >= 0.9, grasped.mean()  # the nominal does grasp ...
    assert metrics.OC == 0.0, metrics  # ... and never the target first
