"""``mjx-hj demo``: the shipped Safe Grab General filter against the nominal, on the CPU.

Loads ``checkpoints/safe_grab/general`` (trained on one GPU with ``mjx-hj train``), evaluates
the nominal controller and the filtered nominal on the first ``--scenes`` of the paper's fixed
scenes (seed 7) through the same library as ``mjx-hj eval`` (:mod:`mjx_hj.eval.protocols`:
the same rows, seeds and configs in ``results.json``, the same run-directory files), prints
SR / CR / IR beside the paper's figures, and writes an MP4 of one scene, nominal and filtered
side by side (agent view), with the constraint text and the filter's interventions marked.

``--obs vl`` runs a VL filter instead (default ``checkpoints/safe_grab/vl_general``, the shipped
VL General filter, RESULTS.md): it observes live views through its own encoder (:mod:`mjx_hj.eval.vl_rollout`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

from mjx_hj import safety_filter as safety
from mjx_hj import shipped, validation
from mjx_hj.envs import make
from mjx_hj.envs.base import Env
from mjx_hj.eval import protocols
from mjx_hj.eval.rollout import EVAL_SEED, EvalResult, Trajectory
from mjx_hj.outputs import check_output_dir

TASK = "safe_grab"
SHIPPED = shipped.filter_path(TASK)
SHIPPED_VL = shipped.filter_path(TASK, obs_mode="vl")  # the shipped VL General filter
DEMO_OBS = ("gt", "vl")
DEMO_FILES = protocols.RUN_FILES + ("demo_scene*.mp4",)  # what a demo run writes (and replaces)


def _video_scene(nominal: EvalResult, filtered: EvalResult) -> int:
    """A scene where the nominal collides and the filter does not, else the first collision."""
    nom = [s.collided for s in nominal.summaries]
    fil = [s.collided for s in filtered.summaries]
    for i, (a, b) in enumerate(zip(nom, fil)):
        if a and not b:
            return i
    return int(np.argmax(nom)) if any(nom) else 0


def run_demo(args: argparse.Namespace) -> int:
    validation.integer("--scenes", args.scenes, 1)
    validation.seed("--seed", args.seed)
    if args.obs not in DEMO_OBS:
        raise ValueError(f"--obs {args.obs!r} is not one of {list(DEMO_OBS)}")
    check_output_dir(args.out)
    ckpt = Path(args.ckpt if args.ckpt is not None else SHIPPED if args.obs == "gt" else SHIPPED_VL)
    if not ckpt.exists():
        if args.obs == "vl":
            raise FileNotFoundError(
                f"no VL filter at {ckpt}: build latents with `mjx-hj latents --task {TASK} "
                f"--encoder default --out DIR`, train a VL filter on them and pass --checkpoint PATH "
                f"(or save it to {ckpt})"
            )
        raise FileNotFoundError(
            f"no filter at {ckpt}: train one with `mjx-hj train --task {TASK} --out DIR` and pass --ckpt DIR/filter"
        )
    trained = safety.load(str(ckpt))  # corrupt checkpoints raise a one-line error (the hub prints it)
    env = make(TASK)
    protocols.check_checkpoint(trained.spec, TASK, args.obs, trained.spec.kind, env, f"--ckpt {str(ckpt)!r}")
    observer = protocols.vl_observer(env, trained) if args.obs == "vl" else None
    try:
        if args.video or (observer is not None and observer.needs_views):
            protocols.require_renderer()
        return _demo(args, env, trained, ckpt, observer)
    finally:
        if observer is not None:
            observer.close()


def _demo(args: argparse.Namespace, env: Env, trained, ckpt: Path, observer) -> int:
    config = protocols.filter_config(TASK, args.selection)
    specs = [
        protocols.RowSpec("nominal"),
        protocols.RowSpec(trained.spec.kind, safety.from_trained(trained, config), args.obs, observer),
    ]
    start = time.perf_counter()
    # The video's scene comes from these rollouts (their States kept: ~24 kB a step for Safe
    # Grab), not from a second rollout of one scene, which would compile both programs again.
    rows = protocols.evaluate_rows(
        env, specs, scenes=args.scenes, seed=args.seed, task=TASK, log=print, keep_states=args.video
    )
    results = protocols.assemble_results(
        TASK, env, rows, seed=args.seed, scenes=args.scenes, trained=trained, ckpt=str(ckpt)
    )
    protocols.write_run(args.out, results, own_files=DEMO_FILES, log=print)
    print(results.table())
    print(f"({args.scenes} scenes, seed {args.seed}, {time.perf_counter() - start:.0f} s on {jax.default_backend()})")
    for line in protocols.nonfinite_warnings(results):
        print(line, file=sys.stderr)
    if args.video:
        nominal, filtered = rows
        scene = _video_scene(nominal.result, filtered.result)
        path = write_side_by_side(
            env, nominal.result.trajectory, filtered.result.trajectory, scene, Path(args.out) / f"demo_scene{scene}.mp4"
        )
        print(f"video: {path}")
    return 0


def write_side_by_side(env: Env, nominal: Trajectory, filtered: Trajectory, scene: int, path: Path) -> Path:
    """Scene ``scene`` of two evaluations' trajectories (rolled out with ``keep_states``),
    nominal (left) and filtered (right), captioned with the constraint."""
    from mjx_hj import constraints
    from mjx_hj.envs import video

    if nominal.states is None or filtered.states is None:
        raise ValueError("write_side_by_side needs trajectories rolled out with keep_states=True")
    code = np.asarray(nominal.states.obs[scene, 0, -env.constraint_size :])
    text = constraints.from_multi_hot(code, TASK).text()
    clips = []
    for traj, label in ((nominal, "nominal"), (filtered, "filtered")):
        n = int(np.asarray(traj.valid[scene]).sum())
        states = jax.tree_util.tree_map(lambda x: x[scene, :n], traj.states)
        collided = np.asarray(traj.h[scene, :n]) < 0
        captions = [[label, text] + (["COLLISION"] if c else []) for c in collided]
        clips.append(video.rollout_frames(
            env, states, captions=captions, intervened=np.asarray(traj.intervened[scene, :n])
        ))
    video.write_mp4(video.side_by_side(clips[0], clips[1], ("nominal", "filtered")), path)
    return path


def register(commands: argparse._SubParsersAction) -> None:
    p = commands.add_parser("demo", help="the shipped Safe Grab General filter vs the nominal (CPU, minutes)")
    p.add_argument("--ckpt", "--checkpoint", dest="ckpt", default=None,
                   help="a trained Safe Grab filter (default: the shipped one; --obs vl: checkpoints/safe_grab/vl_general)")
    p.add_argument("--obs", choices=DEMO_OBS, default="gt",
                   help="gt: the shipped GT filter; vl: a VL filter on live views (its own encoder)")
    p.add_argument("--scenes", type=int, default=10, help="first N of the 50 fixed scenes (default 10)")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help="scene seed (default 7, the paper's)")
    p.add_argument("--selection", choices=safety.SELECTIONS, default="sampling")
    p.add_argument("--no-video", dest="video", action="store_false")
    p.add_argument("--out", default="runs/demo", help="run directory (an earlier demo's files there are replaced)")
    p.set_defaults(func=run_demo)
