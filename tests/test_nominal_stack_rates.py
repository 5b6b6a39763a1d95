"""Issue 2: over the paper's 50 fixed scenes the nominal's order-correctness is 0% on both
Stack Blocks tasks (it grasps the nearest non-base block, never the target at reset)."""

import mjx_hj  # noqa: F401

import pytest

from mjx_hj.envs import make
from mjx_hj.eval.rollout import NominalPolicy, evaluate


@pytest.mark.slow
@pytest.mark.parametrize("task", ["stack_blocks_3", "stack_blocks_4"])
def test_nominal_order_correctness_is_zero_on_the_fixed_scenes(task):
    env = make(task)
    result = evaluate(env, NominalPolicy(env), seed=7, scenes=50)
    assert result.metrics.OC == 0.0, result.metrics
    assert result.metrics.SR == 0.0, result.metrics
