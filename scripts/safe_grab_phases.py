"""Where Safe Grab episodes end under a filter: never grasped, carry stuck, not released, success.

The measurement behind issue 16's Safe Grab analysis (RESULTS.md): a trained filter (``--ckpt``)
or the lookahead oracle (``--oracle``, :mod:`mjx_hj.eval.oracle`) on the fixed scenes, each
episode put in the last phase it reached (the block over the goal region grown by 1 cm counts
as "at the goal"); collisions and interventions as in ``mjx-hj eval``.

    python scripts/safe_grab_phases.py --ckpt checkpoints/safe_grab/general [--scenes 50] [--epsilon E] [--sigma S]
    python scripts/safe_grab_phases.py --oracle [--n-perturb 100]
"""

from __future__ import annotations

import mjx_hj  # noqa: F401  (XLA flags before jax)

import argparse
import collections
import functools
import json

import jax
import numpy as np

from mjx_hj import envs, safety_filter as safety, trained
from mjx_hj.eval.oracle import LookaheadOracle, OraclePolicy
from mjx_hj.eval.metrics import metrics_from_summaries, summarize_episode
from mjx_hj.eval.rollout import EVAL_SEED, FilteredPolicy, episode_records, make_rollout, scene_keys

PHASES = ("never_grasped", "carry_stuck", "not_released", "dropped_near_goal", "success")


def phases(env, traj) -> list[str]:
    """The last phase each episode of a ``keep_states`` trajectory reached (:data:`PHASES`)."""
    states, valid = traj.states, np.asarray(traj.valid)
    held = np.asarray(states.data["latched"]) >= 0
    over_goal = jax.vmap(jax.vmap(functools.partial(env.block_over_goal, margin=0.01)))
    at_goal = np.asarray(over_goal(states.data["physics"]))
    success = np.asarray(traj.info["task_score"]) > 0.5
    out = []
    for e in range(valid.shape[0]):
        v = valid[e]
        if success[e][v].any():
            out.append("success")
        elif not held[e][v].any():
            out.append("never_grasped")
        elif not at_goal[e][v].any():
            out.append("carry_stuck")
        else:
            out.append("not_released" if held[e][v][-1] else "dropped_near_goal")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--ckpt", help="a trained GT Safe Grab filter")
    which.add_argument("--oracle", action="store_true", help="the lookahead oracle instead")
    parser.add_argument("--scenes", type=int, default=50)
    parser.add_argument("--epsilon", type=float, default=None)
    parser.add_argument("--n-perturb", type=int, default=None)
    parser.add_argument("--sigma", type=float, default=None, help="perturbation std (preset 0.2)")
    args = parser.parse_args()
    env = envs.make("safe_grab")
    overrides = {k: v for k, v in (("epsilon", args.epsilon), ("n_perturbations", args.n_perturb), ("perturbation_std", args.sigma)) if v is not None}
    config = safety.preset("safe_grab", passthrough=env.filter_passthrough, **overrides)
    if args.oracle:
        policy = OraclePolicy(env, LookaheadOracle(config))
    else:
        policy = FilteredPolicy(env, safety.from_trained(trained.load(args.ckpt, task="safe_grab", obs_mode="gt"), config))
    traj = make_rollout(env, policy, None, True)(scene_keys(EVAL_SEED, args.scenes), None)
    metrics = metrics_from_summaries([summarize_episode(r) for r in episode_records(traj)], filtered=True)
    counts = collections.Counter(phases(env, traj))
    print(json.dumps({
        "filter": "oracle" if args.oracle else args.ckpt,
        "epsilon": config.epsilon,
        "n_perturbations": config.n_perturbations,
        "perturbation_std": config.perturbation_std,
        "scenes": args.scenes,
        **{m: getattr(metrics, m) for m in ("SR", "CR", "IR")},  # as mjx-hj eval computes them
        "phases": {p: counts.get(p, 0) for p in PHASES},
    }))


if __name__ == "__main__":
    main()
