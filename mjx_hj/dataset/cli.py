"""``mjx-hj dataset build | check | card``: the safety-critical trajectory dataset (issue 14).

    mjx-hj dataset build --trajectories 50 --out DIR [--cameras agentview wristview] [--size 256]
    mjx-hj dataset check DIR
    mjx-hj dataset card DIR
    mjx-hj dataset policy --data DIR [DIR ...] --out POLICY    # behaviour cloning: a trained nominal
    mjx-hj dataset build ... --policy POLICY                   # drive the scenes with it

Rerunning ``build`` on the same ``--out`` with the same settings finishes an interrupted build
(finished trajectories are kept); a larger ``--trajectories`` extends it.
"""

from __future__ import annotations

import argparse
import signal
import sys
from typing import Any

from mjx_hj.errors import UserError


def register(commands: Any, bench: Any) -> None:
    """Add ``dataset`` (build, check, card, policy) to the hub's sub-commands, and ``bench dataset``."""
    from mjx_hj.dataset import bench as dataset_bench
    from mjx_hj.dataset.build import ROLLOUTS, TURN_BACKLOG, VIDEO_TURNS, DatasetConfig
    from mjx_hj.dataset.policy import PolicyConfig
    from mjx_hj.dataset.scene import DESIGNATIONS, LAYOUT_FAMILIES

    dataset_bench.register(bench)
    d = DatasetConfig()
    p = commands.add_parser("dataset", help="the safety-critical trajectory dataset: build, check, card, policy")
    sub = p.add_subparsers(dest="dataset_command", required=True)
    b = sub.add_parser("build", help="roll out the perturbed nominal and write trajectories (resumable)")
    b.add_argument("--trajectories", type=int, default=d.trajectories)
    b.add_argument("--out", required=True, help="dataset directory (an existing one is resumed)")
    b.add_argument("--seed", type=int, default=d.seed)
    b.add_argument("--max-steps", type=int, default=d.max_steps, help="control steps at most per trajectory")
    b.add_argument("--settle-steps", type=int, default=d.settle_steps)
    b.add_argument("--num-envs", type=int, default=d.num_envs, help="trajectories simulated together")
    b.add_argument("--rollout", default=d.rollout, choices=list(ROLLOUTS),
                   help="refill: a lane takes the next trajectory once its own is complete; chunked: chunks of "
                        "--num-envs trajectories stepped for the full length (builds before session 10)")
    b.add_argument("--cameras", nargs="*", default=list(d.cameras), help="cameras to record (none: no videos)")
    b.add_argument("--size", type=int, default=d.size, help="video height and width (pixels)")
    b.add_argument("--fps", type=float, default=d.fps)
    b.add_argument("--diagnostic", action=argparse.BooleanOptionalAction, default=d.diagnostic,
                   help="also write videos/<camera>_diagnostic.mp4 with step, grasp state and obstacle distances drawn")
    b.add_argument("--kinematic-obstacles", action="store_true", help="obstacles as Safe Grab's kinematic ghosts")
    b.add_argument("--families", nargs="*", default=list(d.families), help=f"layout families of {list(LAYOUT_FAMILIES)}")
    b.add_argument("--distractors", nargs="*", default=list(d.distractors), help="catalogue objects as distractors")
    b.add_argument("--designation", default=d.designation, choices=list(DESIGNATIONS),
                   help="which obstacles the constraint names: those nearest the transport path, the same with tall "
                        "ones counted nearer (HEIGHT_WEIGHT), or a random set")
    b.add_argument("--solver-iterations", type=int, default=d.solver_iterations,
                   help="constraint-solver iterations per physics step (dynamic obstacles need more than Safe Grab's 4)")
    b.add_argument("--policy", default=d.policy,
                   help="a trained nominal (`mjx-hj dataset policy`) instead of the scripted one")
    b.add_argument("--workers", type=int, default=0,
                   help="processes that render and encode trajectories' videos while the physics goes on "
                        "(0: all in this process); the same bytes for any count")
    b.add_argument("--video-turns", default=VIDEO_TURNS[0], choices=list(VIDEO_TURNS),
                   help="overlap: the workers render while the physics steps; turns: the physics waits whenever "
                        f"{TURN_BACKLOG} x workers trajectories await videos (one GPU time-slices GL and CUDA); "
                        "the same bytes either way")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=run_build)
    c = sub.add_parser("check", help="counts, rows vs video frames, labels vs distances")
    c.add_argument("dir")
    c.set_defaults(func=run_check)
    k = sub.add_parser("card", help="the statistics table")
    k.add_argument("dir")
    k.set_defaults(func=run_card)
    pc = PolicyConfig()
    q = sub.add_parser("policy", help="behaviour-clone a pick-and-place nominal from built datasets")
    q.add_argument("--data", nargs="+", required=True, help="built dataset directories")
    q.add_argument("--out", required=True, help="new directory for the policy")
    q.add_argument("--steps", type=int, default=pc.steps)
    q.add_argument("--batch-size", type=int, default=pc.batch_size)
    q.add_argument("--hidden-size", type=int, default=pc.hidden_size)
    q.add_argument("--depth", type=int, default=pc.depth)
    q.add_argument("--learning-rate", type=float, default=pc.learning_rate)
    q.add_argument("--validation-share", type=float, default=pc.validation_share,
                   help="share of the trajectories held out for the validation error")
    q.add_argument("--seed", type=int, default=pc.seed)
    q.set_defaults(func=run_policy)


def run_build(args: argparse.Namespace) -> int:
    from mjx_hj.dataset.build import DatasetConfig, build
    from mjx_hj.outputs import check_output_dir
    from mjx_hj.progress import ProgressBar

    out = check_output_dir(args.out)
    config = DatasetConfig(
        trajectories=args.trajectories, seed=args.seed, max_steps=args.max_steps, settle_steps=args.settle_steps,
        num_envs=args.num_envs, cameras=tuple(args.cameras), size=args.size, fps=args.fps, diagnostic=args.diagnostic,
        dynamic_obstacles=not args.kinematic_obstacles, families=tuple(args.families),
        distractors=tuple(args.distractors), designation=args.designation,
        solver_iterations=args.solver_iterations, rollout=args.rollout, policy=args.policy)

    bar = ProgressBar("dataset build", config.trajectories, "trajectories")
    latest: dict[str, Any] = {}

    def progress(info: dict[str, Any]) -> None:
        latest.update(info)
        if not args.quiet:
            bar.update(info["done"], info["rate"], info["eta_s"])

    # A build cut by its time limit (SIGTERM) reports what it measured, as an interrupted one does.
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        report = build(config, out, progress=progress, workers=args.workers, video_turns=args.video_turns)
    except KeyboardInterrupt:
        bar.close()
        if "report" in latest:
            print(f"dataset {out}: interrupted", flush=True)
            print_report(out, latest["report"], args.workers)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
        bar.close()
    print_report(out, report, args.workers)
    return 0


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def print_report(out: Any, report: Any, workers: int) -> None:
    """A build's counts, rates and where its time went (this process and the view workers)."""
    rate = f"{report.built / report.seconds:.2f} trajectories/s" if report.seconds else "nothing new"
    steady = f", {report.steady_rate:.2f} trajectories/s after it" if report.steady_s else ""
    use = f"; lanes used {report.lane_use:.0%} of their steps" if report.lane_iterations else ""
    print(f"dataset {out}: built {report.built}, kept {report.skipped} from before; {rate} in all "
          f"(first program call with compile {report.compile_s:.1f} s{steady}){use}", file=sys.stdout, flush=True)
    wait = report.video_seconds.get("wait_s", 0.0)
    if report.seconds:
        print(f"  this process: {report.physics_s:.1f} s physics (compile included), {wait:.1f} s waiting "
              f"for view workers, {report.seconds - report.physics_s - wait:.1f} s writing", flush=True)
    if report.video_seconds.get("render_s"):
        v = report.video_seconds
        busy = f", busy {report.view_worker_busy(workers):.0%} of the build's time" if workers else ""
        print(f"  videos ({workers or 'no'} view workers{busy}), worker-seconds: render {v['render_s']:.1f}, "
              f"captions {v['draw_s']:.1f}, encode {v['encode_s']:.1f}", flush=True)


def run_check(args: argparse.Namespace) -> int:
    from mjx_hj.dataset.check import check

    report = check(args.dir)
    for p in report.problems:
        print(p)
    if not report.ok:
        raise UserError(f"{args.dir}: {len(report.problems)} problem(s) in {report.trajectories} trajectories")
    print(f"{args.dir}: {report.trajectories} trajectories, consistent")
    return 0


def run_card(args: argparse.Namespace) -> int:
    from mjx_hj.dataset.check import card

    print(card(args.dir))
    return 0


def run_policy(args: argparse.Namespace) -> int:
    from mjx_hj.dataset import policy as pol
    from mjx_hj.outputs import check_output_dir

    out = check_output_dir(args.out)
    config = pol.PolicyConfig(hidden_size=args.hidden_size, depth=args.depth, steps=args.steps,
                              batch_size=args.batch_size, learning_rate=args.learning_rate,
                              validation_share=args.validation_share, seed=args.seed)
    policy, report = pol.train(args.data, config)
    pol.save(policy, out)
    val = (f"; validation {report['validation_mse']:.4f} (mean action: {report['validation_mse_mean_action']:.4f}) "
           f"on {report['validation_trajectories']} held-out trajectories" if "validation_mse" in report else "")
    print(f"policy {out}: {report['pairs']} pairs from {report['train_trajectories']} trajectories; "
          f"action MSE train {report['train_mse']:.4f} (mean action: {report['train_mse_mean_action']:.4f}){val}")
    return 0
