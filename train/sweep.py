"""Sweeps: K variants of a General filter trained in ONE jitted program by ``vmap``.

A variant may change the discount schedule, the seed and any scalar hyperparameter
(:data:`mjx_hj.train.config.SWEEPABLE`); everything that fixes shapes is shared. Each
variant is a population member (:mod:`mjx_hj.train.loop`), so variant ``k`` of a sweep
equals the same config trained alone. After training, every variant's filter is evaluated
as it would be deployed: :func:`deployed_filter` (the task's preset with *direct switching*,
the paper's "Actor": nominal action where ``Q(z, a_nom) >= epsilon``, else the actor mean,
with the pass-through dimensions, e.g. Safe Grab's gripper, always the nominal's; or, with
``selection="sampling"``, the paper's minimum-deviation "Sampling") runs the
fixed scenes of ``mjx_hj.eval`` through its protocol library, beside the unfiltered nominal.
The members run one after another through one compiled rollout (they share a spec). The
comparison table goes to ``sweep.md`` and ``sweep.json`` in ``out_dir``; a row whose numbers
are not finite is flagged (``nonfinite``) and warned about on stderr.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import sys
from typing import Any, Sequence

import jax
import numpy as np

from mjx_hj import safety_filter as safety
from mjx_hj import validation
from mjx_hj.envs.base import Env
from mjx_hj.eval import protocols
from mjx_hj.eval.rollout import EVAL_SEED
from mjx_hj.safety_filter import SafetyFilter
from mjx_hj.train.config import SWEEPABLE, TrainConfig
from mjx_hj.train.loop import Population, filter_spec, run
from mjx_hj.trained import TrainedFilter

# Static fields a sweep sets for all its variants from the varied values (no variant's label)
SHARED_SHAPE = ("segment_length", "restart_pool")
LEARNING_COLUMNS = ("critic_loss", "actor_loss", "alpha", "gamma", "v_negative_fraction")
FAIL_CLOSED_COUNTS = ("nonfinite_q_steps", "fallback_steps")  # filter counts the metrics may carry


def parse_value(base: TrainConfig, field: str, text: str) -> Any:
    """A sweep value from text, typed like ``base``'s field."""
    if field not in SWEEPABLE:
        raise ValueError(f"cannot sweep {field!r}: sweepable fields are {list(SWEEPABLE)}")
    if field == "discount":
        return text
    if field in ("seed", "n_step"):
        return int(text)
    return float(text)


def variants(base: TrainConfig, vary: dict[str, Sequence[Any]]) -> list[TrainConfig]:
    """The Cartesian product of ``vary`` (field -> values) applied to ``base``."""
    if base.filter_kind != "general":
        raise ValueError("sweeps train General filters (filter_kind='general')")
    for field in vary:
        if field not in SWEEPABLE:
            raise ValueError(f"cannot sweep {field!r}: sweepable fields are {list(SWEEPABLE)}")
    names = list(vary)
    if "n_step" in vary and base.segment_length is None:
        # one program for every member: segments as long as the longest n_step
        base = dataclasses.replace(base, segment_length=max([base.n_step, *vary["n_step"]]))
    if "restart_fraction" in vary and base.restart_pool is None:
        base = dataclasses.replace(base, restart_pool=any(v > 0 for v in [base.restart_fraction, *vary["restart_fraction"]]))
    return [dataclasses.replace(base, **dict(zip(names, combo))) for combo in itertools.product(*vary.values())]


def label(config: TrainConfig, base: TrainConfig) -> str:
    differ = [f.name for f in dataclasses.fields(config)
              if f.name not in SHARED_SHAPE and getattr(config, f.name) != getattr(base, f.name)]
    return ", ".join(f"{name}={getattr(config, name)}" for name in differ) or "base"


def deployed_filter(trained: TrainedFilter, selection: str = "direct") -> SafetyFilter:
    """The filter a sweep member would deploy: the task's preset with ``selection`` (default
    direct switching, the paper's "Actor"; ``"sampling"``: its minimum-deviation "Sampling")
    and the pass-through dimensions the member was trained with."""
    return safety.from_trained(trained, protocols.filter_config(trained.spec.task, selection))


def variant_evaluation(env: Env, trained: TrainedFilter, *, seed: int, episodes: int,
                       selection: str = "direct", keep_states: bool = False) -> protocols.ProtocolResult:
    """One member's deployed filter under the main protocol on the fixed scenes
    ``scene_keys(seed, episodes)`` of :mod:`mjx_hj.eval` (``keep_states``: with its states)."""
    return protocols.evaluate_protocol(env, deployed_filter(trained, selection), scenes=episodes, seed=seed,
                                       keep_states=keep_states)


def evaluate_variant(env: Env, trained: TrainedFilter, *, seed: int, episodes: int,
                     selection: str = "direct") -> dict[str, Any]:
    """:func:`variant_evaluation`'s columns: failure rate, task score (SR) and intervention rate (IR)."""
    return evaluation_columns(variant_evaluation(env, trained, seed=seed, episodes=episodes, selection=selection),
                              "filtered")


def evaluation_columns(evaluation: protocols.ProtocolResult, prefix: str) -> dict[str, Any]:
    """``<prefix>_failure_rate`` (episodes with ``h < 0`` at reset or at any of their steps),
    ``<prefix>_task_score`` (SR; ``None`` where the env scores no task) and, for a filter, its
    ``intervention_rate`` (IR) and the metrics' fail-closed counts."""
    traj = jax.device_get(evaluation.result.trajectory)
    valid = np.asarray(traj.valid, bool)
    failed = ~(np.asarray(traj.initial_h) >= 0) | np.any(valid & ~(np.asarray(traj.h) >= 0), axis=1)
    metrics = evaluation.metrics
    columns: dict[str, Any] = {
        f"{prefix}_failure_rate": float(np.mean(failed)),
        f"{prefix}_task_score": metrics["SR"],
    }
    if metrics["IR"] is not None:
        columns["intervention_rate"] = metrics["IR"]
        columns.update({name: metrics[name] for name in FAIL_CLOSED_COUNTS if name in metrics})
    return columns


def nonfinite_columns(row: dict[str, Any]) -> list[str]:
    """The columns of a sweep row that make it untrustworthy: non-finite numbers, or steps at
    which the critic was non-finite."""
    bad = [name for name, value in row.items() if isinstance(value, float) and not math.isfinite(value)]
    if row.get("nonfinite_q_steps", 0):
        bad.append("nonfinite_q_steps")
    return bad


def flag_nonfinite(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` with ``nonfinite`` set; prints a warning line on stderr when it is true."""
    bad = nonfinite_columns(row)
    row["nonfinite"] = bool(bad)
    if bad:
        print(f"warning: sweep variant {row['variant']} ({row['label']}): not finite: {', '.join(bad)}", file=sys.stderr)
    return row


def sweep(
    env: Env,
    base: TrainConfig,
    configs: Sequence[TrainConfig],
    *,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    eval_episodes: int = 256,
    eval_seed: int = EVAL_SEED,
    time_limit_s: float | None = None,
    selection: str = "direct",
) -> list[dict[str, Any]]:
    """Train ``configs`` together; return (and write to ``out_dir``) one row per variant.

    ``time_limit_s``: train until the epoch that passes that much wall clock (as ``mjx-hj
    train --time-limit``; the discount schedules follow the clock). ``selection``: how the
    deployed filters pick a safe action (:data:`mjx_hj.safety_filter.SELECTIONS`).

    Each row has the variant's last learning numbers, the nominal's and its deployed filter's
    failure rate and task score on the same fixed scenes, its intervention rate, and
    ``nonfinite`` (true, with a warning on stderr, when any of these is not finite).
    """
    validation.integer("--eval-episodes", eval_episodes, 1)
    protocols.filter_config(base.task, selection)  # the preset refuses an unknown selection, before training
    validation.seed("eval_seed", eval_seed)
    population = Population(tuple(configs))
    result = run(env, population, out_dir=out_dir, resume=resume, progress=progress, label="sweep",
                 time_limit_s=time_limit_s)
    # One spec for every member: the filter's shapes and task are shared, so the evaluation
    # compiles once and each member's parameters are its arguments.
    spec = filter_spec(env, base, 1)
    params = jax.device_get((result.state.training.actor_params, result.state.training.critic_params))
    members = [jax.tree.map(lambda x, k=k: x[k], params) for k in range(len(configs))]  # (actor, critic)
    if out_dir is not None and jax.process_index() == 0:  # before the evaluation: nothing trained is lost
        for k, (config, (actor, critic)) in enumerate(zip(configs, members)):
            TrainedFilter(actor, critic, filter_spec(env, config, 1)).save(
                os.path.join(os.fspath(out_dir), "filters", f"variant_{k}")
            )
    nominal = evaluation_columns(
        protocols.evaluate_protocol(env, None, scenes=eval_episodes, seed=eval_seed), "nominal"
    )
    last = result.history[-1]["metrics"] if result.history else {}
    wall = sum(h["wall_s"] for h in result.history)
    rows = []
    for k, (config, (actor, critic)) in enumerate(zip(configs, members)):
        row: dict[str, Any] = {"variant": k, "label": label(config, base)}
        row.update({name: float(last[name][k]) for name in LEARNING_COLUMNS if name in last})
        row.update(nominal)
        row.update(evaluate_variant(env, TrainedFilter(actor, critic, spec), seed=eval_seed, episodes=eval_episodes,
                                    selection=selection))
        rows.append(flag_nonfinite(row))
    if out_dir is not None and jax.process_index() == 0:
        meta = {"variants": len(configs), "train_wall_s": wall, "eval_seed": eval_seed, "eval_episodes": eval_episodes,
                "selection": selection}
        write_table(rows, out_dir, {**meta, "base": json.loads(base.to_json())})
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    columns = list(rows[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = [_cell(row[c]) for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(value: Any) -> str:
    if value is None:
        return "--"
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def write_table(rows: list[dict[str, Any]], out_dir: str | os.PathLike, meta: dict[str, Any]) -> None:
    os.makedirs(out_dir, exist_ok=True)
    # Non-finite numbers are written as null (valid JSON); the row's ``nonfinite`` says so.
    finite_rows = [{k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in row.items()} for row in rows]
    with open(os.path.join(out_dir, "sweep.json"), "w") as f:
        json.dump({**meta, "rows": finite_rows}, f, indent=1, allow_nan=False)
    header = (
        f"# Sweep of {meta['variants']} variants (one program, {meta['train_wall_s']:.1f} s of training)\n\n"
        "Failure and intervention rates and task scores (SR): the same fixed scenes (seed "
        f"{meta['eval_seed']}, {meta['eval_episodes']} episodes) under the nominal alone and under each "
        "variant's deployed filter (the task preset; selection "
        f"{meta.get('selection', 'direct')}: nominal where Q(z, a_nom) >= epsilon, else the actor "
        "mean (direct) or the minimum-deviation candidate (sampling); pass-through dimensions "
        "from the nominal). "
        "`nonfinite`: a learning or evaluation number is not finite (do not trust the row).\n\n"
    )
    with open(os.path.join(out_dir, "sweep.md"), "w") as f:
        f.write(header + markdown(rows) + "\n")
