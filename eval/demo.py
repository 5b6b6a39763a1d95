"""``mjx-hj demo``: the shipped Safe Grab General filter against the nominal, on the CPU.

Loads ``checkpoints/safe_grab/general`` (trained on one GPU with ``mjx-hj train``), evaluates
the nominal controller and the filtered nominal on the first ``--scenes`` of the paper's fixed
scenes (seed 7), prints SR / CR / IR beside the paper's figures, writes ``results.json`` and an
MP4 of one scene, nominal and filtered side by side (agent view), with the constraint text
and the filter's interventions marked.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from mjx_hj import filter as safety
from mjx_hj.envs import make
from mjx_hj.eval import report
from mjx_hj.eval.rollout import FilteredPolicy, NominalPolicy, evaluate, rollout

TASK = "safe_grab"
REPO_ROOT = Path(__file__).resolve().parents[1]
SHIPPED = REPO_ROOT / "checkpoints" / TASK / "general"


def _row(name: str, selection, metrics, obs="gt") -> dict:
    return {"filter": name, "selection": selection, "obs": obs, **metrics.as_dict()}


def _video_scene(nominal, filtered) -> int:
    """A scene where the nominal collides and the filter does not, else the first collision."""
    nom = [s.collided for s in nominal.summaries]
    fil = [s.collided for s in filtered.summaries]
    for i, (a, b) in enumerate(zip(nom, fil)):
        if a and not b:
            return i
    return int(np.argmax(nom)) if any(nom) else 0


def run_demo(args: argparse.Namespace) -> dict:
    ckpt = Path(args.ckpt)
    if not ckpt.exists():
        raise SystemExit(f"no filter at {ckpt}: train one with `mjx-hj train --task {TASK} --out DIR` "
                         "and pass --ckpt DIR/filter")
    if args.scenes < 1:
        raise SystemExit(f"--scenes must be >= 1, got {args.scenes}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = make(TASK)
    trained = safety.load(str(ckpt))
    if trained.spec.task != TASK or trained.spec.obs_size != env.observation_size:
        raise SystemExit(f"{ckpt} is a {trained.spec.task!r} filter with obs size {trained.spec.obs_size}; "
                         f"the demo needs {TASK!r} with obs size {env.observation_size}")
    config = safety.preset(TASK, selection=args.selection)
    policy = FilteredPolicy(env, safety.from_trained(trained, config))
    start = time.time()
    nominal = evaluate(env, NominalPolicy(env), seed=args.seed, scenes=args.scenes)
    filtered = evaluate(env, policy, seed=args.seed, scenes=args.scenes)
    rows = [_row("nominal", None, nominal.metrics), _row("general", args.selection, filtered.metrics)]
    results = report.build_results(TASK, rows, seeds={"scenes": args.seed, "n_scenes": args.scenes},
                                   configs={"filter": config.__dict__ if hasattr(config, "__dict__") else str(config),
                                            "checkpoint": str(ckpt)})
    report.write_results(out, results)
    print(report.run_table(results))
    print(f"({args.scenes} scenes, seed {args.seed}, {time.time() - start:.0f} s on {jax.default_backend()})")
    if args.video:
        scene = _video_scene(nominal, filtered)
        path = write_side_by_side(env, policy, nominal.keys[scene : scene + 1], out / f"demo_scene{scene}.mp4")
        print(f"video: {path}")
    return results


def write_side_by_side(env, policy, keys, path: Path) -> Path:
    from mjx_hj.envs import video

    nom = rollout(env, NominalPolicy(env), keys, keep_states=True)
    fil = rollout(env, policy, keys, keep_states=True)
    code = np.asarray(nom.states.obs[0, 0, -env.constraint_size:])
    from mjx_hj import constraints

    text = constraints.from_multi_hot(code, TASK).text()
    clips = []
    for traj, label in ((nom, "nominal"), (fil, "filtered")):
        n = int(np.asarray(traj.valid[0]).sum())
        states = jax.tree_util.tree_map(lambda x: x[0, :n], traj.states)
        collided = np.asarray(traj.h[0, :n]) < 0
        captions = [[label, text] + (["COLLISION"] if c else []) for c in collided]
        clips.append(video.rollout_frames(env, states, captions=captions,
                                          intervened=np.asarray(traj.intervened[0, :n])))
    video.write_mp4(video.side_by_side(clips[0], clips[1], ("nominal", "filtered")), path)
    return path


def register(commands) -> None:
    p = commands.add_parser("demo", help="the shipped Safe Grab General filter vs the nominal (CPU, minutes)")
    p.add_argument("--ckpt", default=str(SHIPPED), help="a trained Safe Grab filter (default: the shipped one)")
    p.add_argument("--scenes", type=int, default=10, help="first N of the 50 fixed scenes (default 10)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--selection", choices=("sampling", "direct"), default="sampling")
    p.add_argument("--no-video", dest="video", action="store_false")
    p.add_argument("--out", default="runs/demo")
    p.set_defaults(func=lambda a: (run_demo(a), 0)[1])
