"""Batched, jitted evaluation rollouts of any env of the protocol (``mjx_hj.envs.base``).

A *policy* maps ``(state, key) -> FilterOutput`` (action, intervened, q_nominal,
acting_filter, nonfinite_q, fallback): :class:`NominalPolicy` executes the env's scripted controller,
:class:`FilteredPolicy` passes it through a :class:`mjx_hj.safety_filter.SafetyFilter` (General or
composed Single filters, with sampling or direct selection).

Scenes are fixed: scene ``i`` of seed ``s`` is reset from ``fold_in(PRNGKey(s), i)``
(:func:`scene_keys`; the paper's evaluation seed is 7 and it used 50 scenes), so the first
10 scenes of a 50-scene run are the 10 scenes of a 10-scene run, and every policy sees the
same scenes and constraints. The filter's sampling noise at step ``t`` of scene ``i`` comes
from ``fold_in(fold_in(scene_key, 1), t)``: the same seed gives the same metrics.

One episode is one ``lax.scan`` over ``env.episode_length`` steps, vmapped over scenes.
After the step with ``done`` the state is frozen and the steps are masked (``valid`` is
false), so per-episode summaries only see the episode's own steps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_hj.envs.base import Env, State
from mjx_hj.eval.metrics import (
    EpisodeRecord,
    EpisodeSummary,
    Metrics,
    metrics_from_summaries,
    summarize_episode,
)
from mjx_hj.safety_filter import NO_FILTER, FilterOutput, SafetyFilter

EVAL_SEED = 7  # the paper's evaluation scene-generation seed (Appendix, hyperparameters)
EVAL_SCENES = 50  # the paper evaluates every filter on the same 50 scenes per task
_FILTER_STREAM = 1  # fold_in index of the filter's noise stream inside a scene key


def scene_keys(seed: int = EVAL_SEED, n: int = EVAL_SCENES) -> jax.Array:
    """Keys of the fixed evaluation scenes: ``fold_in(PRNGKey(seed), i)`` for ``i < n``."""
    if n < 1:
        raise ValueError(f"the number of scenes must be >= 1, got {n}")
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n, dtype=jnp.uint32))


class Policy(Protocol):
    def __call__(self, state: State, key: jax.Array) -> FilterOutput: ...


@struct.dataclass
class NominalPolicy:
    """The env's scripted controller, unfiltered."""

    env: Env = struct.field(pytree_node=False)

    def __call__(self, state: State, key: jax.Array) -> FilterOutput:
        action = self.env.nominal_action(state)
        return FilterOutput(
            action=action,
            intervened=jnp.zeros((), bool),
            q_nominal=jnp.full((), jnp.nan, jnp.float32),
            acting_filter=jnp.full((), NO_FILTER, jnp.int32),
            nonfinite_q=jnp.zeros((), bool),  # no critic consulted
            fallback=jnp.zeros((), bool),
        )


@struct.dataclass
class FilteredPolicy:
    """The nominal controller passed through a safety filter, gated by ``filter_may_act``."""

    env: Env = struct.field(pytree_node=False)
    safety_filter: SafetyFilter

    def __call__(self, state: State, key: jax.Array) -> FilterOutput:
        return filtered_output(self.env, self.safety_filter, state, state.obs, key)


def filtered_output(env: Env, safety_filter: SafetyFilter, state: State, obs: jax.Array, key: jax.Array) -> FilterOutput:
    """The nominal of one ``state`` through ``safety_filter`` reading ``obs`` (GT: ``state.obs``;
    VL: the encoded views ``z``), gated by ``filter_may_act``."""
    a_nom = env.nominal_action(state)
    may_act = state.info.get("filter_may_act", jnp.ones(()))
    return safety_filter(obs, a_nom, key, may_act)


@struct.dataclass
class Trajectory:
    """Per-step records ``[E, T]`` of a batch of episodes (small: no simulator state)."""

    valid: jax.Array  # bool: the step belongs to the episode (not after done)
    h: jax.Array  # failure margin after the step
    intervened: jax.Array  # bool
    q_nominal: jax.Array  # Q(z, a_nom) (NaN for the nominal policy)
    acting_filter: jax.Array  # int32, NO_FILTER when a_nom ran
    nonfinite_q: jax.Array  # bool: Q(z, a_nom) was not finite (the filter failed closed)
    fallback: jax.Array  # bool: the filter acted with no qualifying candidate (actor mean / hold)
    info: dict[str, jax.Array]  # the env's per-step info flags
    initial_h: jax.Array  # [E] h at reset
    states: Any = None  # State [E, T, ...] when rolled out with keep_states=True


def reset_scene(env: Env, key: jax.Array, code: jax.Array | None) -> State:
    """Scene ``key`` (under constraint ``code``, if given)."""
    return env.reset(key) if code is None else env.reset_with_constraint(key, code)


def filter_step_key(scene_key: jax.Array, t: jax.Array) -> jax.Array:
    """The filter's noise at step ``t`` of a scene: ``fold_in(fold_in(scene_key, 1), t)``."""
    return jax.random.fold_in(jax.random.fold_in(scene_key, _FILTER_STREAM), t)


def advance(
    env: Env, state: State, alive: jax.Array, out: FilterOutput, keep_states: bool
) -> tuple[State, jax.Array, dict[str, Any]]:
    """One control step of one episode with the policy's output ``out``: the next state
    (frozen once the episode is over), whether it is still alive, and the step's record."""
    stepped = env.step(state, out.action)
    state_next = jax.tree_util.tree_map(lambda new, old: jnp.where(alive, new, old), stepped, state)
    record = dict(
        valid=alive,
        h=stepped.h,
        intervened=jnp.asarray(out.intervened, bool) & alive,
        q_nominal=jnp.asarray(out.q_nominal, jnp.float32),
        acting_filter=jnp.where(alive, out.acting_filter, NO_FILTER).astype(jnp.int32),
        nonfinite_q=jnp.asarray(out.nonfinite_q, bool) & alive,
        fallback=jnp.asarray(out.fallback, bool) & alive,
        info={k: jnp.asarray(v, jnp.float32) for k, v in stepped.info.items()},
    )
    if keep_states:
        record["state"] = stepped
    alive_next = alive & (stepped.done < 0.5)
    return state_next, alive_next, record


def trajectory(rec: dict[str, Any], initial_h: jax.Array) -> Trajectory:
    """The :class:`Trajectory` of stacked step records (:func:`advance`)."""
    return Trajectory(
        valid=rec["valid"],
        h=rec["h"],
        intervened=rec["intervened"],
        q_nominal=rec["q_nominal"],
        acting_filter=rec["acting_filter"],
        nonfinite_q=rec["nonfinite_q"],
        fallback=rec["fallback"],
        info=rec["info"],
        initial_h=initial_h,
        states=rec.get("state"),
    )


def _episode(
    env: Env,
    policy: Policy,
    key: jax.Array,
    code: jax.Array | None,
    steps: int,
    keep_states: bool,
) -> Trajectory:
    state0 = reset_scene(env, key, code)

    def body(carry, t):
        state, alive = carry
        out = policy(state, filter_step_key(key, t))
        state_next, alive_next, record = advance(env, state, alive, out, keep_states)
        return (state_next, alive_next), record

    _, rec = jax.lax.scan(body, (state0, jnp.asarray(True)), jnp.arange(steps))
    return trajectory(rec, state0.h)


def _rollout(env, policy, keys, codes, steps, keep_states):
    if codes is None:
        return jax.vmap(lambda k: _episode(env, policy, k, None, steps, keep_states))(keys)
    return jax.vmap(lambda k, c: _episode(env, policy, k, c, steps, keep_states))(keys, codes)


_rollout_jit = jax.jit(_rollout, static_argnums=(0, 4, 5))


def _is_array_pytree(tree: Any) -> bool:
    return all(
        isinstance(leaf, (jax.Array, np.ndarray, np.generic))
        for leaf in jax.tree_util.tree_leaves(tree)
    )


def _is_hashable(value: Any) -> bool:
    try:
        hash(value)
    except TypeError:
        return False
    return True


def make_rollout(
    env: Env, policy: Policy, steps: int | None = None, keep_states: bool = False
) -> Callable[[jax.Array, jax.Array | None], Trajectory]:
    """A jitted ``(keys [E], codes [E, C] | None) -> Trajectory`` for ``policy`` on ``env``.

    Policies that are pytrees of arrays (``SafetyFilter`` of flax-struct critics) are passed
    as jit arguments (with ``env`` static), so one compiled program serves any parameters of
    the same shapes; anything else (or an unhashable env) is closed over.
    """
    steps = int(env.episode_length if steps is None else steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if _is_array_pytree(policy) and _is_hashable(env):
        return lambda keys, codes=None: _rollout_jit(env, policy, keys, codes, steps, keep_states)
    compiled = jax.jit(lambda keys, codes: _rollout(env, policy, keys, codes, steps, keep_states))
    return lambda keys, codes=None: compiled(keys, codes)


def rollout(
    env: Env,
    policy: Policy,
    keys: jax.Array,
    codes: jax.Array | None = None,
    steps: int | None = None,
    keep_states: bool = False,
) -> Trajectory:
    """Roll ``policy`` out from each key (and constraint code, if given) for one episode."""
    return make_rollout(env, policy, steps, keep_states)(keys, codes)


def episode_records(traj: Trajectory) -> list[EpisodeRecord]:
    """Per-episode records (numpy, trimmed to each episode's valid steps)."""
    host = jax.device_get(traj.replace(states=None))
    valid = np.asarray(host.valid, bool)
    records = []
    for e in range(valid.shape[0]):
        n = int(valid[e].sum())  # valid steps are a prefix
        records.append(
            EpisodeRecord(
                h=np.asarray(host.h[e, :n]),
                intervened=np.asarray(host.intervened[e, :n], bool),
                nonfinite_q=np.asarray(host.nonfinite_q[e, :n], bool),
                fallback=np.asarray(host.fallback[e, :n], bool),
                info={k: np.asarray(v[e, :n]) for k, v in host.info.items()},
            )
        )
    return records


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Metrics of one policy on the fixed scenes, with what they were computed from."""

    metrics: Metrics
    summaries: list[EpisodeSummary]
    records: list[EpisodeRecord]
    trajectory: Trajectory
    keys: jax.Array


def evaluate(
    env: Env,
    policy: Policy,
    *,
    seed: int = EVAL_SEED,
    scenes: int = EVAL_SCENES,
    codes: jax.Array | Sequence[Sequence[float]] | None = None,
    filtered: bool | None = None,
    batch_size: int | None = None,
    keep_states: bool = False,
) -> EvalResult:
    """Roll ``policy`` out on scenes ``scene_keys(seed, scenes)`` and compute SR/CR/OC/IR.

    ``codes`` (``[scenes, C]`` or one ``[C]`` for all) overrides the env's sampled
    constraints; ``batch_size`` bounds how many scenes run at once (default: all).
    ``filtered`` defaults to "the policy is not the nominal" (the nominal's IR is ``None``).
    ``keep_states``: the result's trajectory also holds every step's State (a video of a
    scene then needs no second rollout, and no second compile).
    """
    if filtered is None:
        filtered = not isinstance(policy, NominalPolicy)
    return evaluate_batches(
        make_rollout(env, policy, keep_states=keep_states), seed=seed, scenes=scenes, codes=codes,
        filtered=filtered, batch_size=batch_size,
    )


def evaluate_batches(
    run: Callable[[jax.Array, jax.Array | None], Trajectory],
    *,
    seed: int,
    scenes: int,
    codes: jax.Array | Sequence[Sequence[float]] | None,
    filtered: bool,
    batch_size: int | None,
) -> EvalResult:
    """:func:`evaluate` with any rollout ``run(keys, codes) -> Trajectory`` (the jitted GT
    rollout, or the VL loop of :mod:`mjx_hj.eval.vl_rollout`): scenes, batches and metrics."""
    keys = scene_keys(seed, scenes)
    if codes is not None:
        codes = jnp.asarray(codes, jnp.float32)
        if codes.ndim == 1:
            codes = jnp.broadcast_to(codes, (scenes,) + codes.shape)
        if codes.shape[0] != scenes:
            raise ValueError(f"codes has {codes.shape[0]} rows for {scenes} scenes")
    chunk = scenes if batch_size is None else max(1, int(batch_size))
    parts = []
    for start in range(0, scenes, chunk):
        part_codes = None if codes is None else codes[start : start + chunk]
        parts.append(run(keys[start : start + chunk], part_codes))
    traj = (
        parts[0]
        if len(parts) == 1
        else jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)
    )
    records = episode_records(traj)
    summaries = [summarize_episode(r) for r in records]
    return EvalResult(
        metrics=metrics_from_summaries(summaries, filtered),
        summaries=summaries,
        records=records,
        trajectory=traj,
        keys=keys,
    )


def worst_episodes(summaries: Sequence[EpisodeSummary], n: int) -> list[int]:
    """Indices of the ``n`` worst episodes: blown up, then collided, then lowest score/min h."""

    def badness(i: int) -> tuple:
        s = summaries[i]
        return (
            not s.blown_up,
            not bool(s.collided),
            s.order_correct is not False,
            s.task_score if s.task_score is not None else 0.0,
            s.min_h,
        )

    return sorted(range(len(summaries)), key=badness)[: max(0, n)]
