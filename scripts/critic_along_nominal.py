"""A trained GT filter's twin critics along the nominal's rollouts: c h, min Q and |Q1 - Q2|.

The measurement behind issue 16's twin-min lever (RESULTS.md): where the twins disagree, the
min in the HJ target drags the value below ``c h``.

    python scripts/critic_along_nominal.py [--ckpt checkpoints/safe_grab/general] [--task safe_grab] [--scenes 4]
"""

from __future__ import annotations

import mjx_hj  # noqa: F401  (XLA flags before jax)

import argparse
import json

import jax
import numpy as np

from mjx_hj import envs, trained
from mjx_hj.eval.rollout import EVAL_SEED, scene_keys


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", default="checkpoints/safe_grab/general")
    parser.add_argument("--task", default="safe_grab")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=100)
    args = parser.parse_args()
    env = envs.make(args.task)
    filt = trained.load(args.ckpt, task=args.task, obs_mode="gt")
    critic = filt.spec.critic()
    scale = json.loads(filt.spec.config_json or "{}").get("cost_scale", 0.1)

    def roll(key):
        def body(state, _):
            action = env.nominal_action(state)
            q = critic.apply(filt.critic_params, state.obs, action)
            return env.step(state, action), (q, state.h)

        return jax.lax.scan(body, env.reset(key), None, length=args.steps)[1]

    q, h = jax.device_get(jax.jit(jax.vmap(roll))(scene_keys(EVAL_SEED, args.scenes)))
    spread = np.abs(q[..., 0] - q[..., 1])
    print(f"|Q1 - Q2| over all steps: median {np.median(spread):.2e}, mean {spread.mean():.2e}")
    for e in range(args.scenes):
        print(f"scene {e}: step, c h, min Q, |Q1 - Q2|")
        for t in range(0, args.steps, 10):
            print(f"  {t:3d} {scale * h[e, t]:+.4f} {q[e, t].min():+.5f} {spread[e, t]:.5f}")


if __name__ == "__main__":
    main()
