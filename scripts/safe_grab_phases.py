"""Where Safe Grab episodes end under a filter: never grasped, carry stuck, not released, success.

The measurement behind issue 16's Safe Grab analysis (RESULTS.md): a trained filter (``--ckpt``)
or the lookahead oracle (``--oracle``, :mod:`mjx_hj.eval.oracle`) on the fixed scenes, each
episode put in the last phase it reached (the block over the goal region grown by 1 cm counts
as "at the goal"); collisions and interventions as in ``mjx-hj eval``. ``--trace`` also prints,
for chosen scenes, the layout and every step's TCP, block, margin h, intervention and fallback
flags (where a stuck carry sits relative to the epsilon band: RESULTS.md "Detour candidates").

    python scripts/safe_grab_phases.py --ckpt checkpoints/safe_grab/general [--scenes 50] [--epsilon E] [--sigma S]
    python scripts/safe_grab_phases.py --oracle [--n-perturb 100] [--detour 30,-30,60,-60,90,-90]
    python scripts/safe_grab_phases.py --oracle --scenes 2 --trace 1 [--every 3]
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
from mjx_hj.envs.manipulation import ROBOT_STATE_SIZE, ROBOT_TCP_POS
from mjx_hj.eval.cli import detour_angles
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


def print_trace(env, traj, scenes: list[int], every: int) -> None:
    """Each chosen scene's layout, then every ``every``-th step until its episode ends."""
    obs = np.asarray(traj.states.obs)
    n_obj = len(env.specs)
    objects = slice(ROBOT_STATE_SIZE, ROBOT_STATE_SIZE + 7 * n_obj)
    block = slice(objects.stop, objects.stop + 3)
    goal = slice(objects.stop + 7, objects.stop + 10)
    for e in scenes:
        first = obs[e, 0]
        layout = first[objects].reshape(n_obj, 7)[:, :3].round(3).tolist()
        print(f"scene {e}: block {first[block].round(3)} goal {first[goal].round(3)} "
              f"constraint {first[-env.constraint_size:]} objects {layout}")
        for t in range(0, obs.shape[1], every):
            if not bool(traj.valid[e, t]):
                break
            print(f"  t {t:3d} tcp {obs[e, t, ROBOT_TCP_POS].round(3)} block {obs[e, t, block].round(3)} "
                  f"h {float(traj.h[e, t]):+.3f} intervened {int(traj.intervened[e, t])} "
                  f"fallback {int(traj.fallback[e, t])} success {float(traj.info['task_score'][e, t]):.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--ckpt", help="a trained GT Safe Grab filter")
    which.add_argument("--oracle", action="store_true", help="the lookahead oracle instead")
    parser.add_argument("--scenes", type=int, default=50)
    parser.add_argument("--epsilon", type=float, default=None)
    parser.add_argument("--n-perturb", type=int, default=None)
    parser.add_argument("--sigma", type=float, default=None, help="perturbation std (preset 0.2)")
    parser.add_argument("--detour", default=None, help="detour angles, as mjx-hj eval --detour")
    parser.add_argument("--trace", default=None, help="comma-separated scene indices (< --scenes) to trace step by step")
    parser.add_argument("--every", type=int, default=1, help="with --trace: print every k-th step")
    args = parser.parse_args()
    env = envs.make("safe_grab")
    traced = [] if args.trace is None else [int(s) for s in args.trace.split(",")]
    if any(not 0 <= s < args.scenes for s in traced):
        parser.error(f"--trace {args.trace!r}: scene indices must lie in [0, {args.scenes}) (--scenes {args.scenes})")
    overrides = {k: v for k, v in (("epsilon", args.epsilon), ("n_perturbations", args.n_perturb), ("perturbation_std", args.sigma)) if v is not None}
    if args.detour is not None:
        overrides["detour_angles"] = detour_angles(args.detour)
    config = safety.preset("safe_grab", passthrough=env.filter_passthrough, **overrides)
    if args.oracle:
        policy = OraclePolicy(env, LookaheadOracle(config))
    else:
        policy = FilteredPolicy(env, safety.from_trained(trained.load(args.ckpt, task="safe_grab", obs_mode="gt"), config))
    traj = make_rollout(env, policy, None, True)(scene_keys(EVAL_SEED, args.scenes), None)
    metrics = metrics_from_summaries([summarize_episode(r) for r in episode_records(traj)], filtered=True)
    counts = collections.Counter(phases(env, traj))
    print_trace(env, traj, traced, args.every)
    print(json.dumps({
        "filter": "oracle" if args.oracle else args.ckpt,
        "epsilon": config.epsilon,
        "n_perturbations": config.n_perturbations,
        "perturbation_std": config.perturbation_std,
        "detour_angles": list(config.detour_angles),
        "scenes": args.scenes,
        **{m: getattr(metrics, m) for m in ("SR", "CR", "IR")},  # as mjx-hj eval computes them
        "phases": {p: counts.get(p, 0) for p in PHASES},
    }))


if __name__ == "__main__":
    main()
