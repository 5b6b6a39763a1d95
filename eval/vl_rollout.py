"""Batched rollouts of VL filters on the fixed scenes: the observation (render + encode) on the host each step, the rest jitted.

The GT rollout (:mod:`mjx_hj.eval.rollout`) is one jitted ``lax.scan``: the filter reads
``state.obs``. A VL filter reads ``z = pool(encoder(views, text, robot state))`` of the same
state, and rendering and the (torch) encoder run on the host, so here the loop over control
steps is a Python loop: each step the :class:`~mjx_hj.vl.observe.VLObserver` observes the
batch's live episodes, then one jitted call (vmapped over scenes) runs the nominal, the filter
on ``z`` and the physics, with the same alive-masking, per-step records
(:func:`mjx_hj.eval.rollout.advance`), filter noise (:func:`~mjx_hj.eval.rollout.filter_step_key`)
and scenes (:func:`~mjx_hj.eval.rollout.scene_keys`) as the GT rollout, so the same
:class:`~mjx_hj.eval.rollout.Trajectory` and :class:`~mjx_hj.eval.rollout.EvalResult` come out
and every metric is computed by the same code.

The loop stops once every episode is over; the remaining steps are filled as invalid
(``valid`` false, the last state repeated), so trajectories have ``episode_length`` steps like
the GT ones. Episodes already over are not observed (their frozen state is not rendered).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import mjx_hj  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from mjx_hj.envs.base import Env, State
from mjx_hj.eval.rollout import (
    EVAL_SCENES,
    EVAL_SEED,
    EvalResult,
    Trajectory,
    advance,
    evaluate_batches,
    filter_step_key,
    filtered_output,
    reset_scene,
    trajectory,
)
from mjx_hj.safety_filter import NO_FILTER, SafetyFilter


_MAX_CACHED = 16  # compiled (env, keep_states) step programs kept per process


@dataclasses.dataclass(frozen=True)
class VLFilteredPolicy:
    """The nominal passed through a safety filter that reads the observer's ``z``."""

    env: Env
    safety_filter: SafetyFilter
    observer: Any  # mjx_hj.vl.observe.VLObserver


def _env_key(env: Env) -> Any:
    """What identifies an env's compiled programs: its class and config (envs of one class with
    equal configs behave alike, mjx_hj.envs.base), so a second ``make(task)`` reuses them;
    wrappers by their own hash."""
    from mjx_hj.envs.base import Wrapper

    return env if isinstance(env, Wrapper) else (type(env), env.config)


def _cached(builder):
    """Cache jitted step functions per (env, keep_states) where the env hashes."""
    compiled: dict[Any, Any] = {}

    def get(env: Env, keep_states: bool):
        try:
            key = (_env_key(env), keep_states)
            hash(key)
        except TypeError:
            return builder(env, keep_states)
        if key not in compiled:
            if len(compiled) >= _MAX_CACHED:
                compiled.pop(next(iter(compiled)))
            compiled[key] = builder(env, keep_states)
        return compiled[key]

    return get


@_cached
def _reset_fn(env: Env, keep_states: bool):
    del keep_states
    return jax.jit(lambda keys, codes: jax.vmap(lambda k, c: reset_scene(env, k, c))(keys, codes)
                   if codes is not None else jax.vmap(lambda k: reset_scene(env, k, None))(keys))


@_cached
def _step_fn(env: Env, keep_states: bool):
    def one(safety_filter, state, alive, z, scene_key, t):
        out = filtered_output(env, safety_filter, state, z, filter_step_key(scene_key, t))
        return advance(env, state, alive, out, keep_states)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, None)))


def _rows(state: State, rows: np.ndarray) -> State:
    return jax.tree_util.tree_map(lambda x: x[rows], state)


def observe_live(observer: Any, state: State, alive: np.ndarray) -> np.ndarray:
    """``z`` of every episode: the observer's input for the live ones, zeros for the rest
    (their step is masked; their frozen, possibly blown-up, state is not rendered)."""
    if alive.all():
        return observer(state)
    z = observer(_rows(state, np.flatnonzero(alive)))
    out = np.zeros((alive.shape[0], *z.shape[1:]), z.dtype)
    out[alive] = z
    return out


def _pad(record: dict[str, Any]) -> dict[str, Any]:
    """A step record after every episode ended: invalid, nothing intervened."""
    false = jnp.zeros_like(record["valid"])
    return {**record, "valid": false, "intervened": false, "nonfinite_q": false, "fallback": false,
            "acting_filter": jnp.full_like(record["acting_filter"], NO_FILTER)}


def vl_rollout(
    env: Env,
    policy: VLFilteredPolicy,
    keys: jax.Array,
    codes: jax.Array | None = None,
    steps: int | None = None,
    keep_states: bool = False,
) -> Trajectory:
    """Roll the VL ``policy`` out from each key (and constraint code, if given) for one episode."""
    steps = int(env.episode_length if steps is None else steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    keys = jnp.asarray(keys)
    state = _reset_fn(env, keep_states)(keys, None if codes is None else jnp.asarray(codes, jnp.float32))
    initial_h = state.h
    step = _step_fn(env, keep_states)
    alive = jnp.ones(keys.shape[:1], bool)
    records = []
    for t in range(steps):
        live = np.asarray(alive)
        if not live.any():  # every episode is over: the rest is padding
            records += [_pad(records[-1])] * (steps - t)
            break
        z = jnp.asarray(observe_live(policy.observer, state, live))
        state, alive, record = step(policy.safety_filter, state, alive, z, keys, jnp.asarray(t, jnp.int32))
        records.append(record)
    rec = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs, axis=1), *records)
    return trajectory(rec, initial_h)


def evaluate_vl(
    env: Env,
    policy: VLFilteredPolicy,
    *,
    seed: int = EVAL_SEED,
    scenes: int = EVAL_SCENES,
    codes: jax.Array | Sequence[Sequence[float]] | None = None,
    filtered: bool = True,
    batch_size: int | None = None,
    keep_states: bool = False,
) -> EvalResult:
    """:func:`mjx_hj.eval.rollout.evaluate` for a VL filter: the same scenes, batches and metrics."""
    return evaluate_batches(
        lambda k, c: vl_rollout(env, policy, k, c, keep_states=keep_states), seed=seed, scenes=scenes, codes=codes,
        filtered=filtered, batch_size=batch_size,
    )
