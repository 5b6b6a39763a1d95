"""Issue 2: over the paper's 50 fixed scenes the nominal's first approach never grasps the
target on either Stack Blocks task: it grasps the nearest non-base block, which reset makes
sure is never the target. The first grasp comes at ~50 control steps, so 90 steps cover it;
a full Stack Blocks-4 episode of 50 scenes would cost CI ~10 minutes more on 2 cores.
Over full episodes (``mjx-hj eval --filter nominal``, RESULTS.md) OC is 0/50 on both since the
MJX solver fix (envs/mjx_solver_fix.py; before it, blocks launched on the first step gave late
first grasps of the target: 2/48 and 1/41); this test covers the first 90 steps only."""

import mjx_hj  # noqa: F401

import numpy as np
import pytest

from mjx_hj.envs import make
from mjx_hj.eval.metrics import compute_metrics
from mjx_hj.eval.rollout import NominalPolicy, episode_records, make_rollout, scene_keys

STEPS = 90
CHUNK = 10  # scenes per batch: at 50 at once the Stack Blocks-4 rollout hung in XLA (all threads idle)


@pytest.mark.heavy  # 50 fixed scenes per task; test_stack_blocks checks the nominal breaks the order
@pytest.mark.parametrize("task", ["stack_blocks_3", "stack_blocks_4"])
def test_nominal_order_correctness_is_zero_on_the_fixed_scenes(task):
    env = make(task)
    run = make_rollout(env, NominalPolicy(env), steps=STEPS)
    keys = scene_keys(7, 50)
    records, grasped = [], []
    for start in range(0, 50, CHUNK):
        traj = run(keys[start : start + CHUNK])
        records += episode_records(traj)
        grasped += list(np.asarray(traj.info["new_grasp"]).any(axis=1))
    metrics = compute_metrics(records, filtered=False)
    grasped = np.asarray(grasped)
    assert grasped.mean() >= 0.9, grasped.mean()  # the nominal does grasp ...
    # ... and never the target first (issue 2: 0%). The reset guarantee is judged from the
    # exact home TCP: with a (0, 0) stand-in, 2 of 50 Stack Blocks-4 scenes were near-ties
    # that the 6 mm offset flipped, and the nominal reached the target first.
    assert metrics.OC == 0.0, metrics
