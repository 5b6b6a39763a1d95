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
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from mjx_hj.filter import pass_through
from mjx_hj.envs.base import ConstrainedEnv, Env, State, Wrapper, reset_where_done
from mjx_hj.envs.wrappers import WithConstraint
from mjx_hj.networks import Actor, TwinCritic, mean_action, sample_action
from mjx_hj.train import replay
from mjx_hj.train.checkpoint import RunCheckpoints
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


@dataclasses.dataclass(frozen=True)
class Shape:
    """The static part of a config: shapes and loop lengths (changing it recompiles)."""

    num_envs: int
    collect_steps: int
    grad_steps: int
    batch_size: int
    buffer_capacity: int
    hidden_size: int
    depth: int
    objective: str  # the HJ target (mjx_hj.hj.OBJECTIVES), resolved for the env

    @classmethod
    def of(cls, config: TrainConfig, env: Env) -> "Shape":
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


class Program:
    """The jitted init and epoch of one (env, shape, population size), with shardings."""

    def __init__(self, env: Env, shape: Shape, size: int, with_codes: bool):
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
            shape.objective,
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
        example = Transition(one.obs, action, one.h, one.obs, one.h, one.done, nominal, nominal)
        return MemberState(
            training=training,
            env_state=env_state,
            mode=draw_modes(k_mode, n, hyper),
            buffer=replay.init(example, self.shape.buffer_capacity, n),
            key=k_run,
            epoch=jnp.zeros((), jnp.int32),
        )

    def _behaviour(self, env: Env, training: TrainingState, state: State, mode, hyper: Hyper, key):
        """Per-environment action of the behaviour mixture; returns (action, overridden)."""
        k_noise, k_actor = jax.random.split(key)
        nominal = jax.vmap(env.nominal_action)(state)
        noisy = jnp.clip(nominal + hyper.exploration_noise * jax.random.normal(k_noise, nominal.shape), -1, 1)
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
            state, mode = carry
            k_act, k_mode, k_reset = jax.random.split(key, 3)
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
            )
            ended = nxt.done > 0.5
            mode = jnp.where(ended, draw_modes(k_mode, n, hyper), mode)
            nxt = reset_where_done(env, nxt, jax.random.split(k_reset, n))
            stats = {
                "collect/unsafe_fraction": jnp.mean(state.h < 0),
                "collect/episodes_ended": jnp.sum(ended),
                "collect/override_fraction": jnp.mean(overridden),
            }
            return (nxt, mode), (transition, stats)

        keys = jax.random.split(key, self.shape.collect_steps)
        (state, mode), (transitions, stats) = jax.lax.scan(step, (ms.env_state, ms.mode), keys)
        stats = {k: (jnp.sum(v) if k.endswith("ended") else jnp.mean(v)) for k, v in stats.items()}
        return state, mode, transitions, stats

    def _epoch_member(self, ms: MemberState, hyper: Hyper, gamma, code):
        """One epoch of one member: collect, insert, learn, and probe ``V < 0`` on the buffer."""
        env = self._env(code)
        key, k_collect, k_learn, k_probe = jax.random.split(ms.key, 4)
        env_state, mode, transitions, stats = self.collect(env, ms, hyper, k_collect)
        buffer = replay.insert(ms.buffer, transitions)
        training, learned = self.learn(ms.training, buffer, gamma, hyper, k_learn)
        sample = replay.sample(buffer, k_probe, self.shape.batch_size)
        probe = sample.obs
        mu, _ = self.actor.apply(training.actor_params, probe)
        probe_action = pass_through(mean_action(mu), sample.nominal, self.passthrough)
        value = jnp.min(self.critic.apply(training.critic_params, probe, probe_action), -1)
        metrics = {**learned, **stats, "gamma": gamma, "v_negative_fraction": jnp.mean(value < 0)}
        ms = MemberState(training, env_state, mode, buffer, key, ms.epoch + 1)
        return ms, metrics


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


def program(env: Env, shape: Shape, size: int, with_codes: bool) -> Program:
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


def vocabulary_of(env: ConstrainedEnv, task: str) -> tuple[str, ...]:
    """The constraint words in multi-hot order: ``env.vocabulary`` (``task`` is unused; the
    env alone defines its words, kept in the signature for existing callers)."""
    del task
    return tuple(env.vocabulary)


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
    """Train ``population`` on ``env``; see :func:`train`. Returns the stacked final state."""
    config = population.configs[0]
    epochs = config.num_epochs
    prog = program(env, Shape.of(config, env), population.size, population.codes is not None)
    codes = None if population.codes is None else jnp.asarray(population.codes)
    hyper = population.hyper(env.action_size)
    with contextlib.ExitStack() as stack:
        checkpoints = None
        if out_dir is not None:
            out_dir = os.path.abspath(os.fspath(out_dir))
            meta = {
                "configs": [json.loads(c.to_json()) for c in population.configs],
                "codes": None if population.codes is None else np.asarray(population.codes).tolist(),
                "indices": list(population.indices),
                "env": env.name,
                "observation_size": env.observation_size,
                "action_size": env.action_size,
                "vocabulary": list(vocabulary_of(env, config.task)),
            }
            checkpoints = RunCheckpoints(out_dir, meta)
            stack.callback(checkpoints.close)
        if resume:
            if checkpoints is None:
                raise ValueError("resume=True needs out_dir (where the checkpoints are)")
            state = checkpoints.restore(prog.abstract)
        else:
            if checkpoints is not None:
                checkpoints.require_fresh()
            state = prog.init(population.keys(), hyper, codes)
            if config.init_from:
                state = warm_start(state, prog, env, population, config.init_from)
        start = int(np.asarray(state.epoch)[0])
        end = epochs if stop_after is None else min(epochs, start + stop_after)
        lead = jax.process_index() == 0
        writer = bar = curve = None
        if out_dir is not None and lead:
            from tensorboardX import SummaryWriter

            # One JSON line per epoch (appended across resumes): the training curves' source.
            curve = stack.enter_context(open(os.path.join(out_dir, HISTORY_FILE), "a"))

            writer = SummaryWriter(os.path.join(out_dir, "tensorboard"))
            stack.callback(writer.close)
        if progress and lead:
            from tqdm.auto import tqdm

            bar = stack.enter_context(tqdm(total=epochs, initial=start, desc=label, unit="epoch", dynamic_ncols=True))
        history: list[dict[str, Any]] = []
        env_steps = population.size * config.env_steps_per_epoch
        grad_steps = population.size * config.grad_steps
        # Wall-clock budget (compilation included): stop after the epoch that passes it. The
        # discount schedule then follows the clock over the budget left after this call's first
        # (compiling) epoch, from where a resumed run had got to, or the epochs if further ahead.
        # (Counting compilation in made gamma reach 0.99 within 3 epochs when 8 runs compiled
        # side by side for 200 s; the critic then locked into V < 0 everywhere: measured.)
        deadline = None if time_limit_s is None else time.perf_counter() + time_limit_s
        resumed_at = _last_progress(out_dir) if (resume and deadline is not None) else 0.0
        clock_from = None
        progress = None
        for epoch in range(start, end):
            tick = time.perf_counter()
            if deadline is not None:
                progress = max(config.progress(epoch), resumed_at)
                if clock_from is not None:
                    spent = (tick - clock_from) / max(deadline - clock_from, 1e-9)
                    progress = max(progress, resumed_at + (1.0 - resumed_at) * spent)
            state, metrics = prog.epoch(state, hyper, population.gammas(epoch, progress), codes)
            if clock_from is None:
                clock_from = time.perf_counter()
            metrics = {k: np.asarray(v).tolist() for k, v in jax.device_get(metrics).items()}
            wall = time.perf_counter() - tick
            history.append({"epoch": epoch, "metrics": metrics, "wall_s": wall})
            done = epoch + 1
            if curve is not None:
                curve.write(json.dumps({
                    "epoch": done, "wall_s": wall, "env_steps_per_s": env_steps / wall,
                    "grad_steps_per_s": grad_steps / wall, "metrics": metrics,
                    "progress": config.progress(epoch) if progress is None else min(progress, 1.0),
                }) + "\n")
                curve.flush()
            if writer is not None and (done % config.log_every == 0 or done == end):
                _log_scalars(writer, metrics, done, env_steps / wall, grad_steps / wall)
            if bar is not None:
                mean = {k: float(np.mean(v)) for k, v in metrics.items()}
                bar.set_postfix_str(
                    f"env/s {env_steps / wall:,.0f} grad/s {grad_steps / wall:,.0f} "
                    f"Lq {mean['critic_loss']:.3g} Lpi {mean['actor_loss']:.3g} "
                    f"gamma {mean['gamma']:.3f} alpha {mean['alpha']:.3g} "
                    f"V<0 {mean['v_negative_fraction']:.2f}",
                    refresh=False,
                )
                bar.update(1)
            out_of_time = deadline is not None and time.perf_counter() >= deadline
            if checkpoints is not None and (done % config.checkpoint_every == 0 or done == end or out_of_time):
                checkpoints.save(done, state)
            if out_of_time:
                break
    result = RunResult(state, history, prog, population)
    if progress and history and jax.process_index() == 0:
        print(summary(result, epochs))
    return result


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


def _log_scalars(writer, metrics: dict[str, list], step: int, env_rate: float, grad_rate: float) -> None:
    writer.add_scalar("speed/env_steps_per_s", env_rate, step)
    writer.add_scalar("speed/grad_steps_per_s", grad_rate, step)
    for name, values in metrics.items():
        values = np.atleast_1d(values)
        for k, v in enumerate(values):
            writer.add_scalar(name if len(values) == 1 else f"member{k}/{name}", float(v), step)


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


def filter_spec(env: Env, config: TrainConfig, n_filters: int) -> FilterSpec:
    return FilterSpec(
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


def trained_filter(env: Env, result: RunResult, member: int | None = None) -> TrainedFilter:
    """The filter of one member (``member``), or of all members stacked (``None``; a
    population of one gives an unstacked filter)."""
    training = jax.device_get(result.state.training)
    if member is None and result.population.size == 1:
        member = 0  # a set of one filter is a plain (unstacked) filter
    config = result.population.configs[0 if member is None else member]
    take = (lambda x: x) if member is None else (lambda x: x[member])
    n = result.population.size if member is None else 1
    return TrainedFilter(
        jax.tree.map(take, training.actor_params),
        jax.tree.map(take, training.critic_params),
        filter_spec(env, config, n),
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
    (``out_dir/filter``). ``resume=True`` continues from the last checkpoint there and
    gives exactly the result of an uninterrupted run. ``stop_after`` ends this call after
    that many epochs (with a checkpoint), e.g. to split a run across time-limited jobs;
    ``time_limit_s`` ends it after the epoch that passes that many seconds (compilation
    included), also with a checkpoint; its discount schedule then follows the clock over the
    budget left after the first (compiling) epoch, so it anneals fully within the budget, and a
    resumed time-limited run continues from the progress its history last logged.
    """
    population = population_for(env, config)
    result = run(env, population, out_dir=out_dir, resume=resume, progress=progress, stop_after=stop_after,
                 time_limit_s=time_limit_s)
    trained = trained_filter(env, result, member=0 if config.filter_kind == "general" else None)
    if out_dir is not None and jax.process_index() == 0:
        trained.save(os.path.join(os.fspath(out_dir), "filter"))
    return trained

