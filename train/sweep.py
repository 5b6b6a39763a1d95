"""Sweeps: K variants of a General filter trained in ONE jitted program by ``vmap``.

A variant may change the discount schedule, the seed and any scalar hyperparameter
(:data:`mjx_hj.train.config.SWEEPABLE`); everything that fixes shapes is shared. Each
variant is a population member (:mod:`mjx_hj.train.loop`), so variant ``k`` of a sweep
equals the same config trained alone. After training, every variant's filter runs the
same fixed episodes with *direct switching* (nominal action where ``Q(z, a_nom) >=
filter_threshold``, else the actor mean) beside the unfiltered nominal, a quick check
for comparing variants; the paper's evaluation protocols live in ``mjx_hj.eval``. The
comparison table goes to ``sweep.md`` and ``sweep.json`` in ``out_dir``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
from typing import Any, Sequence

import jax
import jax.numpy as jnp

from mjx_hj.envs.base import Env
from mjx_hj.train.config import SWEEPABLE, TrainConfig
from mjx_hj.train.loop import Population, filter_spec, run
from mjx_hj.trained import TrainedFilter

LEARNING_COLUMNS = ("critic_loss", "actor_loss", "alpha", "gamma", "v_negative_fraction")


def parse_value(base: TrainConfig, field: str, text: str) -> Any:
    """A sweep value from text, typed like ``base``'s field."""
    if field not in SWEEPABLE:
        raise ValueError(f"cannot sweep {field!r}: sweepable fields are {list(SWEEPABLE)}")
    if field == "discount":
        return text
    if field == "seed":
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
    return [dataclasses.replace(base, **dict(zip(names, combo))) for combo in itertools.product(*vary.values())]


def label(config: TrainConfig, base: TrainConfig) -> str:
    differ = [f.name for f in dataclasses.fields(config) if getattr(config, f.name) != getattr(base, f.name)]
    return ", ".join(f"{name}={getattr(config, name)}" for name in differ) or "base"


def direct_switching_rollouts(env: Env, trained: TrainedFilter, key: jax.Array, episodes: int) -> dict[str, jax.Array]:
    """Fixed episodes (one per key) under the nominal alone and under direct switching.

    Returns failure rates (an episode fails if ``h < 0`` at any step before it ends),
    the filter's intervention rate, and the mean final ``task_score`` where the env has one.
    """
    threshold = json.loads(trained.spec.config_json).get("filter_threshold", 0.0)
    keys = jax.random.split(key, episodes)

    def rollout(filtered: bool):
        def step(carry, _):
            state, alive, failed, interventions, score = carry
            nominal = jax.vmap(env.nominal_action)(state)
            action = nominal
            intervene = jnp.zeros_like(alive)
            if filtered:
                may_act = state.info.get("filter_may_act", jnp.ones_like(state.h)) > 0.5
                intervene = (trained.q(state.obs, nominal) < threshold) & may_act
                action = jnp.where(intervene[:, None], trained.mean_action(state.obs), nominal)
            nxt = jax.vmap(env.step)(state, action)
            failed = failed | (alive & ((state.h < 0) | (nxt.h < 0)))
            interventions = interventions + (alive & intervene)
            score = jnp.where(alive, nxt.info.get("task_score", jnp.zeros_like(nxt.h)), score)
            alive = alive & (nxt.done < 0.5)
            return (nxt, alive, failed, interventions, score), alive

        state = jax.vmap(env.reset)(keys)
        zeros = jnp.zeros((episodes,), bool)
        init = (state, ~zeros, zeros, jnp.zeros((episodes,)), jnp.zeros((episodes,)))
        (_, _, failed, interventions, score), alive = jax.lax.scan(step, init, None, env.episode_length)
        steps = 1.0 + jnp.sum(alive, axis=0)
        return jnp.mean(failed), jnp.mean(interventions / steps), jnp.mean(score)

    nominal_failure, _, nominal_score = rollout(False)
    failure, intervention, score = rollout(True)
    return {
        "nominal_failure_rate": nominal_failure,
        "filtered_failure_rate": failure,
        "intervention_rate": intervention,
        "nominal_task_score": nominal_score,
        "filtered_task_score": score,
    }


def sweep(
    env: Env,
    base: TrainConfig,
    configs: Sequence[TrainConfig],
    *,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    eval_episodes: int = 256,
    eval_seed: int = 7,
) -> list[dict[str, Any]]:
    """Train ``configs`` together; return (and write to ``out_dir``) one row per variant."""
    population = Population(tuple(configs))
    result = run(env, population, out_dir=out_dir, resume=resume, progress=progress, label="sweep")
    spec = filter_spec(env, base, 1)
    params = jax.device_get((result.state.training.actor_params, result.state.training.critic_params))
    key = jax.random.PRNGKey(eval_seed)
    evaluate = jax.jit(jax.vmap(
        lambda a, c: direct_switching_rollouts(env, TrainedFilter(a, c, spec), key, eval_episodes)
    ))
    evaluation = jax.device_get(evaluate(*params))
    last = result.history[-1]["metrics"] if result.history else {}
    wall = sum(h["wall_s"] for h in result.history)
    rows = []
    for k, config in enumerate(configs):
        row = {"variant": k, "label": label(config, base)}
        row.update({name: float(last[name][k]) for name in LEARNING_COLUMNS if name in last})
        row.update({name: float(values[k]) for name, values in evaluation.items()})
        rows.append(row)
    if out_dir is not None and jax.process_index() == 0:
        for k, config in enumerate(configs):
            actor, critic = jax.tree.map(lambda x, k=k: x[k], params)
            TrainedFilter(actor, critic, filter_spec(env, config, 1)).save(
                os.path.join(os.fspath(out_dir), "filters", f"variant_{k}")
            )
        write_table(rows, out_dir, {"variants": len(configs), "train_wall_s": wall, "base": json.loads(base.to_json())})
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    columns = list(rows[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = [f"{row[c]:.4g}" if isinstance(row[c], float) else str(row[c]) for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_table(rows: list[dict[str, Any]], out_dir: str | os.PathLike, meta: dict[str, Any]) -> None:
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "sweep.json"), "w") as f:
        json.dump({**meta, "rows": rows}, f, indent=1)
    header = (
        f"# Sweep of {meta['variants']} variants (one program, {meta['train_wall_s']:.1f} s of training)\n\n"
        "Failure and intervention rates: the same fixed episodes under the nominal alone and "
        "under each filter with direct switching.\n\n"
    )
    with open(os.path.join(out_dir, "sweep.md"), "w") as f:
        f.write(header + markdown(rows) + "\n")
