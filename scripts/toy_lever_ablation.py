"""Issue 16's learner levers on the toy env, whose safe set is known exactly (CPU, minutes).

Trains the Cartesian product of ``--vary`` options (default: the twins' min weight x n-step)
as one vmapped population on DriftingBoat and prints, after each block of epochs, every
member's agreement of ``{V > 0}`` with the exact safe set (both single-rock designations,
61 x 61 grid), so the table shows how fast each variant gets there, not only where it ends.

    python scripts/toy_lever_ablation.py --epochs 40,80,160 --vary twin_min_weight=1,0 --vary n_step=1,4
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import mjx_hj  # noqa: F401  (XLA flags before jax)

import numpy as np

from mjx_hj.envs.toy import DriftingBoat
from mjx_hj.hardware import hardware_info
from mjx_hj.train import TrainConfig, loop, sweep

# The toy shapes of tests/test_learner.py (TOY), so the figures match its slow test.
TOY_SHAPES = dict(task="toy", obs_mode="toy", num_envs=64, collect_steps=16, grad_steps=128, batch_size=128,
                  buffer_capacity=100_000, hidden_size=64, depth=2)
CODES = ((1.0, 0.0), (0.0, 1.0))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", default="40,80,160", help="comma-separated epoch counts to report at")
    parser.add_argument("--vary", action="append", default=[], metavar="FIELD=V1,V2,...")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args(argv)
    stops = sorted(int(e) for e in args.epochs.split(","))
    base = TrainConfig(**TOY_SHAPES, epochs=stops[-1], seed=args.seed)
    vary = {}
    for item in args.vary or ["twin_min_weight=1,0", "n_step=1,4"]:
        field, _, values = item.partition("=")
        vary[field] = [sweep.parse_value(base, field, v) for v in values.split(",")]
    configs = sweep.variants(base, vary)
    env, population = DriftingBoat(), loop.Population(tuple(configs))
    info = hardware_info()
    print(f"# toy lever ablation: {info['device']} ({info['cpu_count']} cores), jax {info['jax']}")
    print("| epochs | variant | agreement | safe recall | unsafe recall | wall s |")
    print("|---|---|---|---|---|---|")
    tick = time.perf_counter()
    result = loop.run(env, population, progress=False, stop_after=stops[0])
    for i, stop in enumerate(stops):
        if i:
            state, history = loop.run_epochs(result.program, population, result.state, range(stops[i - 1], stop),
                                             loop.Clock(), [], None)
            result = dataclasses.replace(result, state=state, history=result.history + history)
        wall = time.perf_counter() - tick
        for k, config in enumerate(configs):
            trained = loop.trained_filter(env, result, k)
            scores = np.mean([env.safe_set_agreement(trained.value, code) for code in CODES], axis=0)
            print(f"| {stop} | {sweep.label(config, base)} | {scores[0]:.3f} | {scores[1]:.3f} | {scores[2]:.3f} | {wall:.0f} |")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
