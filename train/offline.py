"""SAC-HJ on a fixed dataset of cached latents, the paper's VL filters.

The learner of :mod:`mjx_hj.train.sac_hj` (same losses, hyperparameters and discount schedule,
``config.schedule(config.progress(epoch))``) on a latent dataset of ``mjx-hj latents``
(:mod:`mjx_hj.vl.latents`) instead of a replay buffer filled by MJX rollouts: no environment
steps, only gradient steps. Each row ``t`` of the dataset gives one transition

    obs = z_t, action = a_t, h = h(s_t), next_obs = z[next_index_t], next_h = h(s_{t+1}),
    terminal = done_t (1 - truncated_t), nominal = a_nom_t, next_nominal = a_nom[next_index_t]

(``nominal`` only where the env has pass-through entries, ``Env.filter_passthrough``), where
``z`` is the filter input :func:`mjx_hj.vl.pooling.filter_input` (mean: the pooled latent as
cached, ``[D]``; modality: a mean per modality as cached, ``[S * D]``; attention: the tokens
with the mask as last channel, ``[T, D + 1]``, pooled by each network's own learned
:class:`~mjx_hj.vl.pooling.AttentionPooling`).

*Excluded rows.* A row whose episode did not end (``terminal == 0``) but has no successor in the
dataset (``next_index < 0``: a time-limit end, or the last step of a build segment) cannot
bootstrap ``V(s_{t+1})`` and is never sampled; so is a row whose latent, margin, action or
successor latent is not finite (a physics blow-up). Terminal rows need no successor (their target
is ``c h(s_{t+1})``). :class:`LatentTable` reports both fractions (``excluded``).

*Population* (as in :mod:`mjx_hj.train.loop`, whose pieces this reuses: ``Population``, the
epoch loggers, ``Clock``/``Budget``, ``check_finite`` and ``RunCheckpoints``): General = one
member sampling all valid rows; Single = one member per atomic constraint ``k`` sampling the
rows whose GT constraint code is ``one_hot(k)``. One jitted epoch = ``grad_steps`` updates in a
``lax.scan``, vmapped over members; the dataset stays on the device in float16 and each batch is
cast to float32.

*Distillation* (``distill_from``, beyond the paper; :mod:`mjx_hj.train.distill`): the same
epochs, checkpoints and logs, with the update regressing a GT teacher filter instead of the HJ
target.

The saved filter is a :class:`~mjx_hj.trained.TrainedFilter` with ``obs_mode="vl"`` and a
:class:`~mjx_hj.trained.VLSpec` taken from the latents' metadata (``obs_size`` = D, or S * D for
modality pooling's S segments).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from mjx_hj.envs.base import Env
from mjx_hj.networks import Actor, TwinCritic, mean_action
from mjx_hj.safety_filter import pass_through
from mjx_hj.train import loop
from mjx_hj.train.config import Hyper, TrainConfig
from mjx_hj.train.distill import SQUARED_ERROR_EXPECTILE, check_expectile, load_teacher, make_distill_update
from mjx_hj.train.sac_hj import Transition, TrainingState, init_training_state, make_update
from mjx_hj.trained import FilterSpec, TrainedFilter, VLSpec

# Filter pooling -> the latent poolings (latents.json "pooling") it can be trained on.
LATENTS_FOR = {"mean": ("mean", "tokens"), "modality": ("modality", "tokens"), "attention": ("tokens",)}
CHUNK = 4096  # rows per filter_input call while loading token latents


@dataclasses.dataclass(frozen=True)
class OfflineSource:
    """What an offline run learns from besides its :class:`TrainConfig`."""

    # One latent dataset directory (mjx-hj latents --out), or several of one encoder and render
    # settings whose rows are pooled (an offline set plus rounds collected with a VL filter,
    # ``mjx-hj latents --behaviour-filter``); normalised to a tuple of paths.
    latents: str | tuple[str, ...]
    pooling: str = "mean"  # the filter's pooling: mjx_hj.vl.pooling.POOLINGS
    encoder: str | None = None  # the encoder spec the caller expects (None: the latents' own)
    distill_from: str | None = None  # a GT General filter or Single set to distil (mjx_hj.train.distill)
    distill_expectile: float = SQUARED_ERROR_EXPECTILE  # the distilled critic's regression expectile

    def __post_init__(self):
        from mjx_hj.vl.pooling import POOLINGS

        check_expectile(self.distill_expectile)
        if self.distill_expectile != SQUARED_ERROR_EXPECTILE and self.distill_from is None:
            raise ValueError(f"--distill-expectile {self.distill_expectile} needs --distill-from (a teacher to regress)")

        if self.pooling not in POOLINGS:
            raise ValueError(f"--pooling {self.pooling!r} is not one of {list(POOLINGS)}")
        given = (self.latents,) if isinstance(self.latents, (str, os.PathLike)) else tuple(self.latents)
        if not given or not all(isinstance(d, (str, os.PathLike)) and str(d) for d in given):
            raise ValueError(f"latents={self.latents!r}: give one or more latent dataset directories")
        paths = tuple(os.fspath(d) for d in given)
        repeated = sorted({d for d in paths if paths.count(d) > 1})
        if repeated:
            raise ValueError(f"latents: {repeated} given more than once (each dataset's rows count once)")
        object.__setattr__(self, "latents", paths)

    @property
    def described(self) -> str:
        """The latents' directories as one string, for messages."""
        return ", ".join(self.latents)


# --- the dataset ----------------------------------------------------------------------------------

@dataclasses.dataclass
class LatentTable:
    """A latent dataset as the learner reads it (host arrays; :func:`load_table`)."""

    z: np.ndarray  # [N, *input_shape] float16: filter inputs
    obs: np.ndarray  # [N, obs_size] float16: GT observations (codes; the distillation teacher's input)
    action: np.ndarray  # [N, A] float16
    a_nom: np.ndarray  # [N, A] float16
    h: np.ndarray  # [N] float16
    next_h: np.ndarray  # [N] float16
    terminal: np.ndarray  # [N] float16: done * (1 - truncated)
    next_row: np.ndarray  # [N] int32: the successor row (the row itself where there is none)
    valid: np.ndarray  # [N] bool: rows that may be sampled
    vl: VLSpec
    sources: list[dict[str, Any]]  # every dataset's latents.json (with its "_directory"), in order
    excluded: dict[str, float]  # fraction of rows: no_successor, nonfinite

    def __len__(self) -> int:
        return len(self.valid)

    @property
    def metadata(self) -> dict[str, Any]:
        """The first dataset's latents.json (its encoder and render settings are every one's)."""
        return self.sources[0]

    def member_rows(self, codes: np.ndarray | None, vocabulary: tuple[str, ...], indices) -> tuple[np.ndarray, np.ndarray]:
        """``(rows [P, M] int32, counts [P] int32)``: each member's valid rows, padded with its
        first row (``counts`` bounds sampling). ``codes`` None: one member, all valid rows."""
        if codes is None:
            chosen = [np.flatnonzero(self.valid)]
        else:
            size = codes.shape[1]
            have = self.obs[:, -size:].astype(np.float32) > 0.5
            chosen = [np.flatnonzero(self.valid & np.all(have == (code > 0.5), axis=1)) for code in codes]
        for rows, k in zip(chosen, indices):
            if not rows.size:
                what = "valid rows" if codes is None else (
                    f"valid rows whose constraint code is one_hot({k}) ({vocabulary[k]!r}); train a General "
                    "filter or build latents that hold that constraint alone")
                where = ", ".join(m["_directory"] for m in self.sources)
                raise ValueError(f"latents at {where} have no {what}")
        width = max(len(r) for r in chosen)
        table = np.stack([np.concatenate([r, np.full(width - len(r), r[0])]) for r in chosen]).astype(np.int32)
        return table, np.asarray([len(r) for r in chosen], np.int32)


def vl_spec(metadata: dict[str, Any], pooling: str) -> VLSpec:
    """The :class:`VLSpec` of a filter trained with ``pooling`` on latents of ``metadata``."""
    encoder, render = metadata["encoder"], metadata["render"]
    return VLSpec(
        encoder=encoder["spec"], encoder_id=encoder["encoder_id"], encoder_weights_hash=encoder["weights_hash"],
        pooling=pooling, image_size=int(render["size"][0]), multisamples=int(render["multisamples"]),
        views=tuple(render["cameras"]), token_dim=int(encoder["token_dim"]), num_tokens=int(encoder["num_tokens"]),
        segments=latent_segments(metadata) if pooling == "modality" else (),
    )


def latent_segments(metadata: dict[str, Any]) -> tuple[int, ...]:
    """The encoder's token count per modality recorded by a latent build (modality pooling's)."""
    recorded = metadata["encoder"].get("segments")
    if not recorded:
        raise ValueError(f"latents at {metadata.get('_directory', '?')} record no token segments (built before "
                         "modality pooling): rebuild them with `mjx-hj latents --pooling modality`")
    return tuple(int(count) for _, count in recorded)


def check_source(source: OfflineSource, task: str) -> list[dict[str, Any]]:
    """The metadata of each of the latents' directories, after checking they exist, are of
    ``task``, of the expected encoder, hold what ``source.pooling`` needs and, when several are
    given, share one encoder and render settings (one :class:`VLSpec`); each error one line
    naming both sides."""
    metadata = [_check_directory(Path(d), source, task) for d in source.latents]
    first = vl_spec(metadata[0], source.pooling)
    for meta in metadata[1:]:
        differ = first.differences(vl_spec(meta, source.pooling))
        if differ:
            raise ValueError(f"--latents {meta['_directory']} and {metadata[0]['_directory']} come from other "
                             f"encoders or render settings ({'; '.join(differ)}): pool latents of one encoder only")
    return metadata


def _check_directory(directory: Path, source: OfflineSource, task: str) -> dict[str, Any]:
    from mjx_hj.envs import canonical_name
    from mjx_hj.vl.latents import METADATA, open_latents

    if not (directory / METADATA).is_file():
        what = "directory missing" if not directory.is_dir() else f"no {METADATA}"
        raise FileNotFoundError(f"--latents {directory}: no latent dataset there ({what}); build one with "
                                f"`mjx-hj latents --task {task} --out {directory}`")
    metadata = open_latents(directory).metadata
    metadata["_directory"] = str(directory)
    if metadata["task"] != canonical_name(task):
        raise ValueError(f"--latents {directory} holds latents of task {metadata['task']!r}, not of "
                         f"--task {canonical_name(task)!r}")
    built = metadata["encoder"]["spec"]
    if source.encoder is not None and source.encoder.strip() != built.strip():
        raise ValueError(f"--encoder {source.encoder!r} differs from the encoder {built!r} "
                         f"({metadata['encoder']['encoder_id']}) the latents at {directory} were built with")
    if metadata["pooling"] not in LATENTS_FOR[source.pooling]:
        accepted = " or ".join(LATENTS_FOR[source.pooling])
        raise ValueError(f"--pooling {source.pooling} is trained on {accepted} latents, but {directory} holds "
                         f"{metadata['pooling']} ones: build with `mjx-hj latents --pooling "
                         f"{LATENTS_FOR[source.pooling][0]}`")
    if not metadata["shards"]:
        raise ValueError(f"--latents {directory} holds no finished shard yet")
    return metadata


def _finite_rows(x: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(x.reshape(len(x), -1)), axis=1)


def filter_inputs(arrays: dict[str, np.ndarray], pooling: str, segments: tuple[int, ...] = ()) -> np.ndarray:
    """``z`` of every row (float16): pooled latents as cached, or
    :func:`~mjx_hj.vl.pooling.filter_input` of the tokens (in chunks of :data:`CHUNK` rows;
    ``segments``: modality pooling's token counts)."""
    from mjx_hj.vl.pooling import filter_input

    latent = arrays["latent"]
    if "latent_mask" not in arrays:  # pooled latents: z as cached
        return np.asarray(latent, np.float16)
    mask = arrays["latent_mask"]
    parts = [filter_input(latent[i:i + CHUNK].astype(np.float32), mask[i:i + CHUNK], pooling,
                          segments).astype(np.float16)
             for i in range(0, len(latent), CHUNK)]
    return np.concatenate(parts)


def load_table(source: OfflineSource, env: Env, task: str) -> LatentTable:
    """The transitions of ``source.latents`` (checked by :func:`check_source`) for ``env``:
    several datasets' rows one after the other, each row's successor in its own dataset."""
    from mjx_hj.vl.latents import concatenate_rows, open_latents

    metadata = check_source(source, task)
    segments = vl_spec(metadata[0], source.pooling).segments
    parts = []
    for directory in source.latents:
        part = open_latents(directory).arrays()
        if part["obs"].shape[1] != env.observation_size or part["action"].shape[1] != env.action_size:
            raise ValueError(f"latents at {directory}: obs {part['obs'].shape[1]} / action "
                             f"{part['action'].shape[1]} entries, {env.name} has {env.observation_size} / "
                             f"{env.action_size}")
        parts.append((part, filter_inputs(part, source.pooling, segments)))
    if len(parts) == 1:
        arrays = parts[0][0]
    else:  # the latents themselves are already in z
        arrays = concatenate_rows([p for p, _ in parts], [k for k in parts[0][0] if not k.startswith("latent")])
    obs = arrays["obs"]
    z = np.concatenate([z for _, z in parts]) if len(parts) > 1 else parts[0][1]
    n = len(z)
    terminal = (arrays["done"].astype(np.float32) * (1.0 - arrays["truncated"].astype(np.float32))).astype(np.float16)
    nxt = arrays["next_index"].astype(np.int64)
    has_next = nxt >= 0
    next_row = np.where(has_next, nxt, np.arange(n)).astype(np.int32)
    no_successor = ~has_next & (terminal < 0.5)
    finite = (_finite_rows(z) & np.isfinite(arrays["h"]) & _finite_rows(arrays["action"])
              & _finite_rows(arrays["a_nom"]))
    finite &= ~has_next | (finite[next_row] & np.isfinite(arrays["h"][next_row]))
    valid = ~no_successor & finite
    return LatentTable(
        z=z, obs=obs, action=arrays["action"], a_nom=arrays["a_nom"], h=arrays["h"], next_h=arrays["next_h"],
        terminal=terminal, next_row=next_row, valid=valid, vl=vl_spec(metadata[0], source.pooling), sources=metadata,
        excluded={"no_successor": float(np.mean(no_successor)), "nonfinite": float(np.mean(~no_successor & ~finite))},
    )


@struct.dataclass
class OfflineData:
    """The dataset on the device (float16, int32 links) and, for distillation, the teacher."""

    z: jax.Array
    action: jax.Array
    h: jax.Array
    next_h: jax.Array
    terminal: jax.Array
    next_row: jax.Array
    a_nom: Any = None  # only where the env has pass-through entries (or a teacher needs it)
    gt_obs: Any = None  # distillation: the teacher's input
    teacher: Any = None  # distillation: the GT TrainedFilter


@struct.dataclass
class Batch:
    """What one update reads: the SAC-HJ transition, and for distillation the GT observations
    and the teacher (a reference to its parameters, not a copy)."""

    transition: Transition
    gt_obs: Any = None
    teacher: Any = None


def gather(data: OfflineData, rows: jax.Array) -> Batch:
    """The transitions of dataset ``rows``, cast to float32."""
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    nxt = data.next_row[rows]
    nominal = None if data.a_nom is None else (f32(data.a_nom[rows]), f32(data.a_nom[nxt]))
    transition = Transition(
        obs=f32(data.z[rows]), action=f32(data.action[rows]), h=f32(data.h[rows]), next_obs=f32(data.z[nxt]),
        next_h=f32(data.next_h[rows]), terminal=f32(data.terminal[rows]),
        nominal=None if nominal is None else nominal[0], next_nominal=None if nominal is None else nominal[1],
    )
    return Batch(transition, None if data.gt_obs is None else f32(data.gt_obs[rows]), data.teacher)


def sample_rows(rows: jax.Array, count: jax.Array, key: jax.Array, batch_size: int) -> jax.Array:
    """``batch_size`` rows drawn uniformly (with replacement) from one member's ``rows[:count]``."""
    return rows[jax.random.randint(key, (batch_size,), 0, count)]


# --- the program ----------------------------------------------------------------------------------

@struct.dataclass
class OfflineState:
    """What one member carries from epoch to epoch (all of it checkpointed)."""

    training: TrainingState
    key: jax.Array
    epoch: jax.Array


Update = Callable[[TrainingState, Batch, jax.Array, Hyper, jax.Array], tuple[TrainingState, dict]]


@dataclasses.dataclass(frozen=True)
class OfflineShape:
    """The static part of an offline run (changing it recompiles)."""

    grad_steps: int
    batch_size: int
    hidden_size: int
    depth: int
    objective: str
    input_shape: tuple[int, ...]
    network_pooling: str | None
    distill: FilterSpec | None  # the teacher's spec (distillation), else None
    distill_expectile: float = SQUARED_ERROR_EXPECTILE  # distillation: the critic's regression expectile


class OfflineProgram:
    """The jitted init and epoch of one (env, shape, population size); the data is an argument."""

    def __init__(self, env: Env, shape: OfflineShape, size: int):
        self.env, self.shape, self.size = env, shape, size
        self.mesh = Mesh(np.asarray(jax.devices()), (loop.DATA,))
        if shape.batch_size % self.mesh.size:
            raise ValueError(f"batch_size={shape.batch_size} must divide by the {self.mesh.size} devices")
        self.actor = Actor(env.action_size, shape.hidden_size, shape.depth, pooling=shape.network_pooling)
        self.critic = TwinCritic(shape.hidden_size, shape.depth, pooling=shape.network_pooling)
        self.passthrough = tuple(env.filter_passthrough)
        self.update = self._make_update()
        batch_sharding = NamedSharding(self.mesh, P(loop.DATA))
        self.constrain = lambda batch: jax.lax.with_sharding_constraint(batch, batch_sharding)  # noqa: E731
        self.replicated = NamedSharding(self.mesh, P())
        keys = jnp.zeros((size, 2), jnp.uint32)
        hyper = jax.tree.map(lambda x: jnp.broadcast_to(x, (size,)), TrainConfig().hyper(env.action_size))
        abstract = jax.eval_shape(jax.vmap(self._init_member), keys, hyper)
        self.sharding = jax.tree.map(lambda _: self.replicated, abstract)
        self.abstract = jax.tree.map(
            lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), abstract, self.sharding)
        self.init = jax.jit(jax.vmap(self._init_member), out_shardings=self.sharding)
        self.epoch = jax.jit(jax.vmap(self._epoch_member, in_axes=(0, 0, 0, None, 0, 0)),
                             out_shardings=(self.sharding, self.replicated), donate_argnums=0)
        self.finite = jax.jit(jax.vmap(loop.finite_training))

    def _make_update(self) -> Update:
        if self.shape.distill is not None:
            return make_distill_update(self.actor, self.critic, self.passthrough, self.shape.distill_expectile)
        hj_update = make_update(self.actor, self.critic, self.passthrough, self.shape.objective)
        return lambda state, batch, gamma, hyper, key: hj_update(state, batch.transition, gamma, hyper, key)

    def _init_member(self, key: jax.Array, hyper: Hyper) -> OfflineState:
        k_params, k_run = jax.random.split(key)
        training = init_training_state(self.actor, self.critic, self.shape.input_shape, hyper, k_params)
        return OfflineState(training, k_run, jnp.zeros((), jnp.int32))

    def _epoch_member(self, ms: OfflineState, hyper: Hyper, gamma, data: OfflineData, rows, count):
        """``grad_steps`` updates on batches of this member's rows, then ``V < 0`` on one more batch."""
        key, k_learn, k_probe = jax.random.split(ms.key, 3)
        size = self.shape.batch_size

        def body(training, key):
            k_sample, k_update = jax.random.split(key)
            batch = gather(data, sample_rows(rows, count, k_sample, size))
            batch = batch.replace(transition=self.constrain(batch.transition),  # not the teacher's params
                                  gt_obs=None if batch.gt_obs is None else self.constrain(batch.gt_obs))
            return self.update(training, batch, gamma, hyper, k_update)

        training, learned = jax.lax.scan(body, ms.training, jax.random.split(k_learn, self.shape.grad_steps))
        probe = gather(data, sample_rows(rows, count, k_probe, size)).transition
        mu, _ = self.actor.apply(training.actor_params, probe.obs)
        action = pass_through(mean_action(mu), probe.nominal, self.passthrough)
        value = jnp.min(self.critic.apply(training.critic_params, probe.obs, action), -1)
        metrics = {**jax.tree.map(jnp.mean, learned), "gamma": gamma, "v_negative_fraction": jnp.mean(value < 0)}
        return OfflineState(training, key, ms.epoch + 1), metrics


_PROGRAMS: dict[tuple, OfflineProgram] = {}


def program(env: Env, shape: OfflineShape, size: int) -> OfflineProgram:
    """The jitted program, built once per process and reused (tests, resumes)."""
    key = (loop._env_key(env), shape, size)
    if key not in _PROGRAMS:
        if len(_PROGRAMS) >= 8:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        _PROGRAMS[key] = OfflineProgram(env, shape, size)
    return _PROGRAMS[key]


@dataclasses.dataclass
class BoundProgram:
    """An :class:`OfflineProgram` with its dataset: what :func:`loop.run_epochs` drives."""

    program: OfflineProgram
    data: OfflineData
    rows: jax.Array
    counts: jax.Array

    @property
    def env(self) -> Env:
        return self.program.env

    @property
    def finite(self):
        return self.program.finite

    def epoch(self, state: OfflineState, hyper: Hyper, gammas: jax.Array, codes: Any = None):
        """One epoch of every member (``codes``: unused, the rows already hold each member's code)."""
        return self.program.epoch(state, hyper, gammas, self.data, self.rows, self.counts)


def device_data(table: LatentTable, env: Env, teacher: TrainedFilter | None, sharding) -> OfflineData:
    """The table's arrays on the device (replicated), float16 but the int32 links."""
    keep_nominal = bool(env.filter_passthrough) or teacher is not None
    data = OfflineData(
        z=table.z, action=table.action, h=table.h, next_h=table.next_h, terminal=table.terminal,
        next_row=table.next_row, a_nom=table.a_nom if keep_nominal else None,
        gt_obs=table.obs if teacher is not None else None, teacher=teacher,
    )
    return jax.device_put(data, sharding)


# --- the run --------------------------------------------------------------------------------------

@dataclasses.dataclass
class OfflineResult:
    state: OfflineState  # stacked over the population
    history: list[dict[str, Any]]
    population: loop.Population
    table: LatentTable


def summary(result: OfflineResult, epochs: int) -> str:
    """A few lines in the style of :func:`loop.summary`: epochs, rows, speed, last metrics."""
    history, config, table = result.history, result.population.configs[0], result.table
    done, p = history[-1]["epoch"] + 1, result.population.size
    walls = [h["wall_s"] for h in history]
    steady = float(np.median(walls[1:])) if len(walls) > 1 else walls[0]
    last = {k: float(np.mean(v)) for k, v in history[-1]["metrics"].items()}
    valid = int(table.valid.sum())
    return "\n".join([
        f"trained {done}/{epochs} epochs ({p} member{'s' if p > 1 else ''}) in {sum(walls):.1f} s "
        f"(first epoch, with compilation, {walls[0]:.1f} s)",
        f"  latent rows {valid:,} of {len(table):,} sampled (excluded: no successor "
        f"{table.excluded['no_successor']:.2%}, non-finite {table.excluded['nonfinite']:.2%})  "
        f"grad steps {done * p * config.grad_steps:,}  samples per row {done * config.grad_steps * config.batch_size / valid:.1f}",
        f"  steady speed: {p * config.grad_steps / steady:,.0f} grad steps/s (batch {config.batch_size})",
        "  last epoch: " + ", ".join(
            f"{k} {last[k]:.4g}" for k in ("critic_loss", "actor_loss", "alpha", "gamma", "v_negative_fraction")
        ),
    ])


def _check_config(config: TrainConfig) -> None:
    if config.obs_mode != "vl":
        raise ValueError(f"offline training is for VL filters: obs_mode {config.obs_mode!r} (give obs_mode='vl')")
    if config.total_env_steps is not None:
        raise ValueError("total_env_steps has no meaning on a fixed latent dataset: give epochs")
    if config.segments != 1:
        raise ValueError(
            f"n_step={config.n_step}: multi-step targets need contiguous collected segments, which a "
            "latent dataset does not keep; offline (VL) training takes n_step=1"
        )
    if config.init_from is not None:
        raise ValueError("init_from (a warm start) is not supported for VL filters")


def _teacher(source: OfflineSource, env: Env, task: str) -> TrainedFilter | None:
    if source.distill_from is None:
        return None
    return load_teacher(source.distill_from, env, task)


def train_offline(
    env: Env,
    config: TrainConfig,
    source: OfflineSource,
    *,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    time_limit_s: float | None = None,
) -> TrainedFilter:
    """Train a VL General filter, or a stacked set of Single filters, on the latents of ``source``.

    ``env`` is the registered task (``mjx_hj.envs.make(task)``; no physics runs): it gives the
    vocabulary, pass-through entries, HJ objective and action size. ``out_dir``, ``resume``,
    ``stop_after``, ``time_limit_s`` and ``progress`` work as in :func:`mjx_hj.train.loop.train`:
    checkpoints every ``checkpoint_every`` epochs and at the end, ``history.jsonl``, the filter in
    ``out_dir/filter``; a fresh run refuses a used directory; a resumed run continues exactly.
    """
    loop.check_limits(stop_after, time_limit_s)
    _check_config(config)
    if resume and out_dir is None:
        raise ValueError("resume=True needs out_dir (where the checkpoints are)")
    if out_dir is not None:
        loop.check_out_dir(out_dir, resume, option="out_dir")  # before any work
    table = load_table(source, env, config.task)
    teacher = _teacher(source, env, config.task)
    population = loop.population_for(env, config)
    rows, counts = table.member_rows(population.codes, tuple(env.vocabulary), population.indices)
    shape = OfflineShape(config.grad_steps, config.batch_size, config.hidden_size, config.depth,
                         loop.objective_of(env, config), tuple(table.z.shape[1:]),
                         "attention" if source.pooling == "attention" else None,
                         None if teacher is None else teacher.spec, source.distill_expectile)
    prog = program(env, shape, population.size)
    bound = BoundProgram(prog, device_data(table, env, teacher, prog.replicated),
                         jax.device_put(rows, prog.replicated), jax.device_put(counts, prog.replicated))
    record = source_record(source, table, teacher)
    lead = jax.process_index() == 0
    if progress and lead:
        print(f"latents {source.described}: {len(table):,} rows ({table.vl.encoder}, pooling {source.pooling}, "
              f"z {list(table.z.shape[1:])}); excluded: no successor {table.excluded['no_successor']:.2%}, "
              f"non-finite {table.excluded['nonfinite']:.2%}; h < 0 in {np.mean(table.h[table.valid] < 0):.2%}")
    with contextlib.ExitStack() as stack:
        checkpoints = None if out_dir is None else stack.enter_context(
            loop.run_directory(out_dir, env, population, resume, extra_meta={"offline": record}))
        if resume:
            state = checkpoints.restore(prog.abstract)
        else:
            state = prog.init(population.keys(), population.hyper(env.action_size))
            if checkpoints is not None:
                checkpoints.write_side_files()
        start = int(np.asarray(state.epoch)[0])
        end = config.num_epochs if stop_after is None else min(config.num_epochs, start + stop_after)
        label = "distill" if teacher is not None else "train vl"
        loggers = loop.epoch_loggers(stack, out_dir if lead else None, config, start, label, bar=progress and lead)
        clock = (loop.Clock() if time_limit_s is None
                 else loop.Budget(time_limit_s, loop._last_progress(out_dir) if resume else 0.0))
        state, history = loop.run_epochs(bound, population, state, range(start, end), clock, loggers, checkpoints,
                                         env_steps_per_epoch=0)
    result = OfflineResult(state, history, population, table)
    if progress and history and lead:
        print(summary(result, config.num_epochs))
    config_json = json.dumps({**json.loads(config.to_json()), "offline": {
        **record, "latents": _paths_record(source), "encoder": table.vl.encoder,
        "excluded": table.excluded, "rows": len(table), "valid_rows": int(table.valid.sum()),
        **({} if source.distill_from is None else {"distill_from": {
            "path": os.path.abspath(source.distill_from), "params_sha256": teacher.spec.params_sha256,
            "expectile": source.distill_expectile}}),
    }}, indent=1, sort_keys=True)
    trained = loop.trained_filter(env, result, member=0 if config.filter_kind == "general" else None,
                                  spec={"obs_size": table.vl.pooled_width, "vl": table.vl, "config_json": config_json})
    if out_dir is not None and lead:
        trained.save(os.path.join(os.fspath(out_dir), "filter"))
    return trained


def _paths_record(source: OfflineSource) -> str | list[str]:
    """The latents' absolute paths: one string for one dataset (as before pooling), else a list."""
    paths = [os.path.abspath(d) for d in source.latents]
    return paths[0] if len(paths) == 1 else paths


def source_record(source: OfflineSource, table: LatentTable, teacher: TrainedFilter | None) -> dict[str, Any]:
    """What the checkpoints record of the data (a resume must match it; paths may move), as JSON
    gives it back (lists, not tuples). One dataset: its identity and shard hashes as before;
    several: lists of them, in order."""
    one = len(table.sources) == 1
    identities = [m["identity"] for m in table.sources]
    shards = [[s["sha256"] for s in m["shards"]] for m in table.sources]
    return json.loads(json.dumps({
        "latents_identity": identities[0] if one else identities,
        "latents_shards": shards[0] if one else shards,
        "pooling": source.pooling,
        "vl": dataclasses.asdict(table.vl),
        "distill_teacher_sha256": None if teacher is None else teacher.spec.params_sha256,
        # Only where it differs from the squared error, so earlier distillation runs still resume.
        **({} if source.distill_expectile == SQUARED_ERROR_EXPECTILE else {"distill_expectile": source.distill_expectile}),
    }))
