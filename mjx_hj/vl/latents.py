"""Latent datasets for training VL filters offline: MJX behaviour-mixture transitions, rendered, encoded and stored as float16 shards (``mjx-hj latents``)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mjx_hj import outputs, shipped, validation
from mjx_hj.outputs import file_sha256

FORMAT = "mjx-hj latents v1"
METADATA = "latents.json"
LATENT_POOLINGS = ("mean", "modality", "tokens")  # "tokens": the whole sequence, for attention pooling
POOLED_LATENTS = ("mean", "modality")  # cached as the filter input itself (the filter's pooling)
# The nominal the behaviour mixture perturbs and filters: the task's own, or the constraint
# probe's straight reach at an object drawn per episode (mjx_hj.envs.probe.ReachNominal; avoid tasks).
NOMINALS = ("task", "reach")
RECOVERIES = ("shipped", "none")  # "shipped": checkpoints/<task>/general gives the recoveries
SHARD_FILES = "files.json"  # inside a shard: sha256 of each array file (the shard's own record)
TMP_SUFFIX = ".tmp"
# The Panda's joint speed limits (rad/s, Franka's datasheet: joints 1-4 2.175, 5-7 2.61): the
# scale of qdot in the encoder's robot state.
PANDA_JOINT_SPEED = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)
# Fields of a build's config that do not change any shard's content (resume may change them).
_NOT_IDENTITY = ("transitions",)
# Config fields added since v1 builds began, with the value older builds were made with.
_ADDED_FIELDS = {"behaviour_filter": "", "exploration_noise_spread": 0.0, "nominal": "task", "colors": []}
# Per-row arrays of a shard besides the latents and next_index, stored as float16.
_ROW_ARRAYS = ("obs", "action", "a_nom", "h", "next_h", "done", "truncated", "flags")
NO_CONSTRAINT_TEXT = "none"  # a code naming no target (possible mid-episode on Stack Blocks)


def _train_default(name: str) -> float:
    from mjx_hj.train.config import TrainConfig

    return getattr(TrainConfig, name)


def _view_multisamples() -> int:
    from mjx_hj.envs.render import VIEW_MULTISAMPLES

    return VIEW_MULTISAMPLES


@dataclasses.dataclass(frozen=True)
class LatentBuildConfig:
    """What a latent build collects; every field but ``transitions`` fixes the shards' content.

    A *segment* is ``num_envs`` environments reset together and run for ``steps`` control
    steps (episodes that end restart, as in the learner); a shard holds
    ``shard_size / (num_envs * steps)`` segments. ``transitions`` is rounded up to whole
    shards. Behaviour (per environment, drawn at every episode start, as the learner's
    mixture with the shipped GT filter in the place of the learner's actor and critic):
    ``behaviour_nominal`` noisy nominal, ``behaviour_actor`` samples of the shipped filter's
    actor, the rest the noisy nominal through the deployed shipped filter
    (:func:`mjx_hj.safety_filter.from_trained`, the task's preset); ``recovery="none"`` (or
    a task with no shipped filter): the noisy nominal only.
    """

    task: str = "safe_grab"
    encoder: str = "gt"
    pooling: str = "mean"
    transitions: int = 20_000
    shard_size: int = 12_800
    num_envs: int = 64
    steps: int = 200  # covers the longest episode (Stack Blocks, 200 steps) in one segment
    behaviour_nominal: float = dataclasses.field(default_factory=lambda: _train_default("behaviour_nominal"))
    behaviour_actor: float = dataclasses.field(default_factory=lambda: _train_default("behaviour_actor"))
    exploration_noise: float = dataclasses.field(default_factory=lambda: _train_default("exploration_noise"))
    exploration_noise_spread: float = dataclasses.field(
        default_factory=lambda: _train_default("exploration_noise_spread"))
    recovery: str = "shipped"
    nominal: str = "task"  # one of NOMINALS
    # A VL filter directory (``mjx-hj train --obs vl``) whose actor and deployed filter, reading
    # the latents of each step's views, replace the shipped GT filter in the mixture: a round of
    # fresh data collected with the current VL filter. "" : the ``recovery`` rule.
    behaviour_filter: str = ""
    # Stack Blocks: the blocks' colours of every scene of this build, slot by slot (the env's
    # ``colors``; the slot codes, h and the GT teacher are unchanged, the views and the text
    # are not): several builds of other colours teach a critic to read a colour word rather
    # than three fixed pairs (the OOD suites' yellow and purple held out). () : the task's own.
    colors: tuple[str, ...] = ()
    image_size: int = 224
    multisamples: int = dataclasses.field(default_factory=_view_multisamples)  # views' default (off)
    encode_batch: int = 256  # rows per encoder call: fixed, so latents never depend on workers
    seed: int = 0

    def __post_init__(self) -> None:
        from mjx_hj.envs import canonical_name
        from mjx_hj.envs.render import MAX_MULTISAMPLES
        from mjx_hj.envs.views import MAX_IMAGE_SIZE

        object.__setattr__(self, "task", canonical_name(self.task))
        if not isinstance(self.encoder, str) or not self.encoder.strip():
            raise ValueError(f"encoder={self.encoder!r}: give an encoder spec (gt, hf:<dir>, default)")
        if self.pooling not in LATENT_POOLINGS:
            raise ValueError(f"pooling={self.pooling!r} is not one of {list(LATENT_POOLINGS)}")
        if self.nominal not in NOMINALS:
            raise ValueError(f"nominal={self.nominal!r} is not one of {list(NOMINALS)}")
        if self.recovery not in RECOVERIES:
            raise ValueError(f"recovery={self.recovery!r} is not one of {list(RECOVERIES)}")
        if not isinstance(self.behaviour_filter, (str, os.PathLike)):
            raise ValueError(f"behaviour_filter={self.behaviour_filter!r}: give a VL filter directory or ''")
        object.__setattr__(self, "behaviour_filter", os.fspath(self.behaviour_filter))
        object.__setattr__(self, "colors", tuple(self.colors))
        if self.colors:
            # The env checks the colours themselves and which tasks have any (make_env); a build
            # must keep the task's block count, or its rows would not be the task's (nor its teacher's).
            from mjx_hj.envs import default_config

            own = getattr(default_config(self.task), "colors", None)
            if own is not None and len(self.colors) != len(own):
                raise ValueError(f"colors={list(self.colors)}: {self.task} has {len(own)} blocks "
                                 f"(its own colours {list(own)}); give one colour per block")
        if self.behaviour_filter and self.recovery != "shipped":
            raise ValueError(f"behaviour_filter={self.behaviour_filter!r} with recovery={self.recovery!r}: "
                             "the behaviour filter gives the recoveries; leave recovery at 'shipped'")
        validation.integer("transitions", self.transitions, 1)
        validation.integer("num_envs", self.num_envs, 1)
        validation.integer("steps", self.steps, 1)
        validation.integer("shard_size", self.shard_size, 1)
        if self.shard_size % self.segment_size:
            raise ValueError(
                f"shard_size={self.shard_size} must be a multiple of num_envs x steps = "
                f"{self.num_envs} x {self.steps} = {self.segment_size} (whole segments per shard)")
        validation.in_range("behaviour_nominal", self.behaviour_nominal, 0.0, 1.0)
        validation.in_range("behaviour_actor", self.behaviour_actor, 0.0, 1.0)
        if self.behaviour_nominal + self.behaviour_actor > 1.0 + 1e-9:
            raise ValueError(f"behaviour_nominal + behaviour_actor = "
                             f"{self.behaviour_nominal + self.behaviour_actor} exceeds 1")
        validation.in_range("exploration_noise", self.exploration_noise, 0.0, 1e6)
        validation.in_range("exploration_noise_spread", self.exploration_noise_spread, 0.0, 1.0)
        validation.integer("image_size", self.image_size, 1, MAX_IMAGE_SIZE)
        validation.integer("multisamples", self.multisamples, 0, MAX_MULTISAMPLES)
        validation.integer("encode_batch", self.encode_batch, 1)
        validation.seed("seed", self.seed)

    @property
    def segment_size(self) -> int:
        return self.num_envs * self.steps

    @property
    def num_shards(self) -> int:
        return -(-self.transitions // self.shard_size)

    def identity(self) -> dict[str, Any]:
        """The fields that fix the shards' content (all but ``transitions``; tuples as the JSON
        lists a stored identity holds)."""
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items() if k not in _NOT_IDENTITY}

    def make_env(self) -> Any:
        """The task's env with this build's looks (``colors``)."""
        from mjx_hj import envs as registry

        return registry.make(self.task, **({"colors": self.colors} if self.colors else {}))


# ---- pieces ------------------------------------------------------------------------------------

def normalised_robot_state(env: Any, obs: np.ndarray) -> np.ndarray:
    """The encoder's robot state: the 23-D prefix of the GT observation of a Panda task
    (``[q(7), qdot(7), tcp_pos(3), tcp_quat(4), fingers(2)]``, envs/manipulation.py) mapped to
    [-1, 1] by fixed, task-config-only scales: q by the arm's joint ranges, qdot by the Panda's
    joint speed limits (:data:`PANDA_JOINT_SPEED`), tcp_pos by the task's TCP workspace box
    (:func:`mjx_hj.envs.views.tcp_workspace`), the unit quaternion as it is, each finger by
    [0, FINGER_OPEN]; then clipped to [-1, 1]. Non-finite entries stay non-finite (the
    encoder makes NaN latents of them, which filters treat as unsafe)."""
    from mjx_hj.envs import manipulation as m
    from mjx_hj.envs.robot import FINGER_OPEN
    from mjx_hj.envs.views import tcp_workspace

    obs = np.asarray(obs, np.float32)
    state = obs[:, :m.ROBOT_STATE_SIZE]
    low, high = np.asarray(env.scene.arm_ranges, np.float32).T
    box = tcp_workspace(env)

    def unit(x, lo, hi):
        return 2.0 * (x - lo) / (hi - lo) - 1.0

    parts = [
        unit(state[:, m.ROBOT_JOINTS], low, high),
        state[:, m.ROBOT_JOINT_SPEEDS] / np.asarray(PANDA_JOINT_SPEED, np.float32),
        unit(state[:, m.ROBOT_TCP_POS], box.low.astype(np.float32), box.high.astype(np.float32)),
        state[:, m.ROBOT_TCP_QUAT],
        unit(state[:, m.ROBOT_FINGERS], 0.0, FINGER_OPEN),
    ]
    with np.errstate(invalid="ignore"):
        return np.clip(np.concatenate(parts, axis=1), -1.0, 1.0).astype(np.float32)


class ConstraintTexts:
    """Constraint text of each row's code (the GT observation's last ``constraint_size``
    entries): ``env.constraint_text(code)`` (an OOD suite's env names its own objects), cached
    per code. ``task`` is accepted for older callers and not read."""

    def __init__(self, env: Any, task: str | None = None):
        self.env, self.size, self._cache = env, int(env.constraint_size), {}

    def __call__(self, obs: np.ndarray) -> list[str]:
        codes = np.asarray(obs)[:, -self.size:] > 0.5
        texts = []
        for code in codes:
            key = code.tobytes()
            if key not in self._cache:
                self._cache[key] = self.env.constraint_text(code.astype(np.float32))
            texts.append(self._cache[key])
        return texts


class Behaviour:
    """The behaviour mixture's segments (compiled once per env and settings, reused across
    shards and builds): ``segment(key)`` -> host arrays ``[steps, N, ...]``.

    With the shipped GT filter (or none) the whole segment is one jitted ``lax.scan``. With a
    VL filter (``config.behaviour_filter``: a round of fresh data from the current VL filter)
    its input ``z`` needs the views of every state, so the loop over steps runs on the host:
    each step renders and encodes the batch, then one jitted call acts and steps, and the rows
    carry their latents (``segment(key, pool, observer, filter_observer)``). Both run one step
    function (``step`` in ``__init__``), so the mixture, the keys and the rows are the same in
    either.
    """

    def __init__(self, env: Any, config: LatentBuildConfig):
        import jax
        import jax.numpy as jnp

        from mjx_hj.envs.base import reset_where_done
        from mjx_hj.safety_filter import from_trained, pass_through
        from mjx_hj.train.config import TrainConfig
        from mjx_hj.train.loop import ACTOR, FILTERED, NOMINAL, draw_modes, noisy_nominal

        self.env, n, steps = env, config.num_envs, config.steps
        self.steps = steps
        trained, self.filter_path, self.filter_params_sha256 = _behaviour_filter(config)
        self.vl = trained is not None and trained.spec.obs_mode == "vl"
        safety = None if trained is None else from_trained(trained)
        if trained is None:
            self.mixture = "nominal-only"
            path = shipped.filter_path(config.task)
            self.mixture_note = ("noisy nominal only: " + ("--recovery none" if config.recovery == "none"
                                 else f"no shipped filter at {path}"))
        elif self.vl:
            self.mixture = "vl-filter"
            self.mixture_note = (f"learner's mixture, recoveries from the VL filter {self.filter_path} "
                                 "(a round of fresh data: the filter acts on the latents of the views)")
        else:
            self.mixture = "shipped"
            self.mixture_note = (f"learner's mixture, recoveries from the shipped GT filter "
                                 f"{self.filter_path.parent.name}/{self.filter_path.name}")
        hyper = TrainConfig(behaviour_nominal=config.behaviour_nominal,
                            behaviour_actor=config.behaviour_actor,
                            exploration_noise=config.exploration_noise,
                            exploration_noise_spread=config.exploration_noise_spread).hyper(env.action_size)
        passthrough = tuple(env.filter_passthrough)
        example = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
        self.flag_names = tuple(sorted(k for k in example.info if k != "truncated"))

        def modes(key):
            if trained is None:
                return jnp.full((n,), NOMINAL, jnp.int32)
            return draw_modes(key, n, hyper)

        def act(state, inputs, mode, key):
            """The mixture's action; ``inputs``: what the filter reads (GT obs, or the VL z)."""
            k_noise, k_actor, k_filter = jax.random.split(key, 3)
            nominal = jax.vmap(env.nominal_action)(state)
            noisy = noisy_nominal(nominal, hyper, k_noise)
            if trained is None:
                return noisy, nominal
            sampled = pass_through(trained.sample_actions(inputs, k_actor, 1)[0], nominal, passthrough)
            may_act = state.info.get("filter_may_act", jnp.ones_like(state.h))
            filtered = safety.batch(inputs, noisy, jax.random.split(k_filter, n), may_act).action
            action = jnp.where((mode == ACTOR)[:, None], sampled,
                               jnp.where((mode == FILTERED)[:, None], filtered, noisy))
            return jnp.where((may_act > 0.5)[:, None], action, noisy), nominal

        def step(state, mode, key, inputs):
            """One step of every env: act, step, record the row, redraw modes and reset the
            episodes that ended."""
            k_act, k_mode, k_reset = jax.random.split(key, 3)
            action, nominal = act(state, inputs, mode, k_act)
            nxt = jax.vmap(env.step)(state, action)
            physics = state.data["physics"]
            row = {
                "obs": state.obs, "action": action, "a_nom": nominal, "h": state.h,
                "next_h": nxt.h, "done": nxt.done,
                "truncated": nxt.info.get("truncated", jnp.zeros_like(nxt.done)),
                "flags": jnp.stack([state.info[k].astype(jnp.float32) for k in self.flag_names], -1),
                "qpos": physics.qpos, "qvel": physics.qvel, "act": physics.act,
                "mocap_pos": physics.mocap_pos, "mocap_quat": physics.mocap_quat,
                "time": physics.time,
            }
            mode = jnp.where(nxt.done > 0.5, modes(k_mode), mode)
            nxt = reset_where_done(env, nxt, jax.random.split(k_reset, n))
            return nxt, mode, row

        def first(key):
            """The segment's first states and modes, and its per-step keys."""
            k_reset, k_mode, k_run = jax.random.split(key, 3)
            state = jax.vmap(env.reset)(jax.random.split(k_reset, n))
            return state, modes(k_mode), jax.random.split(k_run, steps)

        def segment(key):
            state, mode, keys = first(key)

            def body(carry, key):
                state, mode, row = step(*carry, key, carry[0].obs)
                return (state, mode), row

            _, rows = jax.lax.scan(body, (state, mode), keys)
            return rows

        start = time.perf_counter()
        # Compiled ahead of time, once: every shard (and every build in this process) reuses it.
        if self.vl:
            self._first = jax.jit(first).lower(jax.random.PRNGKey(0)).compile()
            state, mode, keys = self._first(jax.random.PRNGKey(0))
            z = jax.ShapeDtypeStruct((n, *trained.spec.input_shape), jnp.float32)
            self._step = jax.jit(step).lower(state, mode, keys[0], z).compile()
        else:
            self._segment = jax.jit(segment).lower(jax.random.PRNGKey(0)).compile()
        self.compile_s = time.perf_counter() - start

    def segment(self, key, pool: Any = None, observer: Any = None, filter_observer: Any = None) -> dict[str, np.ndarray]:
        """Host rows ``[steps, N, ...]`` of the segment of ``key``. A VL behaviour also needs the
        build's view ``pool`` (None: an encoder that reads no views), its ``observer`` (the
        latents stored) and the filter's ``filter_observer`` (its z), and returns ``latents`` (one
        token Latents per step) and ``seconds`` (physics, render, encode) besides the rows."""
        import jax

        if not self.vl:
            return {k: np.asarray(v) for k, v in jax.device_get(self._segment(key)).items()}
        seconds = {"physics": 0.0, "render": 0.0, "encode": 0.0}
        t0 = time.perf_counter()
        state, mode, keys = self._first(key)
        rows, latents = [], []
        for t in range(self.steps):
            seconds["physics"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            views = None if pool is None else pool.render(state)
            seconds["render"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            tokens = observer.encode(views, np.asarray(state.obs))
            z = filter_observer.filter_input(tokens)
            latents.append(tokens)
            seconds["encode"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            state, mode, row = self._step(state, mode, keys[t], z)
            rows.append(jax.device_get(row))
        seconds["physics"] += time.perf_counter() - t0
        out = {k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]}
        out["latents"], out["seconds"] = latents, seconds
        return out


def _behaviour_filter(config: LatentBuildConfig) -> tuple[Any, Path | None, str | None]:
    """``(trained filter or None, its path, its params sha256)`` of the mixture's recoveries:
    ``config.behaviour_filter`` (a VL filter of this task), else the shipped GT General filter
    (``recovery="shipped"``, where one exists), else none."""
    from mjx_hj.trained import load

    if config.behaviour_filter:
        path = Path(config.behaviour_filter)
        trained = load(path, task=config.task, obs_mode="vl", kind="general")
        return trained, path, trained.spec.params_sha256
    path = shipped.filter_path(config.task)
    if config.recovery == "shipped" and (path / "spec.json").is_file():
        trained = load(path, task=config.task, obs_mode="gt", kind="general")
        return trained, path, trained.spec.params_sha256
    return None, None, None


def behaviour_env(env: Any, nominal: str) -> Any:
    """The env whose nominal the mixture runs: ``env`` itself (``"task"``) or the probe's reach
    at an object drawn per episode (``"reach"``, :class:`mjx_hj.envs.probe.ReachNominal`)."""
    if nominal == "task":
        return env
    if nominal == "reach":
        from mjx_hj.envs.probe import ReachNominal

        return ReachNominal(env)
    raise ValueError(f"nominal={nominal!r} is not one of {list(NOMINALS)}")


_BEHAVIOURS: dict[tuple, Behaviour] = {}
_MAX_BEHAVIOURS = 4


def behaviour_for(env: Any, config: LatentBuildConfig) -> Behaviour:
    """The compiled behaviour of (task, batch shape, mixture), built once per process (a VL
    behaviour filter is part of the key with its parameters' hash, so a retrained one is new)."""
    filter_key = None
    if config.behaviour_filter:
        from mjx_hj.trained import read_spec

        filter_key = (os.path.abspath(config.behaviour_filter), read_spec(config.behaviour_filter).params_sha256)
    key = (config.task, config.num_envs, config.steps, config.behaviour_nominal,
           config.behaviour_actor, config.exploration_noise, config.exploration_noise_spread, config.recovery,
           config.nominal, filter_key)  # not config.colors: looks do not change the physics
    if key not in _BEHAVIOURS:
        if len(_BEHAVIOURS) >= _MAX_BEHAVIOURS:
            _BEHAVIOURS.pop(next(iter(_BEHAVIOURS)))
        _BEHAVIOURS[key] = Behaviour(env, config)
    return _BEHAVIOURS[key]


def segment_key(seed: int, shard: int, segment: int):
    """``fold_in(fold_in(PRNGKey(seed), shard), segment)``: a shard's content depends only on
    the config and its index."""
    import jax

    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), shard), segment)


def next_indices(done: np.ndarray) -> np.ndarray:
    """``next_index`` of rows ``t * N + e`` of a ``[steps, N]`` segment: the row of the same
    env's next step, -1 at the segment's last step or where the step ended its episode."""
    steps, n = done.shape
    rows = np.arange(steps * n, dtype=np.int64).reshape(steps, n)
    nxt = np.where((done <= 0.5), rows + n, -1)
    nxt[-1] = -1
    return nxt.reshape(-1)


# ---- files --------------------------------------------------------------------------------------

def shard_name(index: int) -> str:
    return f"shard_{index:05d}"


def _write_json_atomic(path: Path, value: Any) -> None:
    outputs.write_text_atomic(path, json.dumps(value, indent=1, sort_keys=True))


def verify_shard(directory: Path) -> str | None:
    """The shard's sha256 (of its ``files.json``) when every file matches its recorded hash,
    else None."""
    record = directory / SHARD_FILES
    if not record.is_file():
        return None
    try:
        files = json.loads(record.read_text())
    except json.JSONDecodeError:
        return None
    for name, expected in files.items():
        path = directory / name
        if not path.is_file() or file_sha256(path) != expected:
            return None
    return hashlib.sha256(record.read_bytes()).hexdigest()


class _ShardWriter:
    """Arrays of one shard written row-block by row-block into ``.npy`` files (memory-mapped,
    so token shards never sit in memory whole) in a temp directory, renamed when complete."""

    def __init__(self, final: Path, rows: int, layout: dict[str, tuple[tuple[int, ...], str]]):
        self.final, self.tmp = final, final.with_name(final.name + TMP_SUFFIX)
        if self.tmp.exists():
            shutil.rmtree(self.tmp)  # a partial shard of an interrupted build
        self.tmp.mkdir()
        self.arrays = {
            name: np.lib.format.open_memmap(self.tmp / f"{name}.npy", "w+", np.dtype(dtype), (rows, *shape))
            for name, (shape, dtype) in layout.items()
        }

    def put(self, name: str, start: int, values: np.ndarray) -> None:
        self.arrays[name][start:start + len(values)] = values

    def finish(self) -> str:
        files = {}
        for name, array in self.arrays.items():
            array.flush()
            files[f"{name}.npy"] = None
        self.arrays.clear()
        for name in files:
            files[name] = file_sha256(self.tmp / name)
        (self.tmp / SHARD_FILES).write_text(json.dumps(files, indent=1, sort_keys=True))
        digest = hashlib.sha256((self.tmp / SHARD_FILES).read_bytes()).hexdigest()
        os.rename(self.tmp, self.final)
        return digest


# ---- the build ----------------------------------------------------------------------------------

@dataclasses.dataclass
class ShardReport:
    """What building one shard cost (seconds) and gave."""

    index: int
    rows: int
    physics_s: float
    render_s: float
    encode_s: float
    write_s: float
    skipped: bool = False  # already finished: not rewritten
    sha256: str = ""

    @property
    def total_s(self) -> float:
        return self.physics_s + self.render_s + self.encode_s + self.write_s


@dataclasses.dataclass
class BuildReport:
    out_dir: Path
    metadata: dict[str, Any]
    shards: list[ShardReport]
    startup_s: float  # env, encoder, view workers, and the physics compile (first segment)

    def totals(self) -> dict[str, float]:
        built = [s for s in self.shards if not s.skipped]
        return {k: sum(getattr(s, k) for s in built) for k in ("physics_s", "render_s", "encode_s", "write_s")}

    @property
    def built_rows(self) -> int:
        return sum(s.rows for s in self.shards if not s.skipped)


def _pooled_bytes(obs_size: int, action_size: int, flags: int, token_dim: int, num_tokens: int,
                  num_segments: int) -> dict[str, int]:
    """Bytes per transition of each array: float16 2 bytes an entry; next_index int64;
    token masks bool."""
    rest = 2 * (obs_size + 2 * action_size + 4 + flags) + 8  # obs, action, a_nom, h, next_h, done, truncated, flags; next_index
    return {
        "pooled": rest + 2 * token_dim,
        "modality": rest + 2 * num_segments * token_dim,
        "tokens": rest + 2 * num_tokens * token_dim + num_tokens,  # + the bool mask
        "rest": rest,
    }


def _layout(config: LatentBuildConfig, env: Any, encoder: Any, num_views: int, flags: int) -> dict:
    f16 = "float16"
    layout = {
        "obs": ((env.observation_size,), f16), "action": ((env.action_size,), f16),
        "a_nom": ((env.action_size,), f16), "h": ((), f16), "next_h": ((), f16),
        "done": ((), f16), "truncated": ((), f16), "flags": ((flags,), f16),
        "next_index": ((), "int64"),
    }
    if config.pooling in POOLED_LATENTS:
        width = len(encoder.token_segments(num_views)) if config.pooling == "modality" else 1
        layout["latent"] = ((width * encoder.token_dim,), f16)
    else:
        layout["latent"] = ((encoder.num_tokens(num_views), encoder.token_dim), f16)
        layout["latent_mask"] = ((encoder.num_tokens(num_views),), "bool")
    return layout


def encoder_for_env(spec: str, env: Any) -> Any:
    """The encoder of ``spec`` for ``env`` (``gt`` is told the env's observation size)."""
    from mjx_hj.vl.encoders import make_encoder

    if spec.strip() == "gt":
        return make_encoder("gt", observation_size=env.observation_size)
    return make_encoder(spec)


def encoder_input(encoder: Any, env: Any, obs: np.ndarray) -> np.ndarray:
    """``gt`` takes the GT observation itself; image encoders take the normalised robot state."""
    return np.asarray(obs, np.float32) if not encoder.needs_views else normalised_robot_state(env, obs)


def _check_existing(out: Path, identity: dict[str, Any]) -> dict[str, Any] | None:
    path = out / METADATA
    if not path.exists():
        return None
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err}); it is not a latent dataset this can resume") from err
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not a {FORMAT!r} metadata file")
    # Fields added after a build was made stored nothing: it was made with their default.
    stored = {**{k: v for k, v in _ADDED_FIELDS.items() if k in identity}, **meta.get("identity", {})}
    differ = [f"{k}: existing {stored.get(k)!r}, asked {v!r}" for k, v in identity.items() if stored.get(k) != v]
    differ += [f"{k}: existing {stored[k]!r}, asked none" for k in stored if k not in identity]
    if differ:
        raise ValueError(f"{out} holds a latent build with another config ({'; '.join(differ)}): "
                         "use another --out, or the same settings to resume it")
    return meta


def build_latents(
    config: LatentBuildConfig,
    out_dir: str | os.PathLike,
    workers: int | None = None,
    progress: Callable[[str, dict[str, Any]], None] | None = None,
) -> BuildReport:
    """Build (or resume) the latent dataset of ``config`` in ``out_dir``.

    Shard ``i`` runs ``shard_size / (num_envs * steps)`` segments, segment ``j`` from
    :func:`segment_key` ``(seed, i, j)``, renders :data:`~mjx_hj.envs.render.FILTER_VIEWS` of
    every row's state (for an encoder that reads views: not ``gt``) with one
    :class:`~mjx_hj.envs.views.ViewPool` of ``workers`` processes,
    encodes them in fixed batches of ``encode_batch`` (text: the row's constraint text; robot
    state: :func:`normalised_robot_state`, or the GT observation for ``gt``), pools (mean) or
    keeps the tokens, and writes float16 arrays. Finished shards (recorded, hash-matching) are
    skipped, a partial temp shard is discarded, a different config is a ValueError. The
    metadata (``latents.json``) is rewritten atomically after every shard. ``progress(event,
    info)`` is called with ``"start"`` (startup and compile seconds), ``"chunk"`` (rows
    encoded so far in a shard) and ``"shard"`` (its :class:`ShardReport`).
    """
    from mjx_hj.envs import render
    from mjx_hj.envs.views import ViewPool
    from mjx_hj.vl.observe import VLObserver

    start = time.perf_counter()
    out = Path(out_dir)
    env = behaviour_env(config.make_env(), config.nominal)
    if env.mj_model is None:
        raise ValueError(f"task {config.task!r} has no MuJoCo model to render; latent datasets need a Panda task")
    encoder = encoder_for_env(config.encoder, env)
    identity = {**config.identity(), "encoder_id": encoder.encoder_id, "weights_hash": encoder.weights_hash}
    filter_observer = None
    if config.behaviour_filter:
        # The VL behaviour filter's own input (its pooling) of the build's encoder and views;
        # checked before anything compiles.
        from mjx_hj.trained import check_encoder, read_spec

        spec = read_spec(config.behaviour_filter)
        # The filter's weights fix the rows: a retrained filter at the same path is another build.
        identity["behaviour_filter_sha256"] = spec.params_sha256
        if spec.obs_mode != "vl":
            raise ValueError(f"--behaviour-filter {config.behaviour_filter} is a {spec.obs_mode!r} filter: a round "
                             "is collected by a VL filter (mjx-hj train --obs vl); GT recoveries come from "
                             "--recovery shipped")
        if spec.task != config.task or spec.kind != "general":
            raise ValueError(f"--behaviour-filter {config.behaviour_filter} is a {spec.kind} filter of task "
                             f"{spec.task!r}; a round of {config.task!r} needs a General VL filter of {config.task!r}")
        filter_observer = VLObserver(env, encoder, spec.vl.pooling, config.image_size, config.multisamples,
                                     render.FILTER_VIEWS, workers=0, task=config.task, spec=config.encoder)
        check_encoder(spec, filter_observer.vl_spec(), where=f"the behaviour filter {config.behaviour_filter}")
    existing = _check_existing(out, identity) if out.exists() else None
    # Created here; removed again if the build fails before writing anything.
    with outputs.output_dir(out, option="out_dir"):
        compile_start = time.perf_counter()
        behaviour = behaviour_for(env, config)  # compiled once per process
        compile_s = time.perf_counter() - compile_start
        cameras = render.FILTER_VIEWS
        num_views = len(cameras)
        flags = len(behaviour.flag_names)
        layout = _layout(config, env, encoder, num_views, flags)
        # The deployed filter's observer: the same encode + pool step as at deployment.
        observer = VLObserver(env, encoder, config.pooling if config.pooling in POOLED_LATENTS else "attention",
                              config.image_size, config.multisamples, cameras, workers=0,
                              task=config.task, spec=config.encoder)
        recorded = {s["index"]: s for s in (existing or {}).get("shards", [])}
        size = (config.image_size, config.image_size)
        meta = {
            "format": FORMAT,
            "identity": identity,
            "config": dataclasses.asdict(config),
            "task": config.task,
            "encoder": {"spec": config.encoder, "encoder_id": encoder.encoder_id,
                        "weights_hash": encoder.weights_hash, "token_dim": encoder.token_dim,
                        "num_tokens": encoder.num_tokens(num_views), "needs_views": encoder.needs_views,
                        "segments": [[name, count] for name, count in encoder.token_segments(num_views)]},
            "pooling": config.pooling,
            "render": {"size": list(size), "cameras": list(cameras), "multisamples": config.multisamples,
                       "gl_backend": os.environ.get("MUJOCO_GL") or "default",
                       "note": "views are rendered for every row of an encoder that reads them (the gt encoder reads none)"},
            "behaviour": {"mixture": behaviour.mixture, "note": behaviour.mixture_note,
                          "filter": (None if behaviour.filter_path is None else
                                     os.path.abspath(config.behaviour_filter) if behaviour.vl else
                                     f"checkpoints/{config.task}/general"),
                          "encode_batch": config.num_envs if behaviour.vl else config.encode_batch,
                          "filter_params_sha256": behaviour.filter_params_sha256,
                          "behaviour_nominal": config.behaviour_nominal,
                          "behaviour_actor": config.behaviour_actor,
                          "exploration_noise": config.exploration_noise,
                          "exploration_noise_spread": config.exploration_noise_spread},
            "seeds": {"seed": config.seed,
                      "segment_key": "fold_in(fold_in(PRNGKey(seed), shard), segment)",
                      "segments_per_shard": config.shard_size // config.segment_size},
            "robot_state": ("gt: the GT observation itself" if not encoder.needs_views else
                            "obs[:23] = [q, qdot, tcp_pos, tcp_quat, fingers] -> [-1, 1]: q by the joint "
                            "ranges, qdot / Panda joint speed limits, tcp_pos by the task's TCP workspace "
                            "box, quat as is, fingers by [0, FINGER_OPEN]; clipped"),
            "rows": "row t * num_envs + e of each segment; segments in order within a shard",
            "arrays": {k: {"shape": list(s), "dtype": d} for k, (s, d) in layout.items()},
            "flag_names": list(behaviour.flag_names),
            "flags_of": "the row's own state s_t (state.info); done/truncated/next_h: of the step's result",
            "bytes_per_transition": _pooled_bytes(env.observation_size, env.action_size, flags,
                                                  encoder.token_dim, encoder.num_tokens(num_views),
                                                  len(encoder.token_segments(num_views))),
            "shard_size": config.shard_size,
            "shards": [],
        }
        meta["bytes_per_transition"]["this"] = meta["bytes_per_transition"][
            {"mean": "pooled", "modality": "modality"}.get(config.pooling, "tokens")]
        shards: list[ShardReport] = []
        # No view processes for an encoder that reads no views (gt): nothing is rendered then.
        pool = ViewPool(env, cameras, *size, workers=workers, multisamples=config.multisamples) \
            if observer.needs_views else None
        startup_s = time.perf_counter() - start
        if progress is not None:
            progress("start", {"startup_s": startup_s, "compile_s": compile_s,
                               "views_start_s": 0.0 if pool is None else pool.start_s, "shards": config.num_shards})
        try:
            for index in range(config.num_shards):
                final = out / shard_name(index)
                if final.exists():
                    digest = verify_shard(final)
                    if digest is None:
                        raise OSError(f"{final} is a finished shard whose files do not match their "
                                      f"hashes ({SHARD_FILES}); it is not rewritten: delete it to rebuild it")
                    if index in recorded and recorded[index]["sha256"] != digest:
                        raise OSError(f"{final} does not match the sha256 in {out / METADATA}; delete it to rebuild it")
                    entry = recorded.get(index) or {"index": index, "name": final.name,
                                                    "rows": config.shard_size, "sha256": digest}
                    meta["shards"].append(entry)
                    shards.append(ShardReport(index, config.shard_size, 0, 0, 0, 0, skipped=True))
                    continue
                report = _build_shard(config, observer, behaviour, pool, layout, index, final, progress,
                                      filter_observer)
                shards.append(report)
                meta["shards"].append({"index": index, "name": final.name, "rows": report.rows,
                                       "sha256": report.sha256, "seconds": {
                                           "physics": round(report.physics_s, 3),
                                           "render": round(report.render_s, 3),
                                           "encode": round(report.encode_s, 3),
                                           "write": round(report.write_s, 3)}})
                _finish_meta(meta, out)
                if progress is not None:
                    progress("shard", {"report": report, "of": config.num_shards})
            # Shards of an earlier, larger target stay valid and listed (never dropped or rewritten).
            listed = {s["index"] for s in meta["shards"]}
            meta["shards"] += [s for i, s in recorded.items() if i not in listed]
            _finish_meta(meta, out)
        finally:
            if pool is not None:
                pool.close()
    return BuildReport(out, meta, shards, startup_s)


def _finish_meta(meta: dict[str, Any], out: Path) -> None:
    meta["shards"].sort(key=lambda s: s["index"])
    meta["transitions_written"] = sum(s["rows"] for s in meta["shards"])
    _write_json_atomic(out / METADATA, meta)


def _build_shard(config, observer, behaviour, pool, layout, index, final, progress,
                 filter_observer=None) -> ShardReport:
    """One shard: each segment's rows, then their latents, rendered and encoded here in fixed
    batches of ``encode_batch``; or, for a VL behaviour, stored as observed while the filter
    acted on them (nothing is rendered again)."""
    seconds = dict.fromkeys(("physics", "render", "encode", "write"), 0.0)
    writer = _ShardWriter(final, config.shard_size, layout)
    seg_rows = config.segment_size
    for j in range(config.shard_size // seg_rows):
        base = j * seg_rows
        t0 = time.perf_counter()
        if behaviour.vl:
            rows = behaviour.segment(segment_key(config.seed, index, j), pool, observer, filter_observer)
            for name, value in rows.pop("seconds").items():
                seconds[name] += value
            observed = rows.pop("latents")
        else:
            rows = behaviour.segment(segment_key(config.seed, index, j))
            seconds["physics"] += time.perf_counter() - t0
        flat = {k: v.reshape(seg_rows, *v.shape[2:]) for k, v in rows.items()}
        t0 = time.perf_counter()
        links = next_indices(rows["done"])
        writer.put("next_index", base, np.where(links >= 0, links + base, -1))
        for name in _ROW_ARRAYS:
            writer.put(name, base, flat[name].astype(np.float16))
        if behaviour.vl:
            for t, tokens in enumerate(observed):  # step t holds rows t * N ... t * N + N - 1
                for name, values in _stored_latents(config, observer, tokens).items():
                    writer.put(name, base + t * config.num_envs, values)
            seconds["write"] += time.perf_counter() - t0
            if progress is not None:
                progress("chunk", {"shard": index, "rows": base + seg_rows, "of": config.shard_size})
            continue
        seconds["write"] += time.perf_counter() - t0
        for first in range(0, seg_rows, config.encode_batch):
            last = min(seg_rows, first + config.encode_batch)
            t0 = time.perf_counter()
            state = types.SimpleNamespace(**{k: flat[k][first:last] for k in
                                             ("qpos", "qvel", "act", "mocap_pos", "mocap_quat", "time")})
            views = None if pool is None else pool.render(state)
            seconds["render"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            stored = _stored_latents(config, observer, observer.encode(views, flat["obs"][first:last]))
            seconds["encode"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            for name, values in stored.items():
                writer.put(name, base + first, values)
            seconds["write"] += time.perf_counter() - t0
            if progress is not None:
                progress("chunk", {"shard": index, "rows": base + last, "of": config.shard_size})
    t0 = time.perf_counter()
    digest = writer.finish()
    seconds["write"] += time.perf_counter() - t0
    return ShardReport(index, config.shard_size, seconds["physics"], seconds["render"], seconds["encode"],
                       seconds["write"], sha256=digest)


def _stored_latents(config: LatentBuildConfig, observer: Any, latents: Any) -> dict[str, np.ndarray]:
    """What a shard stores of token latents: pooled, the filter input itself (float16); tokens,
    with their mask (attention pooling's filter input, ``observer.filter_input``, is rebuilt from
    them when training)."""
    if config.pooling in POOLED_LATENTS:
        return {"latent": observer.filter_input(latents).astype(np.float16)}
    return {"latent": latents.tokens.astype(np.float16), "latent_mask": latents.mask}


# ---- reading ------------------------------------------------------------------------------------

class LatentDataset:
    """A latent dataset on disk: ``metadata``, ``len()`` transitions, :meth:`shard` (memory-
    mapped arrays of one shard, loaded on demand) and :meth:`arrays` (all shards concatenated
    in memory: for small sets). ``next_index`` is per shard (a row of the same shard)."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        path = self.directory / METADATA
        if not path.is_file():
            raise FileNotFoundError(f"no latent dataset at {self.directory} (no {METADATA})")
        try:
            self.metadata = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not valid JSON: {err}") from err
        if self.metadata.get("format") != FORMAT:
            raise ValueError(f"{path} is not a {FORMAT!r} metadata file")
        self.shards = self.metadata["shards"]

    def __len__(self) -> int:
        return sum(s["rows"] for s in self.shards)

    def shard(self, i: int) -> dict[str, np.ndarray]:
        """The arrays of shard ``i`` (position in the shard list), memory-mapped read-only."""
        if not 0 <= i < len(self.shards):
            raise ValueError(f"shard {i} out of range [0, {len(self.shards)})")
        directory = self.directory / self.shards[i]["name"]
        names = self.metadata["arrays"]
        return {k: np.load(directory / f"{k}.npy", mmap_mode="r") for k in names}

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array over all shards, concatenated in memory (:func:`concatenate_rows`)."""
        return concatenate_rows([self.shard(i) for i in range(len(self.shards))])


def concatenate_rows(parts: list[dict[str, np.ndarray]], names: Any = None) -> dict[str, np.ndarray]:
    """Row arrays of several shards or datasets as one, in order: ``next_index`` is offset to
    index the concatenation (-1 stays -1). ``names``: the arrays to keep (default: all)."""
    names = list(parts[0]) if names is None else list(names)
    offsets = np.cumsum([0] + [len(p["next_index"]) for p in parts[:-1]])
    out = {}
    for name in names:
        if name == "next_index":
            out[name] = np.concatenate([np.where(p[name] >= 0, p[name] + o, -1) for p, o in zip(parts, offsets)])
        else:
            out[name] = np.concatenate([np.asarray(p[name]) for p in parts])
    return out


def open_latents(directory: str | os.PathLike) -> LatentDataset:
    """The latent dataset in ``directory`` (see :class:`LatentDataset`)."""
    return LatentDataset(directory)
