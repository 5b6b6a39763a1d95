"""``mjx-hj eval``, ``mjx-hj report`` and ``mjx-hj bench filter``: argument parsing and printing only.

    mjx-hj eval --task safe_grab --filter general --selection sampling direct \\
        --ckpt checkpoints/safe_grab/general --out runs/eval/safe_grab_general
    mjx-hj eval --task safe_grab --filter nominal --out runs/eval/safe_grab_nominal
    mjx-hj eval --task safe_grab --filter general --ckpt C --protocol constraint --out DIR
    mjx-hj eval --task safe_grab --filter oracle --out DIR   (the lookahead oracle: the simulator as critic)
    mjx-hj eval --task safe_grab --obs vl --checkpoint C --scenes 4 --out DIR   # a VL filter, live views
    mjx-hj report runs/eval/*          # paper Table 1 / Table 5 layout, ours (paper)
    mjx-hj bench filter [--json]       # paper Table 4 rows at batch 1

The work is done by the library: :func:`mjx_hj.eval.protocols.run_eval` (checks, rollouts and
the run directory: ``DIR/results.json`` (see :mod:`mjx_hj.eval.report`), ``DIR/results.md``,
``DIR/episodes_<row>.npz``, ``DIR/h_<row>.png`` and, with ``--videos N``, MP4s of the N worst
episodes of each row; an eval into a used directory replaces the files an earlier eval wrote
there) and :mod:`mjx_hj.eval.latency`. Bad values raise; the ``mjx-hj`` hub prints them as one
line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from mjx_hj import safety_filter as safety
from mjx_hj.eval import latency, protocols, report
from mjx_hj.eval.rollout import EVAL_SCENES, EVAL_SEED
from mjx_hj.outputs import check_output_file
from mjx_hj.trained import OBS_MODES


def detour_angles(text: str | None) -> tuple[float, ...] | None:
    """``--detour``: comma-separated angles in degrees, ``none`` (no detours), or unset (``None``)."""
    if text is None:
        return None
    if text.strip().lower() == "none":
        return ()
    try:
        return tuple(float(part) for part in text.split(","))
    except ValueError:
        raise ValueError(
            f"--detour takes comma-separated angles in degrees (e.g. 30,-30,60,-60) or 'none', got {text!r}"
        ) from None


def request_from_args(args: argparse.Namespace) -> protocols.EvalRequest:
    """The parsed ``eval`` options as a validated :class:`~mjx_hj.eval.protocols.EvalRequest`."""
    return protocols.EvalRequest(
        task=args.task,
        filter_kind=args.filter,
        out=args.out,
        selections=tuple(args.selection),
        ckpt=args.ckpt,
        obs=args.obs,
        scenes=args.scenes,
        seed=args.seed,
        constraint=args.constraint,
        protocol=args.protocol,
        overrides=protocols.FilterOverrides(
            epsilon=args.epsilon,
            perturbation_std=args.sigma,
            n_actor_samples=args.n_actor,
            n_perturbations=args.n_perturb,
            fallback=args.fallback,
            detour_angles=detour_angles(args.detour),
        ),
        batch_size=args.batch_size,
        videos=args.videos,
        video_scenes=tuple(args.video_scenes or ()),
        suite=args.suite,
    )


def run_eval(args: argparse.Namespace) -> int:
    results = protocols.run_eval(request_from_args(args), log=print)
    print(results.table())
    print(f"wrote {Path(args.out) / 'results.json'}")
    for line in protocols.nonfinite_warnings(results):
        print(line, file=sys.stderr)
    return 0


def run_report(args: argparse.Namespace) -> int:
    target = None if args.out is None else check_output_file(args.out)
    text = report.merged_report([report.load_results(d) for d in args.dirs])
    if target is not None:
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)
    print(text)
    return 0


def run_bench_filter(args: argparse.Namespace) -> int:
    config = latency.LatencyConfig(
        task=args.task,
        steps=args.steps,
        obs_size=args.obs_size,
        action_size=args.action_size,
        hidden=args.hidden,
        depth=args.depth,
        candidates=args.candidates,
        encoder=args.encoder,
        view_task=args.view_task,
        view_size=args.view_size,
        checkpoint=args.checkpoint,
    )
    result = latency.bench_filter(config)
    print(json.dumps(result, indent=2, allow_nan=False) if args.json else latency.table(result))
    return 0


def register(commands: Any, bench: Any) -> None:
    """Add ``eval``, ``report``, ``demo`` and ``bench filter`` to the ``mjx-hj`` command."""
    from mjx_hj.eval import demo

    demo.register(commands)
    p = commands.add_parser("eval", help="evaluate nominal / General / Single filters on fixed scenes")
    p.add_argument("--task", required=True, help="safe_grab, safe_wipe, stack_blocks_3, stack_blocks_4, drifting_boat")
    p.add_argument("--filter", default=None, choices=protocols.FILTER_CHOICES,
                   help="default: the kind the checkpoint holds (nominal without --ckpt); oracle: the "
                   "runtime filter with the simulator as critic, c h(step(s, a)), no --ckpt (mjx_hj.eval.oracle)")
    p.add_argument(
        "--selection",
        nargs="+",
        choices=safety.SELECTIONS,
        default=["sampling"],
        help="safe-action selection(s); one results row each (default: sampling)",
    )
    p.add_argument("--ckpt", "--checkpoint", dest="ckpt", default=None, help="a trained filter (mjx_hj.safety_filter.load)")
    p.add_argument(
        "--obs", choices=OBS_MODES, default=None,
        help="observation mode of the filter (default: gt; toy for the toy env); vl: the filter's "
        "encoder on live views (the checkpoint's spec names encoder, pooling and views)",
    )
    p.add_argument("--scenes", type=int, default=EVAL_SCENES, help="fixed scenes (default 50)")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help="scene seed (default 7, the paper's)")
    p.add_argument("--constraint", default=None, help="one constraint for every scene, e.g. 'avoid the milk box'")
    p.add_argument(
        "--protocol",
        choices=protocols.PROTOCOLS,
        default="main",
        help="main: the task's own scenes (paper Table 1/5); constraint: the constraint-"
        "satisfaction probe (two objects, the nominal driven at the named obstacle, then at "
        "the benign one; avoid tasks only)",
    )
    p.add_argument("--epsilon", type=float, default=None, help="override the preset's threshold")
    p.add_argument("--sigma", type=float, default=None, help="override the perturbation std")
    p.add_argument("--n-actor", dest="n_actor", type=int, default=None, help="actor samples N")
    p.add_argument("--n-perturb", dest="n_perturb", type=int, default=None, help="perturbations M")
    p.add_argument(
        "--fallback",
        choices=safety.FALLBACKS,
        default=None,
        help="sampling with no qualifying candidate: actor_mean (the paper's, the presets') or "
        "best_q (the highest-scored candidate, the actor mean among them)",
    )
    p.add_argument(
        "--detour",
        default=None,
        metavar="DEG,DEG,...",
        help="sampling: also score a_nom with its horizontal motion turned by these angles in "
        "degrees (e.g. 30,-30,60,-60,90,-90; 'none' for no detours); overrides the preset's",
    )
    p.add_argument("--batch-size", dest="batch_size", type=int, default=None, help="scenes per jitted batch (>= 1)")
    p.add_argument("--videos", type=int, default=0, help="MP4s of the N worst episodes per row")
    p.add_argument(
        "--video-scenes",
        dest="video_scenes",
        type=int,
        nargs="+",
        default=None,
        help="MP4s of these scene indices instead of the worst ones",
    )
    p.add_argument(
        "--suite", default=None,
        help="an OOD suite (mjx_hj.envs.ood.SUITES, e.g. unseen_obstacles, color_only): VL filters or the nominal",
    )
    p.add_argument(
        "--out", required=True,
        help="output directory (the files of an earlier eval there are replaced; other files are kept)",
    )
    p.set_defaults(func=run_eval)

    r = commands.add_parser("report", help="merge eval runs into the paper's tables")
    r.add_argument("dirs", nargs="+", help="run directories (or results.json files)")
    r.add_argument("--out", default=None, help="also write the Markdown to this file")
    r.set_defaults(func=run_report)

    defaults = latency.LatencyConfig()
    b = bench.add_parser("filter", help="filter latency at batch 1 (paper Table 4)")
    b.add_argument("--json", action="store_true")
    b.add_argument("--steps", type=int, default=defaults.steps, help="timed calls per row (>= 1)")
    b.add_argument("--task", default=defaults.task, help="env whose nominal controller is timed")
    b.add_argument("--obs-size", dest="obs_size", type=int, default=defaults.obs_size)
    b.add_argument("--action-size", dest="action_size", type=int, default=defaults.action_size)
    b.add_argument("--hidden", type=int, default=defaults.hidden)
    b.add_argument("--depth", type=int, default=defaults.depth)
    b.add_argument("--candidates", type=int, default=defaults.candidates)
    b.add_argument("--encoder", default=None, metavar="SPEC",
                   help="VL filter: time the encoding with this encoder (default, gt, hf:<dir>); default: GT")
    b.add_argument("--view-task", dest="view_task", default=defaults.view_task,
                   help="task whose scene the VL encoding sees (default safe_grab)")
    b.add_argument("--view-size", dest="view_size", type=int, default=defaults.view_size,
                   help="pixels of each view for --encoder (default 224)")
    b.add_argument("--checkpoint", "--ckpt", dest="checkpoint", default=None, metavar="PATH",
                   help="a trained VL filter: also time its whole step (render its views, encode, pool, "
                   "filter) at batch 1 from its spec (row vl_step)")
    b.set_defaults(func=run_bench_filter)
