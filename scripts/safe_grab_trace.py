"""Per-step trace of Safe Grab episodes under the lookahead oracle or a trained filter.

Prints, for each chosen fixed scene, the layout (block, goal, constraint, objects) and every
step's TCP, block position, margin h, intervention and fallback flags: the trace behind
RESULTS.md "Detour candidates" (where a stuck carry sits relative to the epsilon band).

    python scripts/safe_grab_trace.py --oracle --scenes 0,1,2 [--detour 30,-30,60,-60,90,-90] [--every 3]
    python scripts/safe_grab_trace.py --ckpt checkpoints/safe_grab/general --scenes 1
"""

from __future__ import annotations

import mjx_hj  # noqa: F401  (XLA flags before jax)

import argparse

import numpy as np

from mjx_hj import envs, safety_filter as safety, trained
from mjx_hj.envs.manipulation import ROBOT_STATE_SIZE
from mjx_hj.eval.cli import detour_angles
from mjx_hj.eval.oracle import LookaheadOracle, OraclePolicy
from mjx_hj.eval.rollout import EVAL_SEED, FilteredPolicy, make_rollout, scene_keys

TCP = slice(14, 17)  # the robot state's tcp_pos (mjx_hj.envs.manipulation)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--ckpt", help="a trained GT Safe Grab General filter")
    which.add_argument("--oracle", action="store_true", help="the lookahead oracle instead")
    parser.add_argument("--scenes", default="0,1,2", help="comma-separated fixed-scene indices")
    parser.add_argument("--detour", default=None, help="as mjx-hj eval --detour")
    parser.add_argument("--every", type=int, default=1, help="print every k-th step")
    args = parser.parse_args()
    env = envs.make("safe_grab")
    overrides = {} if args.detour is None else {"detour_angles": detour_angles(args.detour)}
    config = safety.preset("safe_grab", passthrough=env.filter_passthrough, **overrides)
    if args.oracle:
        policy = OraclePolicy(env, LookaheadOracle(config))
    else:
        policy = FilteredPolicy(env, safety.from_trained(trained.load(args.ckpt, task="safe_grab", obs_mode="gt"), config))
    scenes = [int(s) for s in args.scenes.split(",")]
    keys = scene_keys(EVAL_SEED, max(scenes) + 1)[np.asarray(scenes)]
    traj = make_rollout(env, policy, None, True)(keys, None)
    obs = np.asarray(traj.states.obs)
    n_obj = len(env.specs)
    objects = slice(ROBOT_STATE_SIZE, ROBOT_STATE_SIZE + 7 * n_obj)
    block = slice(objects.stop, objects.stop + 3)
    goal = slice(objects.stop + 7, objects.stop + 10)
    for e, scene in enumerate(scenes):
        first = obs[e, 0]
        layout = first[objects].reshape(n_obj, 7)[:, :3].round(3).tolist()
        print(f"scene {scene}: block {first[block].round(3)} goal {first[goal].round(3)} "
              f"constraint {first[-env.constraint_size:]} objects {layout}")
        for t in range(0, obs.shape[1], args.every):
            if not bool(traj.valid[e, t]):
                break
            print(f"  t {t:3d} tcp {obs[e, t, TCP].round(3)} block {obs[e, t, block].round(3)} "
                  f"h {float(traj.h[e, t]):+.3f} intervened {int(traj.intervened[e, t])} "
                  f"fallback {int(traj.fallback[e, t])} success {float(traj.info['task_score'][e, t]):.0f}")


if __name__ == "__main__":
    main()
