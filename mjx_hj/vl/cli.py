"""``mjx-hj latents``: build (or resume) a latent dataset for training VL filters offline.

    mjx-hj latents --task safe_grab --encoder gt --pooling mean --transitions 20000 --out DIR
    mjx-hj latents --task safe_grab --encoder hf:/models/siglip --pooling tokens --transitions 1000000 --out DIR

Re-running the same command on the same ``--out`` continues an interrupted build (finished
shards are kept, never rewritten); other settings on an existing dataset are an error. Prints
progress per shard (transitions/s and the split of time between physics, rendering and
encoding) and a final summary line with the split and the bytes per transition.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from mjx_hj.vl import latents as lib


def register(commands: Any, bench: Any) -> None:
    """Add ``latents`` to the hub's sub-commands (no bench)."""
    defaults = lib.LatentBuildConfig()
    p = commands.add_parser("latents", help="collect, render and encode transitions into float16 latent shards")
    p.add_argument("--task", default=defaults.task, help="a Panda task (safe_grab, safe_wipe, stack_blocks_3, stack_blocks_4)")
    p.add_argument("--encoder", default=defaults.encoder, help="encoder spec: gt, hf:<local directory>, default")
    p.add_argument("--pooling", default=defaults.pooling, help=f"one of {', '.join(lib.LATENT_POOLINGS)} (modality: a mean per modality; tokens: for attention pooling)")
    p.add_argument("--transitions", type=int, default=defaults.transitions, help="transitions to collect (rounded up to whole shards)")
    p.add_argument("--out", required=True, help="dataset directory (an existing one is resumed)")
    p.add_argument("--shard-size", type=int, default=defaults.shard_size, help="transitions per shard (a multiple of num-envs x steps)")
    p.add_argument("--num-envs", type=int, default=defaults.num_envs, help="environments run together in a segment")
    p.add_argument("--steps", type=int, default=defaults.steps, help="control steps per segment")
    p.add_argument("--size", type=int, default=defaults.image_size, help="image height and width of each view (pixels)")
    p.add_argument("--multisamples", type=int, default=defaults.multisamples, help="anti-aliasing samples (0: off)")
    p.add_argument("--encode-batch", type=int, default=defaults.encode_batch, help="rows per encoder call")
    p.add_argument("--recovery", default=defaults.recovery, help=f"one of {', '.join(lib.RECOVERIES)}: shipped GT filter recoveries, or the noisy nominal only")
    p.add_argument("--nominal", default=defaults.nominal, choices=list(lib.NOMINALS),
                   help="the nominal the mixture perturbs and filters: the task's, or (avoid tasks) the constraint "
                        "probe's straight reach at an object drawn per episode, named or not")
    p.add_argument("--exploration-noise", type=float, default=defaults.exploration_noise,
                   help="std of the behaviour's Gaussian action noise (the learner's default)")
    p.add_argument("--exploration-noise-spread", type=float, default=defaults.exploration_noise_spread,
                   help="in [0, 1]: env e of N adds noise of std exploration_noise x (1 - spread (e + 0.5) / N)")
    p.add_argument("--behaviour-filter", default=defaults.behaviour_filter, metavar="FILTER",
                   help="a VL filter (mjx-hj train --obs vl) of this task and encoder whose recoveries, on the "
                        "latents of each step's views, replace the shipped GT filter's: a round of fresh data "
                        "collected with the current VL filter (train on both with --latents DIR DIR)")
    p.add_argument("--colors", nargs="+", default=list(defaults.colors), metavar="COLOUR",
                   help="Stack Blocks: the blocks' colours, slot by slot, for every scene of this build "
                        "(default: the task's own); builds of other colours, trained on together, vary what "
                        "a colour word names")
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--workers", type=int, default=None, help="render worker processes (default: one per core; 0: in this process)")
    p.add_argument("--quiet", action="store_true", help="only the summary line")
    p.set_defaults(func=run)


def _split(physics: float, render: float, encode: float, write: float) -> str:
    total = physics + render + encode + write or 1.0
    return (f"physics {physics:.1f} s ({100 * physics / total:.0f}%), render {render:.1f} s "
            f"({100 * render / total:.0f}%), encode {encode:.1f} s ({100 * encode / total:.0f}%), "
            f"write {write:.1f} s ({100 * write / total:.0f}%)")


def run(args: argparse.Namespace) -> int:
    from mjx_hj.outputs import check_output_dir

    out = check_output_dir(args.out)
    config = lib.LatentBuildConfig(
        task=args.task, encoder=args.encoder, pooling=args.pooling, transitions=args.transitions,
        shard_size=args.shard_size, num_envs=args.num_envs, steps=args.steps, image_size=args.size,
        multisamples=args.multisamples, encode_batch=args.encode_batch, recovery=args.recovery,
        exploration_noise=args.exploration_noise, exploration_noise_spread=args.exploration_noise_spread,
        behaviour_filter=args.behaviour_filter, nominal=args.nominal, colors=tuple(args.colors), seed=args.seed)
    if args.workers is not None and args.workers < 0:
        raise ValueError(f"--workers={args.workers} must be >= 0 (0 renders in this process)")

    # On a GPU, jax must not take the memory a torch encoder needs beside it (read when jax's
    # backend starts, which no earlier part of this command has done).
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

    def progress(event: str, info: dict[str, Any]) -> None:
        if args.quiet:
            return
        if event == "start":
            print(f"started in {info['startup_s']:.1f} s (physics compile {info['compile_s']:.1f} s, "
                  f"view workers {info['views_start_s']:.1f} s); {info['shards']} shards", flush=True)
        if event != "shard":
            return
        r = info["report"]
        rate = r.rows / r.total_s if r.total_s else float("inf")
        print(f"shard {r.index + 1}/{info['of']}: {r.rows} transitions, {rate:.0f} transitions/s; "
              f"{_split(r.physics_s, r.render_s, r.encode_s, r.write_s)}", flush=True)

    report = lib.build_latents(config, out, workers=args.workers, progress=progress)
    t = report.totals()
    built = report.built_rows
    busy = sum(t.values())
    skipped = sum(1 for s in report.shards if s.skipped)
    per = report.metadata["bytes_per_transition"]
    rate = f"{built / busy:.0f} transitions/s" if busy else "nothing new"
    print(f"latents {out}: {report.metadata['transitions_written']} transitions in "
          f"{len(report.shards)} shards ({skipped} kept from before); built {built} at {rate} "
          f"(startup and compile {report.startup_s:.1f} s); {_split(*t.values())}; bytes/transition "
          f"{per['this']} ({config.pooling}; mean {per['pooled']}, modality {per['modality']}, tokens {per['tokens']})",
          file=sys.stdout, flush=True)
    return 0
