"""The training loop: one jitted program per epoch, the host only logs and checkpoints.

An epoch (for every member of the population, vmapped):

1. collect ``collect_steps`` steps from ``num_envs`` parallel environments
   (``lax.scan``; finished episodes restart through :func:`mjx_hj.envs.base.reset_where_done`),
   acting with the behaviour mixture of :class:`~mjx_hj.train.config.TrainConfig`;
2. insert the transitions into the device replay buffer;
3. take ``grad_steps`` SAC-HJ gradient steps (``lax.scan``, :mod:`mjx_hj.train.sac_hj`).

*Population.* The whole training state carries a leading member axis and the epoch is
``vmap``-ed over it: a General filter is a population of one; a Single set is one member
per atomic constraint ``k`` (episodes reset with ``env.reset_with_constraint(rng,
one_hot(k))``); a sweep (:mod:`mjx_hj.train.sweep`) is one member per variant. Member
``k``'s PRNG stream is ``fold_in(PRNGKey(seed), index_k)`` (``index_k`` = constraint index
for Single filters, 0 otherwise), so a member trained alone equals the same member
trained in a population.

*Devices.* One code path for 1 or N devices: a 1-D mesh ``('data',)`` over
``jax.devices()``; environments (axis ``N`` of the env state) and the replay buffer's
stream axis are sharded along ``'data'``, parameters and optimiser states are replicated,
and every sampled batch is sharded along ``'data'``, so XLA computes each gradient
data-parallel and averages it with an all-reduce. ``num_envs`` and ``batch_size`` must
divide by the device count. *Multi-host*: call ``jax.distributed.initialize()`` (with
coordinator address, process count and id, or from the cluster's environment) in every
process before anything else touches jax, then run the same ``train(...)`` everywhere:
``jax.devices()`` then spans all hosts, the mesh and shardings above become global, and
orbax writes each checkpoint cooperatively (give every process the same ``out_dir`` on a
shared file system). Only process 0 should print (``jax.process_index() == 0``).

*Around the epochs* (:func:`run` sets them up, :func:`run_epochs` runs them): the
:class:`EpochLogger` s (``history.jsonl``, TensorBoard, a progress bar) are told about every
epoch; a :class:`Clock` (epochs only) or :class:`Budget` (a wall-clock limit) gives the
discount schedule's progress and says when to stop; after every epoch a non-finite loss or
parameter raises :class:`~mjx_hj.errors.NonFiniteError` before anything is saved.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from typing import Any, Callable, Protocol, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from mjx_hj import outputs, validation
from mjx_hj.errors import NonFiniteError
from mjx_hj.safety_filter import pass_through
from mjx_hj.envs.base import ConstrainedEnv, Env, State, Wrapper, reset_where_done, where_envs
from mjx_hj.envs.wrappers import WithConstraint
from mjx_hj.networks import Actor, TwinCritic, mean_action, sample_action
from mjx_hj.train import replay
from mjx_hj.train.checkpoint import RunCheckpoints, refuse_existing_run
from mjx_hj.train.config import SWEEPABLE, Hyper, TrainConfig
from mjx_hj.train.curves import HISTORY_FILE
from mjx_hj.train.sac_hj import Transition, TrainingState, init_training_state, make_learn
from mjx_hj.trained import FilterSpec, TrainedFilter

NOMINAL, ACTOR, FILTERED = 0, 1, 2  # behaviour modes
DATA = "data"


@struct.dataclass
class MemberState:
    """Everything one population member carries from epoch to epoch."""

    training: TrainingState
    env_state: State  # [N, ...]
    mode: jax.Array  # [N] behaviour mode of each environment's current episode
    buffer: replay.ReplayBuffer
    key: jax.Array
    epoch: jax.Array
    # [N, ...] states seen along recent rollouts, episode starts for ``restart_fraction``
    # (None: the config keeps no pool, every episode starts from ``env.reset``)
    restart_pool: Any = None


# Each step a pool slot takes its env's state with this probability: the pool holds a state
# from about the last 1 / RATE = 32 steps of each stream (Safe Grab's nominal needs ~90 steps).
RESTART_POOL_RATE = 1.0 / 32.0


@dataclasses.dataclass(frozen=True)
class ProgramShape:
    """The static part of a config: shapes and loop lengths (changing it recompiles)."""

    num_envs: int
    collect_steps: int
    grad_steps: int
    batch_size: int
    buffer_capacity: int
    hidden_size: int
    depth: int
    segments: int  # transitions per sampled segment (1: the paper's one-step target)
    keeps_restart_pool: bool  # a pool of rollout states to restart episodes from
    objective: str  # the HJ target (mjx_hj.hj.OBJECTIVES), resolved for the env

    @classmethod
    def of(cls, config: TrainConfig, env: Env) -> "ProgramShape":
        values = {f.name: getattr(config, f.name) for f in dataclasses.fields(cls)}
        values["objective"] = objective_of(env, config)
        return cls(**values)


def objective_of(env: Env, config: TrainConfig) -> str:
    """The config's HJ objective, or the env's own (``Env.hj_objective``) when it names none."""
    return config.objective or env.hj_objective


@dataclasses.dataclass(frozen=True)
class Population:
    """Members trained together: configs differing only in sweepable fields."""

    configs: tuple[TrainConfig, ...]
    codes: np.ndarray | None = None  # [P, C] constraint code per member (Single); None: env.reset
    indices: tuple[int, ...] | None = None  # PRNG fold-in index per member

    def __post_init__(self):
        if not self.configs:
            raise ValueError("a population needs at least one member")
        base = self.configs[0]
        for i, c in enumerate(self.configs[1:], 1):
            differ = base.differences(c, ignore=SWEEPABLE + ("single_constraints",))
            if differ:
                raise ValueError(
                    f"population member {i} differs from member 0 in non-sweepable fields: "
                    f"{differ}; only {list(SWEEPABLE)} may vary"
                )
        if self.indices is None:
            object.__setattr__(self, "indices", (0,) * len(self.configs))
        if self.codes is not None and len(self.codes) != len(self.configs):
            raise ValueError(f"{len(self.codes)} codes for {len(self.configs)} members")

    @property
    def size(self) -> int:
        return len(self.configs)

    def code_array(self) -> jax.Array | None:
        """The members' constraint codes as an array (``None``: every reset draws its own)."""
        return None if self.codes is None else jnp.asarray(self.codes)

    def keys(self) -> jax.Array:
        return jnp.stack([
            jax.random.fold_in(jax.random.PRNGKey(c.seed), i) for c, i in zip(self.configs, self.indices)
        ])

    def hyper(self, action_size: int) -> Hyper:
        return jax.tree.map(lambda *x: jnp.stack(x), *(c.hyper(action_size) for c in self.configs))

    def gammas(self, epoch: int, progress: float | None = None) -> jax.Array:
        """Discount of each member at ``epoch`` (or at an explicit training ``progress``)."""
        return jnp.stack([
            c.schedule(c.progress(epoch) if progress is None else min(progress, 1.0)) for c in self.configs
        ]).astype(jnp.float32)


def population_for(env: Env, config: TrainConfig) -> Population:
    """General: one member. Single: one member per atomic constraint (``one_hot(k)``)."""
    if config.filter_kind == "general":
        return Population((config,))
    size = constraint_size(env)
    chosen = config.single_constraints or tuple(range(size))
    bad = [k for k in chosen if not 0 <= k < size]
    if bad:
        raise ValueError(f"single_constraints {bad} outside [0, {size}) for {env.name}")
    codes = np.eye(size, dtype=np.float32)[list(chosen)]
    return Population((config,) * len(chosen), codes, tuple(chosen))


def constraint_size(env: Env) -> int:
    """Entries of ``env``'s constraint code; an env without constraints cannot train Single filters."""
    if not isinstance(env, ConstrainedEnv):
        raise ValueError(
            f"{env.name} is not a ConstrainedEnv (no constraint_size / reset_with_constraint), "
            "so Single filters cannot be trained on it; use filter_kind='general'"
        )
    return int(env.constraint_size)


def draw_modes(key: jax.Array, n: int, hyper: Hyper) -> jax.Array:
    u = jax.random.uniform(key, (n,))
    return jnp.where(
        u < hyper.behaviour_nominal,
        NOMINAL,
        jnp.where(u < hyper.behaviour_nominal + hyper.behaviour_actor, ACTOR, FILTERED),
    ).astype(jnp.int32)


def noise_scales(n: int, hyper: Hyper) -> jax.Array:
    """``[N]`` std of the behaviour's Gaussian action noise per env: env ``e`` of ``n`` gets
    ``exploration_noise * (1 - exploration_noise_spread * (e + 0.5) / n)``, so a spread of 1
    runs the envs from nearly the full noise down to a nearly clean nominal (every mode's
    noisy nominal: the nominal stream and the filtered one)."""
    position = (jnp.arange(n, dtype=jnp.float32) + 0.5) / n
    return hyper.exploration_noise * (1.0 - hyper.exploration_noise_spread * position)


def noisy_nominal(nominal: jax.Array, hyper: Hyper, key: jax.Array) -> jax.Array:
    """The behaviour's noisy nominal ``[N, A]``: per-env noise (:func:`noise_scales`), clipped to
    the action box."""
    scale = noise_scales(nominal.shape[0], hyper)[:, None]
    return jnp.clip(nominal + scale * jax.random.normal(key, nominal.shape), -1, 1)


class Program:
    """The jitted init and epoch of one (env, shape, population size), with shardings."""

    def __init__(self, env: Env, shape: ProgramShape, size: int, with_codes: bool):
        self.env, self.shape, self.size, self.with_codes = env, shape, size, with_codes
        self.mesh = Mesh(np.asarray(jax.devices()), (DATA,))
        devices = self.mesh.size
        for name in ("num_envs", "batch_size"):
            if getattr(shape, name) % devices:
                raise ValueError(f"{name}={getattr(shape, name)} must divide by the {devices} devices")
        if shape.collect_steps > shape.buffer_capacity // shape.num_envs:
            raise ValueError(
                f"collect_steps={shape.collect_steps} exceeds the buffer's "
                f"{shape.buffer_capacity // shape.num_envs} time slots (capacity / num_envs)"
            )
        self.actor = Actor(env.action_size, shape.hidden_size, shape.depth)
        self.critic = TwinCritic(shape.hidden_size, shape.depth)
        self.passthrough = tuple(env.filter_passthrough)
        batch_sharding = NamedSharding(self.mesh, P(DATA))
        self.learn = make_learn(
            self.actor, self.critic, shape.grad_steps, shape.batch_size,
            lambda batch: jax.lax.with_sharding_constraint(batch, batch_sharding), self.passthrough,
            shape.objective, shape.segments,
        )
        example = self._example_args()
        abstract = jax.eval_shape(jax.vmap(self._init_member), *example)
        self.sharding = self._shardings(abstract)
        self.abstract = jax.tree.map(
            lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), abstract, self.sharding
        )
        replicated = NamedSharding(self.mesh, P())
        self.init = jax.jit(jax.vmap(self._init_member), out_shardings=self.sharding)
        self.epoch = jax.jit(
            jax.vmap(self._epoch_member), out_shardings=(self.sharding, replicated), donate_argnums=0
        )
        self.finite = jax.jit(jax.vmap(finite_training))  # per member: {part: all finite}

    def _example_args(self):
        keys = jnp.zeros((self.size, 2), jnp.uint32)
        hyper = TrainConfig().hyper(self.env.action_size)
        hyper = jax.tree.map(lambda x: jnp.broadcast_to(x, (self.size,)), hyper)
        codes = jnp.zeros((self.size, constraint_size(self.env))) if self.with_codes else None
        return keys, hyper, codes

    def _shardings(self, abstract: MemberState) -> MemberState:
        replicated = NamedSharding(self.mesh, P())
        per_env = NamedSharding(self.mesh, P(None, DATA))  # [P, N, ...]
        per_stream = NamedSharding(self.mesh, P(None, None, DATA))  # [P, T, N, ...]
        everywhere = lambda tree, sh: jax.tree.map(lambda _: sh, tree)  # noqa: E731
        return MemberState(
            training=everywhere(abstract.training, replicated),
            env_state=everywhere(abstract.env_state, per_env),
            mode=per_env,
            buffer=replay.ReplayBuffer(
                everywhere(abstract.buffer.data, per_stream), replicated, replicated
            ),
            key=replicated,
            epoch=replicated,
            restart_pool=None if abstract.restart_pool is None else everywhere(abstract.restart_pool, per_env),
        )

    def _env(self, code) -> Env:
        return self.env if code is None else WithConstraint(self.env, code)

    def _init_member(self, key: jax.Array, hyper: Hyper, code) -> MemberState:
        env, n = self._env(code), self.shape.num_envs
        k_params, k_env, k_mode, k_run = jax.random.split(key, 4)
        training = init_training_state(self.actor, self.critic, env.observation_size, hyper, k_params)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, n))
        one = jax.tree.map(lambda x: x[0], env_state)
        action = jnp.zeros((env.action_size,))
        nominal = action if self.passthrough else None
        ended = one.done if self.shape.segments > 1 else None  # multi-step segments are cut at ends
        example = Transition(one.obs, action, one.h, one.obs, one.h, one.done, nominal, nominal, ended)
        return MemberState(
            training=training,
            env_state=env_state,
            mode=draw_modes(k_mode, n, hyper),
            buffer=replay.init(example, self.shape.buffer_capacity, n),
            key=k_run,
            epoch=jnp.zeros((), jnp.int32),
            restart_pool=env_state if self.shape.keeps_restart_pool else None,
        )

    def _behaviour(self, env: Env, training: TrainingState, state: State, mode, hyper: Hyper, key):
        """Per-environment action of the behaviour mixture; returns (action, overridden)."""
        k_noise, k_actor = jax.random.split(key)
        nominal = jax.vmap(env.nominal_action)(state)
        noisy = noisy_nominal(nominal, hyper, k_noise)
        mu, log_std = self.actor.apply(training.actor_params, state.obs)
        sampled, _ = sample_action(mu, log_std, k_actor)
        sampled = pass_through(sampled, nominal, self.passthrough)  # as the runtime filter does
        safe = jnp.min(self.critic.apply(training.critic_params, state.obs, noisy), -1) >= hyper.filter_threshold
        filtered = jnp.where(safe[:, None], noisy, sampled)
        action = jnp.where((mode == ACTOR)[:, None], sampled, jnp.where((mode == FILTERED)[:, None], filtered, noisy))
        may_act = state.info.get("filter_may_act", jnp.ones_like(state.h)) > 0.5
        action = jnp.where(may_act[:, None], action, noisy)
        return action, (mode == FILTERED) & ~safe & may_act, nominal

    def collect(self, env: Env, ms: MemberState, hyper: Hyper, key):
        """``collect_steps`` behaviour steps of all envs (``lax.scan``, auto-reset).

        Returns the env states and modes to continue from, transitions ``[S, N, ...]``
        and collection statistics.
        """
        n = self.shape.num_envs

        def step(carry, key):
            state, mode, pool = carry
            k_act, k_mode, k_reset, k_pool = jax.random.split(key, 4)
            action, overridden, nominal = self._behaviour(env, ms.training, state, mode, hyper, k_act)
            nxt = jax.vmap(env.step)(state, action)
            truncated = nxt.info.get("truncated", jnp.zeros_like(nxt.done))
            keep = bool(self.passthrough)  # a_nom is stored only where the learner needs it
            transition = Transition(
                obs=state.obs,
                action=action,
                h=state.h,
                next_obs=jnp.where(jnp.isfinite(nxt.obs), nxt.obs, 0.0),
                next_h=nxt.h,
                terminal=nxt.done * (1.0 - truncated),
                nominal=nominal if keep else None,
                next_nominal=jnp.nan_to_num(jax.vmap(env.nominal_action)(nxt)) if keep else None,
                ended=nxt.done if self.shape.segments > 1 else None,
            )
            ended = nxt.done > 0.5
            mode = jnp.where(ended, draw_modes(k_mode, n, hyper), mode)
            stats = {
                "collect/unsafe_fraction": jnp.mean(state.h < 0),
                "collect/episodes_ended": jnp.sum(ended),
                "collect/override_fraction": jnp.mean(overridden),
            }
            near = jax.vmap(env.near_goal)(state)
            if near is not None:
                stats["collect/near_goal_fraction"] = jnp.mean(near)
            fresh = reset_where_done(env, nxt, jax.random.split(k_reset, n))
            if pool is not None:
                pool = refresh_restart_pool(pool, nxt, k_pool)
                fresh, restarted = restart_from_pool(fresh, ended, pool, hyper.restart_fraction, k_pool)
                stats["collect/episodes_restarted"] = jnp.sum(restarted)
            return (fresh, mode, pool), (transition, stats)

        keys = jax.random.split(key, self.shape.collect_steps)
        (state, mode, pool), (transitions, stats) = jax.lax.scan(
            step, (ms.env_state, ms.mode, ms.restart_pool), keys
        )
        summed = ("collect/episodes_ended", "collect/episodes_restarted")
        stats = {k: (jnp.sum(v) if k in summed else jnp.mean(v)) for k, v in stats.items()}
        return state, mode, pool, transitions, stats

    def _epoch_member(self, ms: MemberState, hyper: Hyper, gamma, code):
        """One epoch of one member: collect, insert, learn, and probe ``V < 0`` on the buffer."""
        env = self._env(code)
        key, k_collect, k_learn, k_probe = jax.random.split(ms.key, 4)
        env_state, mode, pool, transitions, stats = self.collect(env, ms, hyper, k_collect)
        buffer = replay.insert(ms.buffer, transitions)
        training, learned = self.learn(ms.training, buffer, gamma, hyper, k_learn)
        sample = replay.sample(buffer, k_probe, self.shape.batch_size)
        probe = sample.obs
        mu, _ = self.actor.apply(training.actor_params, probe)
        probe_action = pass_through(mean_action(mu), sample.nominal, self.passthrough)
        value = jnp.min(self.critic.apply(training.critic_params, probe, probe_action), -1)
        metrics = {**learned, **stats, "gamma": gamma, "v_negative_fraction": jnp.mean(value < 0)}
        ms = MemberState(training, env_state, mode, buffer, key, ms.epoch + 1, pool)
        return ms, metrics


def refresh_restart_pool(pool: State, state: State, key: jax.Array) -> State:
    """Each slot takes its env's ``state`` with probability :data:`RESTART_POOL_RATE`, where
    that state is a running one (not an episode's end) with finite margin and observation."""
    running = (state.done < 0.5) & jnp.isfinite(state.h) & jnp.all(jnp.isfinite(state.obs), axis=-1)
    take = running & (jax.random.uniform(jax.random.fold_in(key, 0), running.shape) < RESTART_POOL_RATE)
    return where_envs(take, state, pool)


def restart_from_pool(fresh: State, ended: jax.Array, pool: State, fraction: jax.Array,
                      key: jax.Array) -> tuple[State, jax.Array]:
    """Issue 16's data-coverage lever: of the episodes that just ``ended``, a share
    ``fraction`` continue from a random pool slot's state (any stream's: the transport phase,
    the goal region, near-misses of every behaviour) instead of ``fresh`` (``env.reset``).
    The restored state keeps its episode clock, so the time limit still ends it. Returns the
    states and which envs restarted from the pool."""
    n = ended.shape[0]
    use = ended & (jax.random.uniform(jax.random.fold_in(key, 1), (n,)) < fraction)
    source = jax.random.randint(jax.random.fold_in(key, 2), (n,), 0, n)
    picked = jax.tree.map(lambda x: x[source], pool)
    return where_envs(use, picked, fresh), use


_PROGRAMS: dict[tuple, Program] = {}


def _env_key(env: Env) -> Any:
    """Envs of one class with equal (hashable) configs behave alike, so they share programs.

    A wrapper also depends on the env it wraps, so it is its own key (its ``__hash__``: object
    identity unless the wrapper defines one), as is an env whose config is not hashable.
    """
    if isinstance(env, Wrapper):
        return env
    try:
        hash(env.config)
    except TypeError:
        return env
    return (type(env), env.config)


def program(env: Env, shape: ProgramShape, size: int, with_codes: bool) -> Program:
    """The jitted program, built once per process and reused (tests, sweeps, resumes)."""
    key = (_env_key(env), shape, size, with_codes)
    if key not in _PROGRAMS:
        if len(_PROGRAMS) >= 8:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        _PROGRAMS[key] = Program(env, shape, size, with_codes)
    return _PROGRAMS[key]


@dataclasses.dataclass
class RunResult:
    state: MemberState  # stacked over the population
    history: list[dict[str, Any]]  # per epoch: {"epoch", "metrics": {name: [P] list}, "wall_s"}
    program: Program
    population: Population


def run(
    env: Env,
    population: Population,
    *,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    time_limit_s: float | None = None,
    label: str = "train",
) -> RunResult:
    """Train ``population`` on ``env``; see :func:`train`. Returns the stacked final state.

    ``progress``: a progress bar and, at the end, :func:`summary`. ``stop_after=0`` only builds
    the starting state (fresh, warm-started or restored).
    """
    check_limits(stop_after, time_limit_s, fewest_epochs=0)
    if resume and out_dir is None:
        raise ValueError("resume=True needs out_dir (where the checkpoints are)")
    if out_dir is not None:
        check_out_dir(out_dir, resume, option="out_dir")  # before any work
    config, lead = population.configs[0], jax.process_index() == 0
    prog = program(env, ProgramShape.of(config, env), population.size, population.codes is not None)
    with contextlib.ExitStack() as stack:
        checkpoints = None if out_dir is None else stack.enter_context(run_directory(out_dir, env, population, resume))
        state = starting_state(prog, population, checkpoints, resume)
        start = int(np.asarray(state.epoch)[0])
        end = config.num_epochs if stop_after is None else min(config.num_epochs, start + stop_after)
        loggers = epoch_loggers(stack, out_dir if lead else None, config, start, label, bar=progress and lead)
        clock = Clock() if time_limit_s is None else Budget(time_limit_s, _last_progress(out_dir) if resume else 0.0)
        state, history = run_epochs(prog, population, state, range(start, end), clock, loggers, checkpoints)
    result = RunResult(state, history, prog, population)
    if progress and history and lead:
        print(summary(result, config.num_epochs))
    return result


def run_epochs(
    prog: Program,
    population: Population,
    state: MemberState,
    epochs: range,
    clock: "Clock",
    loggers: Sequence["EpochLogger"],
    checkpoints: RunCheckpoints | None,
    env_steps_per_epoch: int | None = None,
) -> tuple[MemberState, list[dict[str, Any]]]:
    """The ``epochs`` of ``population`` from ``state``: each one logged, checked for non-finite
    values (:func:`check_finite`, before anything is saved) and checkpointed every
    ``checkpoint_every`` epochs, at the end, and when ``clock`` runs out (which ends the call).

    ``prog`` is anything with this module's ``Program``'s ``env``, ``epoch(state, hyper, gammas,
    codes)`` and ``finite`` (the offline learner's program, :mod:`mjx_hj.train.offline`, too);
    ``env_steps_per_epoch`` (per member; default ``config.env_steps_per_epoch``) is what the
    speeds count (0 for a fixed dataset)."""
    config = population.configs[0]
    hyper, codes = population.hyper(prog.env.action_size), population.code_array()
    per_member = config.env_steps_per_epoch if env_steps_per_epoch is None else env_steps_per_epoch
    env_steps, grad_steps = population.size * per_member, population.size * config.grad_steps
    history: list[dict[str, Any]] = []
    clock.start()
    for epoch in epochs:
        tick = time.perf_counter()
        progress = clock.progress(config.progress(epoch), tick)
        state, metrics = prog.epoch(state, hyper, population.gammas(epoch, progress), codes)
        clock.first_epoch_done()
        metrics = {k: np.asarray(v).tolist() for k, v in jax.device_get(metrics).items()}
        wall, done = time.perf_counter() - tick, epoch + 1
        history.append({"epoch": epoch, "metrics": metrics, "wall_s": wall})
        record = EpochRecord(done, epochs.stop, metrics, wall, env_steps / wall, grad_steps / wall, min(progress, 1.0))
        for logger in loggers:
            logger.on_epoch(record)
        check_finite(prog, state, metrics, done, checkpoints)
        out_of_time = clock.out_of_time()
        if checkpoints is not None and (done % config.checkpoint_every == 0 or done == epochs.stop or out_of_time):
            checkpoints.save(done, state)
        if out_of_time:
            break
    return state, history


def check_limits(stop_after: int | None, time_limit_s: float | None, fewest_epochs: int = 1) -> None:
    """``stop_after`` an integer >= ``fewest_epochs``, ``time_limit_s`` finite and >= 0 (None: no limit)."""
    if stop_after is not None:
        validation.integer("stop_after", stop_after, fewest_epochs)
    if time_limit_s is not None:
        validation.in_range("time_limit_s", time_limit_s, 0.0)


def check_out_dir(out_dir: str | os.PathLike, resume: bool, option: str = "--out") -> None:
    """Before any work: ``out_dir`` can be written, and a fresh run would overwrite nothing there."""
    outputs.check_output_dir(out_dir, option)
    if not resume:
        refuse_existing_run(out_dir)


def run_meta(env: Env, population: Population) -> dict[str, Any]:
    """What a checkpoint records about its run (compared on resume, ``run.json``)."""
    return {
        "configs": [json.loads(c.to_json()) for c in population.configs],
        "codes": None if population.codes is None else np.asarray(population.codes).tolist(),
        "indices": list(population.indices),
        "env": env.name,
        "observation_size": env.observation_size,
        "action_size": env.action_size,
        "vocabulary": list(env.vocabulary),
    }


@contextlib.contextmanager
def run_directory(out_dir: str | os.PathLike, env: Env, population: Population, resume: bool,
                  extra_meta: dict[str, Any] | None = None):
    """``out_dir`` (checked by :func:`check_out_dir`) created and its checkpoints opened; a run
    that fails leaves no empty directories (``out_dir`` or ``checkpoints/``) behind.
    ``extra_meta``: more of what the checkpoints record and a resume must match (run_meta's keys
    and these)."""
    with outputs.output_dir(out_dir, option="out_dir") as path:
        checkpoints = RunCheckpoints(str(path), {**run_meta(env, population), **(extra_meta or {})})
        try:
            yield checkpoints
        finally:
            checkpoints.close()


def starting_state(
    prog: Program, population: Population, checkpoints: RunCheckpoints | None, resume: bool
) -> MemberState:
    """The newest intact checkpoint's state (``resume``), or fresh (or warm-started) members;
    a fresh run writes its side files (config.json, ...) once its state is built."""
    if resume:
        return checkpoints.restore(prog.abstract)
    state = prog.init(population.keys(), population.hyper(prog.env.action_size), population.code_array())
    init_from = population.configs[0].init_from
    if init_from:
        state = warm_start(state, prog, prog.env, population, init_from)
    if checkpoints is not None:
        checkpoints.write_side_files()
    return state


# --- non-finite training stops the run ------------------------------------------------------------

LOSSES = ("critic_loss", "actor_loss", "alpha_loss")


def finite_training(training: TrainingState) -> dict[str, jax.Array]:
    """Of one member: whether each network's parameters (and log alpha) are all finite."""
    parts = {
        "actor parameters": training.actor_params,
        "critic parameters": training.critic_params,
        "target critic parameters": training.target_critic_params,
        "log alpha": training.log_alpha,
    }
    return {name: jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))
            for name, tree in parts.items()}


def check_finite(
    prog: Program, state: MemberState, metrics: dict[str, list], epoch: int, checkpoints: RunCheckpoints | None
) -> None:
    """Raise :class:`~mjx_hj.errors.NonFiniteError` naming the epoch, member and metric if any
    member's losses or parameters are not finite; nothing of this epoch is saved then."""
    checks = {name: np.isfinite(np.asarray(metrics[name], np.float64)) for name in LOSSES}
    checks.update(jax.device_get(prog.finite(state.training)))
    for name, ok in checks.items():
        bad = np.flatnonzero(~np.atleast_1d(np.asarray(ok, bool)))
        if bad.size:
            latest = None if checkpoints is None else checkpoints.latest()
            kept = (f"the last good checkpoint (epoch {latest}) stays in {checkpoints.directory}" if latest is not None
                    else "no checkpoint had been saved")
            raise NonFiniteError(
                f"training produced a non-finite {name} in epoch {epoch} (member {int(bad[0])}); stopped without "
                f"saving that epoch or a filter; {kept}; lower the learning rates or cost_scale and train into "
                "a new --out"
            )


# --- what the epochs report to, and the clock they run by ---------------------------------------

@dataclasses.dataclass(frozen=True)
class EpochRecord:
    """What one epoch reports to the :class:`EpochLogger` s."""

    epoch: int  # epochs done, this one included
    end: int  # the epoch this call stops at (unless its clock runs out first)
    metrics: dict[str, list]  # name -> one value per member
    wall_s: float
    env_steps_per_s: float
    grad_steps_per_s: float
    progress: float  # the schedule progress (0..1) the discount was taken at


class EpochLogger(Protocol):
    """Something told about every epoch (brax's ``progress_fn``), closed when the run ends."""

    def on_epoch(self, record: EpochRecord) -> None: ...

    def close(self) -> None: ...


class HistoryLog:
    """``history.jsonl``: one JSON line per epoch, appended across resumes (the training curves' source)."""

    def __init__(self, out_dir: str | os.PathLike):
        self.file = open(os.path.join(out_dir, HISTORY_FILE), "a")

    def on_epoch(self, record: EpochRecord) -> None:
        self.file.write(json.dumps({
            "epoch": record.epoch, "wall_s": record.wall_s, "env_steps_per_s": record.env_steps_per_s,
            "grad_steps_per_s": record.grad_steps_per_s, "metrics": record.metrics, "progress": record.progress,
        }) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class TensorBoardLog:
    """TensorBoard scalars (``out_dir/tensorboard``) every ``every`` epochs and at the end."""

    def __init__(self, out_dir: str | os.PathLike, every: int):
        from tensorboardX import SummaryWriter

        self.writer, self.every = SummaryWriter(os.path.join(out_dir, "tensorboard")), every

    def on_epoch(self, record: EpochRecord) -> None:
        if record.epoch % self.every and record.epoch != record.end:
            return
        self.writer.add_scalar("speed/env_steps_per_s", record.env_steps_per_s, record.epoch)
        self.writer.add_scalar("speed/grad_steps_per_s", record.grad_steps_per_s, record.epoch)
        for name, values in record.metrics.items():
            values = np.atleast_1d(values)
            for k, v in enumerate(values):
                self.writer.add_scalar(name if len(values) == 1 else f"member{k}/{name}", float(v), record.epoch)

    def close(self) -> None:
        self.writer.close()


class ProgressBar:
    """A tqdm bar over all the run's epochs with speed and the members' mean losses."""

    def __init__(self, total: int, initial: int, label: str):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, initial=initial, desc=label, unit="epoch", dynamic_ncols=True)

    def on_epoch(self, record: EpochRecord) -> None:
        mean = {k: float(np.mean(v)) for k, v in record.metrics.items()}
        env = f"env/s {record.env_steps_per_s:,.0f} " if record.env_steps_per_s else ""  # none offline
        self.bar.set_postfix_str(
            f"{env}grad/s {record.grad_steps_per_s:,.0f} "
            f"Lq {mean['critic_loss']:.3g} Lpi {mean['actor_loss']:.3g} "
            f"gamma {mean['gamma']:.3f} alpha {mean['alpha']:.3g} "
            f"V<0 {mean['v_negative_fraction']:.2f}",
            refresh=False,
        )
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def epoch_loggers(
    stack: contextlib.ExitStack, out_dir: str | os.PathLike | None, config: TrainConfig, start: int, label: str,
    bar: bool,
) -> list[EpochLogger]:
    """History and TensorBoard (where ``out_dir`` is given) and a progress bar (``bar``), each
    closed by ``stack``."""
    made: list[Callable[[], EpochLogger]] = []
    if out_dir is not None:
        made += [lambda: HistoryLog(out_dir), lambda: TensorBoardLog(out_dir, config.log_every)]
    if bar:
        made.append(lambda: ProgressBar(config.num_epochs, start, label))
    return [stack.enter_context(contextlib.closing(make())) for make in made]


class Clock:
    """Training progress by epochs (``TrainConfig.progress``), no deadline: a run without a time limit."""

    def start(self) -> None:
        """The epochs begin now."""

    def progress(self, scheduled: float, now: float) -> float:
        """The discount schedule's progress for an epoch starting at ``now`` whose epoch
        progress is ``scheduled``."""
        return scheduled

    def first_epoch_done(self) -> None:
        """Called after every epoch; the first (compiling) one has just ended the first time."""

    def out_of_time(self) -> bool:
        return False


class Budget(Clock):
    """A wall-clock budget of ``seconds`` (compilation included): the call stops after the epoch
    that passes it, and the discount schedule follows the clock over the budget left after the
    call's first (compiling) epoch, from ``resumed_at`` (the progress a resumed run last logged),
    or the epochs' progress where that is further ahead.

    (Counting compilation in made gamma reach 0.99 within 3 epochs when 8 runs compiled side
    by side for 200 s; the critic then locked into V < 0 everywhere: measured.)
    """

    def __init__(self, seconds: float, resumed_at: float = 0.0):
        self.seconds, self.resumed_at = seconds, resumed_at
        self.deadline: float | None = None
        self.clock_from: float | None = None

    def start(self) -> None:
        self.deadline = time.perf_counter() + self.seconds

    def progress(self, scheduled: float, now: float) -> float:
        progress = max(scheduled, self.resumed_at)
        if self.clock_from is not None:
            spent = (now - self.clock_from) / max(self.deadline - self.clock_from, 1e-9)
            progress = max(progress, self.resumed_at + (1.0 - self.resumed_at) * spent)
        return progress

    def first_epoch_done(self) -> None:
        if self.clock_from is None:
            self.clock_from = time.perf_counter()

    def out_of_time(self) -> bool:
        return time.perf_counter() >= self.deadline


def warm_start(state: MemberState, prog: Program, env: Env, population: Population, path: str) -> MemberState:
    """The members' actor, critic and target critic taken from the trained filter at ``path``.

    A General run (or sweep) takes a General filter for every member; a Single run takes a Single
    set with one filter per member, in member order. Sizes must match the run's (errors name each difference).
    """
    from mjx_hj.trained import load

    config = population.configs[0]
    single = config.filter_kind == "single"
    source = load(
        path, obs_size=env.observation_size, action_size=env.action_size, hidden_size=config.hidden_size,
        depth=config.depth, kind=config.filter_kind, n_filters=population.size if single else 1,
    )
    size = population.size  # a General filter starts every member (e.g. of a sweep)
    stacked = (lambda x: x) if single else (lambda x: jnp.broadcast_to(x, (size,) + x.shape))
    training = state.training
    place = lambda params, sharding: jax.device_put(jax.tree.map(stacked, params), sharding)  # noqa: E731
    shard = prog.sharding.training
    training = training.replace(
        actor_params=place(source.actor_params, shard.actor_params),
        critic_params=place(source.critic_params, shard.critic_params),
        target_critic_params=place(source.critic_params, shard.target_critic_params),
    )
    return state.replace(training=training)


def _last_progress(out_dir: str | None) -> float:
    """The schedule progress of the last epoch logged in ``out_dir``'s history (0 if none)."""
    path = None if out_dir is None else os.path.join(out_dir, HISTORY_FILE)
    if path is None or not os.path.exists(path):
        return 0.0
    last = 0.0
    with open(path) as f:
        for line in f:
            try:
                last = float(json.loads(line).get("progress", last))
            except (json.JSONDecodeError, TypeError, ValueError, AttributeError):
                continue
    return min(max(last, 0.0), 1.0)


def summary(result: RunResult, epochs: int) -> str:
    """A few lines: epochs done, steps, speed (after the compiling first epoch), last metrics."""
    history, config = result.history, result.population.configs[0]
    done = history[-1]["epoch"] + 1
    walls = [h["wall_s"] for h in history]
    steady = float(np.median(walls[1:])) if len(walls) > 1 else walls[0]
    p = result.population.size
    last = {k: float(np.mean(v)) for k, v in history[-1]["metrics"].items()}
    return "\n".join([
        f"trained {done}/{epochs} epochs ({p} member{'s' if p > 1 else ''}) in {sum(walls):.1f} s "
        f"(first epoch, with compilation, {walls[0]:.1f} s)",
        f"  env steps {done * p * config.env_steps_per_epoch:,}  grad steps {done * p * config.grad_steps:,}  "
        f"replay ratio {config.replay_ratio:.2f}",
        f"  steady speed: {p * config.env_steps_per_epoch / steady:,.0f} env steps/s, "
        f"{p * config.grad_steps / steady:,.0f} grad steps/s",
        "  last epoch: " + ", ".join(
            f"{k} {last[k]:.4g}" for k in ("critic_loss", "actor_loss", "alpha", "gamma", "v_negative_fraction")
        ),
    ])


def filter_spec(env: Env, config: TrainConfig, n_filters: int, **overrides: Any) -> FilterSpec:
    """The spec of a filter trained on ``env`` with ``config``; ``overrides``: FilterSpec fields
    set otherwise (a VL filter's ``obs_size``, ``vl``, ``config_json``)."""
    values = dict(
        obs_size=env.observation_size,
        action_size=env.action_size,
        hidden_size=config.hidden_size,
        depth=config.depth,
        task=config.task,
        obs_mode=config.obs_mode,
        kind=config.filter_kind,
        n_filters=n_filters,
        vocabulary=tuple(env.vocabulary),
        config_json=config.to_json(),
        storage_dtype=config.storage_dtype,
        passthrough_dims=tuple(env.filter_passthrough),
        objective=objective_of(env, config),
    )
    return FilterSpec(**{**values, **overrides})


def trained_filter(env: Env, result: RunResult, member: int | None = None,
                   spec: dict[str, Any] | None = None) -> TrainedFilter:
    """The filter of one member (``member``), or of all members stacked (``None``; a
    population of one gives an unstacked filter). ``result``: anything with ``state.training``
    and ``population``; ``spec``: :func:`filter_spec` overrides."""
    training = jax.device_get(result.state.training)
    if member is None and result.population.size == 1:
        member = 0  # a set of one filter is a plain (unstacked) filter
    config = result.population.configs[0 if member is None else member]
    take = (lambda x: x) if member is None else (lambda x: x[member])
    n = result.population.size if member is None else 1
    return TrainedFilter(
        jax.tree.map(take, training.actor_params),
        jax.tree.map(take, training.critic_params),
        filter_spec(env, config, n, **(spec or {})),
    )


def train(
    env: Env,
    config: TrainConfig,
    *,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    time_limit_s: float | None = None,
) -> TrainedFilter:
    """Train a General filter, or a stacked set of Single filters, on ``env``.

    ``out_dir``: checkpoints (every ``checkpoint_every`` epochs and at the end),
    ``config.json`` and ``vocabulary.json``, TensorBoard scalars and the final filter
    (``out_dir/filter``). A fresh run refuses a directory that holds a trained filter or
    another run's files (:func:`~mjx_hj.train.checkpoint.refuse_existing_run`).
    ``resume=True`` continues from the newest intact checkpoint there and gives exactly the
    result of an uninterrupted run. ``stop_after`` (>= 1) ends this call after that many
    epochs (with a checkpoint), e.g. to split a run across time-limited jobs; ``time_limit_s``
    (>= 0) ends it after the epoch that passes that many seconds (compilation included), also
    with a checkpoint; its discount schedule then follows the clock over the budget left after
    the first (compiling) epoch, so it anneals fully within the budget, and a resumed
    time-limited run continues from the progress its history last logged (:class:`Budget`).
    ``progress``: a progress bar and a summary at the end. A non-finite loss or parameter
    stops training with :class:`~mjx_hj.errors.NonFiniteError` (no filter saved).
    """
    check_limits(stop_after, time_limit_s)
    population = population_for(env, config)
    result = run(env, population, out_dir=out_dir, resume=resume, progress=progress, stop_after=stop_after,
                 time_limit_s=time_limit_s)
    trained = trained_filter(env, result, member=0 if config.filter_kind == "general" else None)
    if out_dir is not None and jax.process_index() == 0:
        trained.save(os.path.join(os.fspath(out_dir), "filter"))
    return trained
