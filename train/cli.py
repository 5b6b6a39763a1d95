"""``mjx-hj train``, ``mjx-hj sweep``, ``mjx-hj curves`` and ``mjx-hj bench learner``.

    mjx-hj train --task safe_grab --obs gt --filter general --out runs/grab [--resume]
    mjx-hj train --task safe_grab --obs vl --latents latents/grab [--pooling attention] --out runs/grab_vl
    mjx-hj train --task toy --filter single --out runs/toy --epochs 100 --num-envs 64
    mjx-hj sweep --task toy --out runs/sweep --vary discount=linear:0.5:0.99,constant:0.99 --vary seed=1,2
    mjx-hj bench learner [--task safe_grab] [--json]

Every :class:`~mjx_hj.train.config.TrainConfig` field is an option (``--critic-lr``,
``--num-envs``, ...) with the paper's value as default; the config checks every value. Tasks
come from the registry (``mjx_hj.envs.make``; ``toy`` is the DriftingBoat toy env). ``--obs vl``
trains on a latent dataset of ``mjx-hj latents`` (:mod:`mjx_hj.train.offline`; ``--distill-from``:
:mod:`mjx_hj.train.distill`); the collection options (``--num-envs``, ``--collect-steps``, ...) do
not apply there. Errors are raised, never caught here: the ``mjx-hj`` hub prints them as one line
(exit code 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import types
import typing
from typing import Any

import jax

from mjx_hj import envs, validation
from mjx_hj.safety_filter import FILTER_KINDS, SELECTIONS
from mjx_hj.envs.base import Env
from mjx_hj.hardware import best_time_s, describe, hardware_info
from mjx_hj.train.config import TrainConfig

SET_BY_NAMED_OPTIONS = ("task", "obs_mode", "filter_kind")  # --task / --obs / --filter
BUILT_OBS_MODES = ("gt", "vl")  # of mjx_hj.trained.OBS_MODES, what --obs may choose for MJX tasks
VL_OPTIONS = ("latents", "encoder", "pooling", "distill_from", "distill_expectile")  # train --obs vl only


def _option_type(field: dataclasses.Field):
    """(argparse type, is_tuple) of a TrainConfig field from its annotation."""
    hint = typing.get_type_hints(TrainConfig)[field.name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        hint = args[0]
    if typing.get_origin(hint) is tuple:
        return int, True
    return hint, False


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """One ``--kebab-case`` option per TrainConfig field (defaults: the paper's values)."""
    group = parser.add_argument_group("hyperparameters (defaults: the paper's table)")
    for field in dataclasses.fields(TrainConfig):
        if field.name in SET_BY_NAMED_OPTIONS:
            continue
        kind, is_tuple = _option_type(field)
        flag = "--" + field.name.replace("_", "-")
        if is_tuple:
            group.add_argument(flag, type=lambda s: tuple(int(x) for x in s.split(",")), default=field.default,
                               metavar="K,K,...", help="comma-separated (default: all)")
        else:
            group.add_argument(flag, type=kind, default=field.default, help=f"default: {field.default}")


def obs_mode_for(task: str, requested: str) -> str:
    """The observation mode of ``task``: the toy env observes its own state (``toy``); the MJX
    tasks take ``--obs`` (``gt``, or ``vl``: trained on cached latents)."""
    if requested not in BUILT_OBS_MODES:
        raise ValueError(f"--obs {requested!r} is not one of {list(BUILT_OBS_MODES)}")
    native = envs.native_obs_mode(task)
    if requested == "vl" and native != "gt":
        raise ValueError(f"--obs vl: task {task!r} has no camera views to encode (VL filters need a Panda task)")
    return requested if native == "gt" else native


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    values = {
        f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if f.name not in SET_BY_NAMED_OPTIONS
    }
    obs_mode = obs_mode_for(args.task, args.obs)
    return TrainConfig(task=args.task, obs_mode=obs_mode, filter_kind=getattr(args, "filter", "general"), **values)


def check_train_options(args: argparse.Namespace) -> None:
    """``--stop-after`` >= 1 and ``--time-limit`` > 0 (finite), checked before any work."""
    if args.stop_after is not None:
        validation.integer("--stop-after", args.stop_after, 1)
    if args.time_limit is not None:
        validation.in_range("--time-limit", args.time_limit, 0.0, low_open=True)


def offline_source(args: argparse.Namespace, config: TrainConfig):
    """The latents (and teacher) of ``--obs vl``; None for GT training, which refuses VL options."""
    from mjx_hj.train.offline import OfflineSource

    given = [name for name in VL_OPTIONS if getattr(args, name, None) is not None]
    if config.obs_mode != "vl":
        if given:
            flags = ", ".join("--" + name.replace("_", "-") for name in given)
            raise ValueError(f"{flags}: only for --obs vl (training on cached latents)")
        return None
    if args.latents is None:
        raise ValueError("--obs vl needs --latents DIR (a latent dataset of `mjx-hj latents`)")
    given_expectile = {} if args.distill_expectile is None else {"distill_expectile": args.distill_expectile}
    return OfflineSource(args.latents, pooling=args.pooling or "mean", encoder=args.encoder,
                         distill_from=args.distill_from, **given_expectile)


def run_train(args: argparse.Namespace) -> int:
    from mjx_hj.train.loop import check_out_dir, train

    config = config_from_args(args)
    check_train_options(args)
    source = offline_source(args, config)
    check_out_dir(args.out, args.resume)
    env = envs.make(args.task)
    limits = dict(out_dir=args.out, resume=args.resume, progress=not args.quiet, stop_after=args.stop_after,
                  time_limit_s=args.time_limit)
    if source is None:
        train(env, config, **limits)
    else:
        from mjx_hj.train.offline import train_offline

        train_offline(env, config, source, **limits)
    print(f"filter saved to {os.path.join(args.out, 'filter')}")
    return 0


def run_sweep(args: argparse.Namespace) -> int:
    from mjx_hj.train import sweep
    from mjx_hj.train.loop import check_out_dir

    base = config_from_args(args)
    vary: dict[str, list[Any]] = {}
    for item in args.vary:
        field, sep, values = item.partition("=")
        field = field.replace("-", "_")
        if not sep or not values:
            raise ValueError(f"--vary {item!r}: expected FIELD=V1,V2,...")
        vary[field] = [sweep.parse_value(base, field, v) for v in values.split(",")]
    configs = sweep.variants(base, vary)
    check_train_options(args)
    check_out_dir(args.out, args.resume)
    env = envs.make(args.task)
    rows = sweep.sweep(env, base, configs, out_dir=args.out, resume=args.resume, progress=not args.quiet,
                       eval_episodes=args.eval_episodes, time_limit_s=args.time_limit,
                       selection=args.selection)
    print(sweep.markdown(rows))
    print(f"tables written to {os.path.join(args.out, 'sweep.md')} and sweep.json")
    return 0


def _epoch_time(env: Env, population, repeats: int):
    """(compile + first epoch seconds, best epoch seconds, state) of a population's program."""
    from mjx_hj.train import loop

    tick = time.perf_counter()
    prog = loop.program(env, loop.ProgramShape.of(population.configs[0], env), population.size, False)
    hyper, gammas = population.hyper(env.action_size), population.gammas(0)
    epoch = lambda s: prog.epoch(s, hyper, gammas, None)[0]  # noqa: E731
    state = jax.block_until_ready(epoch(prog.init(population.keys(), hyper, None)))  # compiles
    compile_s = time.perf_counter() - tick
    epoch_s, state = best_time_s(epoch, state, repeats)
    return compile_s, epoch_s, state, prog, hyper, gammas


def hardware_keys() -> dict[str, Any]:
    """:func:`mjx_hj.hardware.hardware_info` under ``hardware``, beside the flat keys earlier
    ``bench learner --json`` output had (``backend``, ``device``, ``devices`` (a count),
    ``cpu_cores``, ``jax``)."""
    info = hardware_info()
    return {
        "backend": info["backend"], "device": info["device"], "devices": info["device_count"],
        "cpu_cores": info["cpu_count"], "jax": info["jax"], "hardware": info,
    }


def bench_learner(env: Env, task: str, config: TrainConfig, repeats: int = 3, sweep: int = 0,
                  progress: typing.Callable[[str], None] | None = None) -> dict[str, Any]:
    """Gradient steps/s of the update alone, env and gradient steps/s of whole epochs, and
    (``sweep = K > 0``) the epoch time of K vmapped variants against one. ``progress`` gets a
    line as each figure is measured (each program compiles on its own: a run cut by a time
    limit still says what it measured)."""
    from mjx_hj.train import loop

    say = progress or (lambda line: None)
    compile_s, epoch_s, state, prog, hyper, gammas = _epoch_time(env, loop.population_for(env, config), repeats)
    epoch_grad_rate, epoch_env_rate = config.grad_steps / epoch_s, config.env_steps_per_epoch / epoch_s
    say(f"epoch: compile {compile_s:.1f} s, {epoch_s:.4f} s an epoch "
        f"({epoch_grad_rate:,.0f} grad steps/s, {epoch_env_rate:,.0f} env steps/s)")

    # The two halves alone: grad_steps SAC-HJ updates on the (filled) buffer, and collection.
    learn = jax.jit(jax.vmap(prog.learn))
    learn_only = lambda s: s.replace(training=learn(s.training, s.buffer, gammas, hyper, s.key)[0])  # noqa: E731
    learn_s, state = best_time_s(learn_only, state, repeats)
    learn_grad_rate = config.grad_steps / learn_s
    say(f"update alone: {learn_grad_rate:,.1f} grad steps/s")
    collect = jax.jit(jax.vmap(lambda ms, hy: prog.collect(env, ms, hy, ms.key)[0]))
    collect_only = lambda s: s.replace(env_state=collect(s, hyper))  # noqa: E731
    collect_s, _ = best_time_s(collect_only, state, repeats)
    collect_env_rate = config.env_steps_per_epoch / collect_s
    say(f"collection alone: {collect_env_rate:,.0f} env steps/s")
    result = {
        "task": task,
        "batch_size": config.batch_size,
        "mlp": f"{config.depth}x{config.hidden_size}",
        "obs_size": env.observation_size,
        "action_size": env.action_size,
        "grad_steps_per_s": round(learn_grad_rate, 1),
        "num_envs": config.num_envs,
        "collect_steps": config.collect_steps,
        "grad_steps_per_epoch": config.grad_steps,
        "epoch_s": round(epoch_s, 4),
        "training_env_steps_per_s": round(epoch_env_rate, 1),
        "training_grad_steps_per_s": round(epoch_grad_rate, 1),
        "collect_env_steps_per_s": round(collect_env_rate, 1),
        "compile_s": round(compile_s, 2),
        "replay_buffer_bytes": int(sum(x.nbytes for x in jax.tree.leaves(state.buffer.data))),
        **hardware_keys(),
    }
    if sweep:
        seeds = loop.Population(tuple(dataclasses.replace(config, seed=config.seed + k) for k in range(sweep)))
        result["sweep_variants"] = sweep
        result["sweep_epoch_s"] = round(_epoch_time(env, seeds, repeats)[1], 4)
        result["sweep_time_ratio"] = round(result["sweep_epoch_s"] / epoch_s, 2)
    return result


def run_bench(args: argparse.Namespace) -> int:
    task = args.task
    config = TrainConfig(
        task=task, obs_mode=obs_mode_for(task, "gt"), num_envs=args.num_envs, collect_steps=args.collect_steps,
        grad_steps=args.grad_steps, batch_size=args.batch_size, hidden_size=args.hidden_size, depth=args.depth,
        buffer_capacity=args.buffer_capacity,
    )
    env = envs.make(task)
    result = bench_learner(env, task, config, args.repeats, args.sweep,
                           progress=lambda line: print(f"bench learner {task}: {line}", file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"bench learner {task}: MLP {result['mlp']}, batch {result['batch_size']}, "
          f"obs {result['obs_size']}, action {result['action_size']}")
    print(f"  gradient steps/s (update alone)   {result['grad_steps_per_s']:,.0f}")
    print(f"  training epoch ({config.num_envs} envs x {config.collect_steps} steps + {config.grad_steps} grad steps): "
          f"{result['epoch_s']:.3f} s")
    print(f"  env steps/s during training       {result['training_env_steps_per_s']:,.0f}")
    print(f"  grad steps/s during training      {result['training_grad_steps_per_s']:,.0f}")
    print(f"  env steps/s of collection alone   {result['collect_env_steps_per_s']:,.0f}")
    print(f"  compile (first epoch)             {result['compile_s']:.1f} s")
    if args.sweep:
        print(f"  sweep of {args.sweep} variants: epoch {result['sweep_epoch_s']:.3f} s, "
              f"{result['sweep_time_ratio']:.2f} x one variant")
    print(f"  hardware: {describe(result['hardware'])}")
    return 0


def run_curves(args: argparse.Namespace) -> int:
    from mjx_hj.train import curves

    history = curves.read_history(args.run)
    info = curves.summary(history)
    out = args.out or os.path.join(args.run if os.path.isdir(args.run) else os.path.dirname(args.run),
                                   "training_curves.png")
    info["plot"] = str(curves.plot(history, out, title=args.title or str(args.run)))
    print(json.dumps(info, indent=1))
    return 0


def run_as_gt(args: argparse.Namespace) -> int:
    """``mjx-hj as-gt``: a gt-encoder VL filter saved as a GT filter (``trained.as_gt_filter``)."""
    from mjx_hj import trained

    converted = trained.as_gt_filter(trained.load(args.ckpt))
    converted.save(args.out)
    print(f"GT {converted.spec.kind} filter for {converted.spec.task} saved to {args.out}")
    return 0


def register(commands: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("curves", help="training curves of a run (history.jsonl) as a PNG and a summary")
    parser.add_argument("run", help="run directory of `mjx-hj train --out`, or its history.jsonl")
    parser.add_argument("--out", default=None, help="PNG path (default: RUN/training_curves.png)")
    parser.add_argument("--title", default=None)
    parser.set_defaults(func=run_curves)
    parser = commands.add_parser("as-gt", help="a VL filter of the gt encoder (e.g. a student distilled on gt latents) "
                                               "saved as the GT filter it is")
    parser.add_argument("--ckpt", required=True, help="the VL filter directory (encoder gt, mean pooling)")
    parser.add_argument("--out", required=True, help="where to write the GT filter")
    parser.set_defaults(func=run_as_gt)
    for name, func, text in (
        ("train", run_train, "train a General filter or a set of Single filters with SAC-HJ"),
        ("sweep", run_sweep, "train K variants (schedules, seeds, scalars) in one program and compare"),
    ):
        parser = commands.add_parser(name, help=text, description=text)
        parser.add_argument("--task", required=True, help="safe_grab, safe_wipe, stack_blocks_3, stack_blocks_4 or toy")
        parser.add_argument("--obs", default="gt", help="observation path: gt, or vl (train only: on --latents)")
        parser.add_argument("--out", required=True, help="run directory (checkpoints, logs, filter)")
        parser.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
        parser.add_argument("--quiet", action="store_true", help="no progress bar or summary")
        if name == "train":
            parser.add_argument("--filter", default="general", choices=FILTER_KINDS)
            vl = parser.add_argument_group("--obs vl (SAC-HJ on a latent dataset of `mjx-hj latents`)")
            vl.add_argument("--latents", default=None, nargs="+", metavar="DIR",
                            help="the latent dataset directory, or several of one encoder whose rows are "
                                 "pooled (an offline set and rounds built with --behaviour-filter)")
            vl.add_argument("--encoder", default=None, metavar="SPEC",
                            help="the encoder the latents must come from (default: whichever built them)")
            vl.add_argument("--pooling", default=None, metavar="mean|modality|attention",
                            help="the filter's pooling (default mean; modality: a mean per modality, on "
                                 "modality or token latents; attention needs token latents)")
            vl.add_argument("--distill-from", default=None, metavar="FILTER",
                            help="distil this GT filter instead of SAC-HJ (a baseline): a General filter, or a Single "
                                 "set composed as the runtime filter composes it")
            vl.add_argument("--distill-expectile", type=float, default=None, metavar="TAU",
                            help="with --distill-from: the critic regresses this expectile of the teacher's "
                                 "value (default 0.5, the squared error; below 0.5 errs on the safe side)")
            parser.add_argument("--stop-after", type=int, default=None, metavar="EPOCHS",
                                help="end this call after that many epochs (checkpointed; --resume continues)")
        else:
            parser.add_argument("--vary", action="append", required=True, metavar="FIELD=V1,V2,...",
                                help="values of a sweepable field; repeat for a Cartesian product")
            parser.add_argument("--eval-episodes", type=int, default=256)
            parser.add_argument("--selection", default="direct", choices=SELECTIONS,
                                help="how each variant's deployed filter picks a safe action (default direct: "
                                     "the paper's Actor; sampling: its minimum-deviation Sampling)")
            parser.set_defaults(stop_after=None)
        parser.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                            help="end training after the epoch that passes SECONDS of wall clock "
                                 "(compilation included; checkpointed; --resume continues; the discount "
                                 "schedule then follows the clock)")
        add_config_options(parser)
        parser.set_defaults(func=func)

    parser = bench.add_parser("learner", help="gradient steps/s and env steps/s during training")
    parser.add_argument("--task", default="safe_grab", help="a registered task (toy: the DriftingBoat toy env)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--hidden-size", type=int, default=512)
    parser.add_argument("--depth", type=int, default=4)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--collect-steps", type=int, default=16)
    parser.add_argument("--grad-steps", type=int, default=64)
    parser.add_argument("--buffer-capacity", type=int, default=200_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sweep", type=int, default=0, metavar="K",
                        help="also time an epoch of K vmapped variants (K = 8: the issue's sweep target)")
    parser.set_defaults(func=run_bench)
