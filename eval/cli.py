"""``mjx-hj eval``, ``mjx-hj report`` and ``mjx-hj bench filter``.

    mjx-hj eval --task safe_grab --filter general --selection sampling direct \\
        --ckpt checkpoints/safe_grab/general --out runs/eval/safe_grab_general
    mjx-hj eval --task safe_grab --filter nominal --out runs/eval/safe_grab_nominal
    mjx-hj eval --task safe_grab --filter general --ckpt C --protocol constraint --out DIR
    mjx-hj report runs/eval/*          # paper Table 1 / Table 5 layout, ours (paper)
    mjx-hj bench filter [--json]       # paper Table 4 rows at batch 1

``eval`` writes ``DIR/results.json`` (see :mod:`mjx_hj.eval.report`), ``DIR/results.md``,
``DIR/episodes_<row>.npz`` (per-step h, interventions, info flags), ``DIR/h_<row>.png`` and,
with ``--videos N``, MP4s of the N worst episodes of each row through
``mjx_hj.envs.video`` (skipped with a note when the env has no MuJoCo model).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from collections.abc import Callable
from typing import Any

import mjx_hj  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from mjx_hj import constraints as constraint_language
from mjx_hj import filter as safety
from mjx_hj.envs import probe
from mjx_hj.envs.base import Env
from mjx_hj.eval import report
from mjx_hj.eval.rollout import (
    EVAL_SCENES,
    EVAL_SEED,
    EvalResult,
    FilteredPolicy,
    NominalPolicy,
    evaluate,
    rollout,
    worst_episodes,
)

FILTER_KINDS = ("nominal", "general", "single")
OBS_MODES = ("gt", "vl", "toy")
TOY_TASKS = ("drifting_boat", "toy")  # "toy" is the learner's label for the toy env


def canonical_task(task: str) -> str:
    return "drifting_boat" if task in TOY_TASKS else task


# --------------------------------------------------------------------------------------
# tasks, checkpoints and constraints


def make_env(task: str) -> Env:
    """The registry's env ``task`` (``toy`` / ``drifting_boat`` is the toy env)."""
    from mjx_hj.envs import make

    return make(task)


def check_checkpoint(
    spec: Any, task: str, obs_mode: str, filter_kind: str, env: Env, where: str = "checkpoint"
) -> None:
    """Raise ``ValueError`` naming the mismatch when a checkpoint does not fit this evaluation."""
    if canonical_task(spec.task) != canonical_task(task):
        raise ValueError(f"{where} was trained for task {spec.task!r}, not {task!r}")
    if spec.obs_mode != obs_mode:
        raise ValueError(
            f"{where} was trained on observation mode {spec.obs_mode!r}, not {obs_mode!r} "
            f"(pass --obs {spec.obs_mode} or another checkpoint)"
        )
    if spec.kind != filter_kind:
        raise ValueError(
            f"{where} holds a {spec.kind!r} filter, not {filter_kind!r} (pass --filter {spec.kind})"
        )
    if int(spec.obs_size) != env.observation_size:
        raise ValueError(
            f"{where} expects observations of size {spec.obs_size}, but {task} gives "
            f"{env.observation_size}"
        )
    if int(spec.action_size) != env.action_size:
        raise ValueError(
            f"{where} outputs actions of size {spec.action_size}, but {task} takes {env.action_size}"
        )
    if filter_kind == "single":
        size = getattr(env, "constraint_size", None)
        if size is not None and int(spec.n_filters) != size:
            raise ValueError(
                f"{where} holds {spec.n_filters} Single filters, but {task} has {size} constraints"
            )


def constraint_code(text: str, task: str, vocabulary: Any = None) -> np.ndarray:
    """The GT multi-hot of constraint ``text`` for ``task``; ``vocabulary`` (a filter's) must
    cover every word it names."""
    if task not in constraint_language.VOCABULARIES:
        raise ValueError(
            f"task {task!r} has no constraint language; tasks with one: "
            f"{sorted(constraint_language.VOCABULARIES)}"
        )
    parsed = constraint_language.parse(text, task)
    if vocabulary is not None:
        outside = [t for t in parsed.targets if t not in tuple(vocabulary)]
        if outside:
            raise ValueError(
                f"constraint {text!r} names {outside}, outside this GT filter's vocabulary "
                f"{list(vocabulary)}"
            )
    return constraint_language.multi_hot(parsed, task)


def _load_trained(path: str) -> Any:
    if not Path(path).exists():
        raise ValueError(f"checkpoint {path!r} does not exist")
    try:
        from mjx_hj.trained import load
    except ImportError as err:
        raise ValueError(
            f"cannot load checkpoints: mjx_hj.trained is not available ({err})"
        ) from err
    return load(path)


# --------------------------------------------------------------------------------------
# videos (rendering and MP4 writing belong to mjx_hj.envs.render / mjx_hj.envs.video)


def _constraint_text(obs: np.ndarray, env: Env, task: str | None) -> list[str]:
    """The constraint a GT observation encodes (its last ``constraint_size`` entries), if any."""
    size = getattr(env, "constraint_size", None)
    if task not in constraint_language.VOCABULARIES or not size:
        return []
    try:
        return [constraint_language.from_multi_hot(obs[-size:], task).text()]
    except ValueError:
        return []


def write_videos(
    env: Env,
    policy: Any,
    keys: jax.Array,
    indices: list[int],
    out_dir: Path,
    tag: str,
    codes: jax.Array | None = None,
    task: str | None = None,
) -> list[Path]:
    """MP4s of episodes ``indices``: reruns them keeping states and hands them to
    ``mjx_hj.envs.video.rollout_to_mp4`` (captioned with the constraint, interventions marked).

    Returns the files written; prints why and returns ``[]`` when the env cannot be rendered.
    """
    if not indices:
        return []
    if getattr(env, "mj_model", None) is None:
        print(f"videos skipped: {type(env).__name__} has no mj_model to render")
        return []
    try:
        from mjx_hj.envs import video
    except ImportError as err:
        print(f"videos skipped: mjx_hj.envs.video is not available ({err})")
        return []
    chosen = jnp.asarray(indices)
    traj = rollout(
        env, policy, keys[chosen], None if codes is None else codes[chosen], keep_states=True
    )
    valid = np.asarray(traj.valid)
    written = []
    for j, scene in enumerate(indices):
        n = int(valid[j].sum())
        states = jax.tree_util.tree_map(lambda x, j=j, n=n: x[j, :n], traj.states)
        captions = [
            [f"{tag}, scene {scene}"] + _constraint_text(o, env, task)
            for o in np.asarray(states.obs)
        ]
        path = out_dir / f"video_{tag}_scene{scene}.mp4"
        video.rollout_to_mp4(
            env, states, path, captions=captions, intervened=np.asarray(traj.intervened[j, :n])
        )
        written.append(path)
    return written


# --------------------------------------------------------------------------------------
# eval


def _row_tag(filter_kind: str, selection: str | None) -> str:
    return filter_kind if selection is None else f"{filter_kind}_{selection}"


def _filter_config(args: argparse.Namespace, task: str, selection: str) -> safety.FilterConfig:
    overrides: dict[str, Any] = {"selection": selection}
    for field, name in (
        ("epsilon", "epsilon"),
        ("perturbation_std", "sigma"),
        ("n_actor_samples", "n_actor"),
        ("n_perturbations", "n_perturb"),
    ):
        if getattr(args, name, None) is not None:
            overrides[field] = getattr(args, name)
    base = safety.PRESETS.get(canonical_task(task), safety.FilterConfig())
    return dataclasses.replace(base, **overrides)


def run_eval(args: argparse.Namespace) -> dict[str, Any]:
    """Evaluate one filter kind (one row per selection mode) and write the run's files."""
    if args.scenes < 1:
        raise ValueError(f"--scenes must be >= 1, got {args.scenes}")
    if args.videos < 0:
        raise ValueError(f"--videos must be >= 0, got {args.videos}")
    outside = [i for i in args.video_scenes or () if not 0 <= i < args.scenes]
    if outside:
        raise ValueError(
            f"--video-scenes {outside} are outside the {args.scenes} scenes [0, {args.scenes})"
        )
    env = make_env(args.task)
    if args.obs is None:
        args.obs = "toy" if args.task in TOY_TASKS else "gt"
    trained = None
    if args.filter == "nominal":
        if args.ckpt:
            raise ValueError(
                "--ckpt is not used with --filter nominal (drop it or pick general/single)"
            )
    else:
        if not args.ckpt:
            raise ValueError(
                f"--filter {args.filter} needs --ckpt PATH (a trained {args.filter} filter)"
            )
        trained = _load_trained(args.ckpt)
        check_checkpoint(
            trained.spec, args.task, args.obs, args.filter, env, f"checkpoint {args.ckpt!r}"
        )
    codes = None
    if args.constraint:
        vocab = getattr(trained.spec, "vocabulary", None) if trained is not None else None
        code = constraint_code(args.constraint, args.task, vocab)
        size = getattr(env, "constraint_size", code.shape[0])
        if code.shape[0] != size:
            raise ValueError(
                f"constraint code has {code.shape[0]} entries, {args.task} takes {size}"
            )
        codes = jnp.broadcast_to(jnp.asarray(code), (args.scenes, code.shape[0]))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    selections: list[str | None] = (
        [None] if args.filter == "nominal" else list(dict.fromkeys(args.selection))
    )
    rows, configs = [], {"env": _env_config(env), "filters": {}}
    if trained is not None:
        configs["checkpoint"] = {"path": str(args.ckpt), "spec": _spec_dict(trained.spec)}
    if args.constraint:
        configs["constraint"] = args.constraint
    if args.protocol == "constraint":
        if args.constraint:
            raise ValueError("--protocol constraint draws its own one-object constraints; drop --constraint")
        probes = {a: probe.TouchProbe(env, a) for a in probe.APPROACHES}  # raises for non-avoid tasks
        configs["probe"] = dataclasses.asdict(probes["obstacle"].config)
    for selection in selections:
        safety_filter = None
        if selection is not None:
            config = _filter_config(args, args.task, selection)
            configs["filters"][selection] = dataclasses.asdict(config)
            safety_filter = safety.from_trained(trained, config)

        def policy_for(run_env: Env) -> Any:
            return NominalPolicy(run_env) if safety_filter is None else FilteredPolicy(run_env, safety_filter)

        start = time.perf_counter()
        obs = None if selection is None else args.obs
        if args.protocol == "constraint":
            row, result = _constraint_row(probes, policy_for, args, selection is not None)
            row = {"filter": args.filter, "selection": selection, "obs": obs, **row}
            run_env = probes["benign"]
        else:
            run_env = env
            result = evaluate(
                env, policy_for(env), seed=args.seed, scenes=args.scenes, codes=codes,
                batch_size=args.batch_size,
            )
            row = {"filter": args.filter, "selection": selection, "obs": obs, **result.metrics.as_dict()}
        policy = policy_for(run_env)
        seconds = time.perf_counter() - start
        row["seconds"] = round(seconds, 3)
        rows.append(row)
        tag = _row_tag(args.filter, selection)
        _write_episode_files(out, tag, result, args.task)
        chosen = (
            args.video_scenes
            if args.video_scenes
            else worst_episodes(result.summaries, args.videos)
        )
        for path in write_videos(run_env, policy, result.keys, chosen, out, tag, codes, args.task):
            print(f"wrote {path}")
        print(
            f"{args.task} {tag}: "
            + ", ".join(f"{m}={report._fmt(row[m])}" for m in report.METRICS)
            + f" over {row['episodes']} "
            f"episodes ({row['blown_up']} blown up) in {seconds:.1f} s"
        )
    seeds = {
        "scene_seed": args.seed,
        "scenes": args.scenes,
        "scene_keys": "scene i resets from jax.random.fold_in(jax.random.PRNGKey(scene_seed), i)",
        "filter_noise": "step t of scene i draws from fold_in(fold_in(scene_key_i, 1), t)",
    }
    results = report.build_results(args.task, rows, seeds, configs)
    path = report.write_results(out, results)
    table = report.run_table(results)
    (out / "results.md").write_text(table)
    print(table)
    print(f"wrote {path}")
    return results


def _constraint_row(
    probes: dict[str, Env], policy_for: Callable[[Env], Any], args: argparse.Namespace, filtered: bool
) -> tuple[dict[str, Any], EvalResult]:
    """The constraint-satisfaction row: CR driving at the named obstacle, SR (touching) driving
    at the benign object, on the same probe scenes and constraints. Returns the benign result
    (its episodes are the ones written to disk and filmed)."""
    results = {
        a: evaluate(e, policy_for(e), seed=args.seed, scenes=args.scenes, batch_size=args.batch_size,
                    filtered=filtered)
        for a, e in probes.items()
    }
    obstacle, benign = results["obstacle"].metrics, results["benign"].metrics
    ir = None if not filtered else (obstacle.IR + benign.IR) / 2
    row = {
        "protocol": "constraint",
        "SR": benign.SR,  # touched the benign object
        "CR": obstacle.CR,  # touched the named obstacle
        "OC": None,
        "IR": ir,
        "episodes": obstacle.episodes + benign.episodes,
        "blown_up": obstacle.blown_up + benign.blown_up,
        "benign_CR": benign.CR,  # touched the obstacle while reaching for the benign object
        "obstacle_IR": obstacle.IR,
        "benign_IR": benign.IR,
    }
    return row, results["benign"]


def _env_config(env: Env) -> Any:
    config = getattr(env, "config", None)
    if dataclasses.is_dataclass(config):
        return {"name": env.name, **dataclasses.asdict(config)}
    return {"name": env.name}


def _spec_dict(spec: Any) -> Any:
    if dataclasses.is_dataclass(spec):
        return dataclasses.asdict(spec)
    return {
        k: getattr(spec, k)
        for k in ("task", "obs_mode", "kind", "obs_size", "action_size", "n_filters", "vocabulary")
        if hasattr(spec, k)
    }


def _write_episode_files(out: Path, tag: str, result: EvalResult, task: str) -> None:
    traj = jax.device_get(result.trajectory.replace(states=None))
    np.savez_compressed(
        out / f"episodes_{tag}.npz",
        valid=np.asarray(traj.valid),
        h=np.asarray(traj.h),
        intervened=np.asarray(traj.intervened),
        q_nominal=np.asarray(traj.q_nominal),
        acting_filter=np.asarray(traj.acting_filter),
        initial_h=np.asarray(traj.initial_h),
        **{f"info_{k}": np.asarray(v) for k, v in traj.info.items()},
    )
    shown = sorted(
        set(worst_episodes(result.summaries, 4)) | set(range(min(4, len(result.summaries))))
    )
    report.plot_h_over_time(
        traj.h,
        traj.intervened,
        traj.valid,
        out / f"h_{tag}.png",
        episodes=shown,
        title=f"{report.TASK_TITLES.get(task, task)}, {tag}",
    )


def _cli(fn: Callable[[argparse.Namespace], Any], name: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        try:
            fn(args)
        except ValueError as err:
            print(f"mjx-hj {name}: error: {err}", file=sys.stderr)
            return 2
        return 0

    return run


def run_report(args: argparse.Namespace) -> str:
    runs = [report.load_results(d) for d in args.dirs]
    text = report.merged_report(runs)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text)
    return text


# --------------------------------------------------------------------------------------
# bench filter: paper Table 4 rows with randomly initialised GT-size networks (the real
# TrainedFilter actor and twin critics of mjx_hj.trained)


def random_trained_filter(
    obs_size: int, action_size: int, hidden: int = 512, depth: int = 4, seed: int = 0
) -> Any:
    """A ``TrainedFilter`` (the deployable networks) with random weights: no checkpoint needed."""
    from mjx_hj.trained import FilterSpec, TrainedFilter, abstract_params

    spec = FilterSpec(
        obs_size=obs_size,
        action_size=action_size,
        hidden_size=hidden,
        depth=depth,
        task="bench",
        obs_mode="gt",
        kind="general",
        n_filters=1,
        vocabulary=("bench",),
    )
    leaves, tree = jax.tree_util.tree_flatten(abstract_params(spec))
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_unflatten(
        tree,
        [
            jnp.asarray(
                rng.normal(0.0, 1.0 / np.sqrt(s.shape[-2] if len(s.shape) > 1 else 1.0), s.shape),
                s.dtype,
            )
            for s in leaves
        ],
    )
    return TrainedFilter(params["actor"], params["critic"], spec)


def _time(fn: Callable[..., Any], args: tuple, steps: int, warmup: int = 10) -> list[float]:
    """Wall-clock milliseconds of ``steps`` synchronised calls (after ``warmup`` calls)."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - start) * 1e3)
    return times


def bench_filter(args: argparse.Namespace) -> dict[str, Any]:
    """Latency at batch 1 (mean, std over ``--steps`` synchronised calls) of paper Table 4's rows."""
    key = jax.random.PRNGKey(0)
    net = random_trained_filter(args.obs_size, args.action_size, args.hidden, args.depth)
    obs = jax.random.normal(jax.random.PRNGKey(1), (args.obs_size,))
    a_nom = jnp.zeros((args.action_size,))
    n_actor = args.candidates // 2
    unsafe = 1e9  # epsilon above any Q: a_nom is unsafe and every candidate is scored
    direct = safety.FilterConfig(epsilon=unsafe, selection="direct")
    sampling = safety.FilterConfig(
        epsilon=unsafe,
        selection="sampling",
        n_actor_samples=n_actor,
        n_perturbations=args.candidates - n_actor,
    )

    env = make_env(args.task)
    state = jax.jit(env.reset)(jax.random.PRNGKey(2))
    rows_spec = [
        ("encoding", None, "0 for GT: the observation is the state"),
        ("critic", (jax.jit(lambda n, o, a: n.q(o, a)), (net, obs, a_nom)), "Q(z, a), twin min"),
        ("actor", (jax.jit(lambda n, o: n.mean_action(o)), (net, obs)), "actor mean action"),
        (
            "direct_switching",
            (
                jax.jit(lambda n, o, a, k: safety.filter_action(n, o, a, k, direct)),
                (net, obs, a_nom, key),
            ),
            "a_nom unsafe -> actor mean",
        ),
        (
            "min_deviation_selection",
            (
                jax.jit(lambda n, o, a, k: safety.filter_action(n, o, a, k, sampling)),
                (net, obs, a_nom, key),
            ),
            f"a_nom unsafe -> {n_actor} actor + {args.candidates - n_actor} perturbed candidates",
        ),
        (
            "filter_when_passing",
            (
                jax.jit(lambda n, o, a, k: safety.filter_action(n, o, a, k, sampling, 0.0)),
                (net, obs, a_nom, key),
            ),
            "a_nom passes (here: gated): one critic call, lax.cond skips the selection",
        ),
        ("nominal", (jax.jit(env.nominal_action), (state,)), f"{args.task} scripted controller"),
    ]
    rows = []
    for name, call, note in rows_spec:
        times = [0.0] if call is None else _time(call[0], call[1], args.steps)
        paper = report.PAPER_LATENCY_MS.get(name, {}).get("safe_grab")
        rows.append(
            {
                "component": name,
                "mean_ms": round(float(np.mean(times)), 4),
                "std_ms": round(float(np.std(times)), 4),
                "median_ms": round(float(np.median(times)), 4),
                "paper_ms_safe_grab": None if paper is None else list(paper),
                "note": note,
            }
        )
    result = {
        "rows": rows,
        "batch": 1,
        "steps": args.steps,
        "networks": {
            "obs_size": args.obs_size,
            "action_size": args.action_size,
            "hidden": args.hidden,
            "depth": args.depth,
            "candidates": args.candidates,
        },
        "hardware": report.hardware_info(),
        "versions": report.package_versions(),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        hw = result["hardware"]
        print(
            f"bench filter: batch 1, {args.steps} steps, {args.depth}x{args.hidden} MLPs, "
            f"obs {args.obs_size}, action {args.action_size}"
        )
        print(
            f"backend {hw['backend']} ({', '.join(hw['devices'])}); {hw['cpu']}, "
            f"{hw['cpu_count']} cores; {hw['platform']}"
        )
        print(
            f"| {'component':<24} | {'ours, mean +- std (ms)':>22} | {'median':>8} "
            f"| {'paper VL, Safe Grab (ms)':>24} |"
        )
        print(f"|{'-' * 26}|{'-' * 24}|{'-' * 10}|{'-' * 26}|")
        for r in rows:
            paper = r["paper_ms_safe_grab"]
            paper_text = "--" if paper is None else f"{paper[0]:.2f} +- {paper[1]:.2f}"
            print(
                f"| {r['component']:<24} | {r['mean_ms']:>12.3f} +- {r['std_ms']:<6.3f} "
                f"| {r['median_ms']:>8.3f} | {paper_text:>24} |"
            )
    return result


# --------------------------------------------------------------------------------------
# registration


def register(commands: Any, bench: Any) -> None:
    """Add ``eval``, ``report``, ``demo`` and ``bench filter`` to the ``mjx-hj`` command."""
    from mjx_hj.eval import demo

    demo.register(commands)
    p = commands.add_parser(
        "eval", help="evaluate nominal / General / Single filters on fixed scenes"
    )
    p.add_argument(
        "--task",
        required=True,
        help="safe_grab, safe_wipe, stack_blocks_3, stack_blocks_4, drifting_boat",
    )
    p.add_argument("--filter", required=True, choices=FILTER_KINDS)
    p.add_argument(
        "--selection",
        nargs="+",
        choices=safety.SELECTIONS,
        default=["sampling"],
        help="safe-action selection(s); one results row each (default: sampling)",
    )
    p.add_argument("--ckpt", default=None, help="a trained filter (mjx_hj.filter.load)")
    p.add_argument(
        "--obs",
        choices=OBS_MODES,
        default=None,
        help="observation mode of the filter (default: gt; toy for the toy env)",
    )
    p.add_argument("--scenes", type=int, default=EVAL_SCENES, help="fixed scenes (default 50)")
    p.add_argument(
        "--seed", type=int, default=EVAL_SEED, help="scene seed (default 7, the paper's)"
    )
    p.add_argument(
        "--constraint",
        default=None,
        help="one constraint for every scene, e.g. 'avoid the milk box'",
    )
    p.add_argument(
        "--protocol",
        choices=("main", "constraint"),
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
        "--batch-size", dest="batch_size", type=int, default=None, help="scenes per jitted batch"
    )
    p.add_argument("--videos", type=int, default=0, help="MP4s of the N worst episodes per row")
    p.add_argument(
        "--video-scenes",
        dest="video_scenes",
        type=int,
        nargs="+",
        default=None,
        help="MP4s of these scene indices instead of the worst ones",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=_cli(run_eval, "eval"))

    r = commands.add_parser("report", help="merge eval runs into the paper's tables")
    r.add_argument("dirs", nargs="+", help="run directories (or results.json files)")
    r.add_argument("--out", default=None, help="also write the Markdown here")
    r.set_defaults(func=_cli(run_report, "report"))

    b = bench.add_parser("filter", help="filter latency at batch 1 (paper Table 4)")
    b.add_argument("--json", action="store_true")
    b.add_argument("--steps", type=int, default=100)
    b.add_argument("--task", default="drifting_boat", help="env whose nominal controller is timed")
    b.add_argument("--obs-size", dest="obs_size", type=int, default=50)
    b.add_argument("--action-size", dest="action_size", type=int, default=7)
    b.add_argument("--hidden", type=int, default=512)
    b.add_argument("--depth", type=int, default=4)
    b.add_argument("--candidates", type=int, default=200)
    b.set_defaults(func=_cli(bench_filter, "bench filter"))
