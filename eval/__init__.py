"""Evaluation of nominal and filtered policies on fixed scenes (paper Section 4.3).

- :mod:`mjx_hj.eval.rollout`: batched, jitted rollouts of any env of the protocol on the
  fixed scenes ``scene_keys(seed=7, n=50)``, per-step records and per-episode summaries;
- :mod:`mjx_hj.eval.metrics`: SR, CR, OC and IR exactly as the paper defines them;
- :mod:`mjx_hj.eval.report`: ``results.json`` and its schema, the paper's figures beside
  ours (Tables 1, 4, 5), plots of h over time;
- :mod:`mjx_hj.eval.protocols`: the evaluation protocols as library functions (main scenes,
  constraint satisfaction), results assembly and run directories: what ``mjx-hj eval``, the
  demo and sweeps call;
- :mod:`mjx_hj.eval.latency`: filter latency at batch 1 (paper Table 4);
- :mod:`mjx_hj.eval.cli`: ``mjx-hj eval``, ``mjx-hj report``, ``mjx-hj bench filter`` (parsing
  and printing only).

    from mjx_hj.eval import FilteredPolicy, NominalPolicy, evaluate
    result = evaluate(env, FilteredPolicy(env, safety_filter), seed=7, scenes=50)
    result.metrics  # Metrics(SR=..., CR=..., OC=..., IR=..., episodes=50, blown_up=0)
"""

from mjx_hj.eval.metrics import EpisodeRecord, EpisodeSummary, Metrics, compute_metrics
from mjx_hj.eval.rollout import (
    EVAL_SCENES,
    EVAL_SEED,
    EvalResult,
    FilteredPolicy,
    NominalPolicy,
    Trajectory,
    evaluate,
    rollout,
    scene_keys,
)

__all__ = [
    "EVAL_SCENES",
    "EVAL_SEED",
    "EpisodeRecord",
    "EpisodeSummary",
    "EvalResult",
    "FilteredPolicy",
    "Metrics",
    "NominalPolicy",
    "Trajectory",
    "compute_metrics",
    "evaluate",
    "rollout",
    "scene_keys",
]
