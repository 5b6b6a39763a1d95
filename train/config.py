"""Training configuration: the paper's hyperparameter table as defaults.

Two kinds of fields:

- *static* ones fix shapes and loop lengths (network sizes, batch, env count, steps per
  epoch, buffer capacity); changing them recompiles;
- *scalar* ones (:class:`Hyper`: learning rates, tau, cost scale, entropy settings,
  behaviour mixture, ...) are traced values, so a sweep can ``vmap`` over them in one
  program; with ``seed`` and ``discount`` they are what ``mjx-hj sweep`` may vary.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

import numpy as np

from mjx_hj import hj, validation
from mjx_hj.safety_filter import FILTER_KINDS
from mjx_hj.trained import OBS_MODES, STORAGE_DTYPES

# Scalars become float32 arrays (Hyper): a value beyond this is finite in Python but inf there.
FLOAT32_MAX = float(np.finfo(np.float32).max)


def _scalar(name: str, value: Any, low: float, high: float, *, low_open: bool = False) -> float:
    """``validation.in_range``, whose message names the accepted range for NaN / inf too."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isfinite(value):
        raise ValueError(
            f"{name}={value!r} must be a finite number in {validation.interval(low, high, low_open)}"
        )
    return validation.in_range(name, value, low, high, low_open=low_open)


@struct.dataclass
class Hyper:
    """Scalar hyperparameters, traced (one value per population member under vmap)."""

    actor_lr: jax.Array
    critic_lr: jax.Array
    alpha_lr: jax.Array
    weight_decay: jax.Array
    grad_clip_norm: jax.Array
    tau: jax.Array
    init_alpha: jax.Array
    target_entropy: jax.Array
    log_alpha_min: jax.Array
    cost_scale: jax.Array
    twin_min_weight: jax.Array
    n_step: jax.Array
    n_step_tightening: jax.Array
    restart_fraction: jax.Array
    exploration_noise: jax.Array
    exploration_noise_spread: jax.Array
    behaviour_nominal: jax.Array
    behaviour_actor: jax.Array
    filter_threshold: jax.Array


SCALAR_FIELDS = tuple(f.name for f in dataclasses.fields(Hyper))
SWEEPABLE = SCALAR_FIELDS + ("seed", "discount")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """SAC-HJ settings. Paper values (Appendix, table of hyperparameters) are the defaults.

    From the paper: discount 0.5 annealed to 0.99, tau 0.005, AdamW with learning rate
    3e-4 for actor, critic and entropy coefficient, initial alpha 0.2, target entropy
    -3.5 for 7-D and -1.5 for 3-D actions (``None`` here means ``-action_size / 2``,
    which gives both), log alpha >= -8, log sigma in [-5, 2], gradient-clip norm 10,
    cost scale 0.1, MLP 4 x 512, batch 512, replay 10^6, training seed 7.

    Not in the paper: the AdamW weight decay (PyTorch's default 0.01) and the shape of
    the annealing (``discount``: geometric approach of ``1 - gamma`` to 0.01, reached at
    80% of the run, the continuous form of Fisac et al.'s ``1 - gamma <- k (1 - gamma)``).

    MJX-parallel numbers (the paper collected 500 steps from one robosuite env per epoch
    and took 800 gradient steps, i.e. ~820 sampled transitions per collected one, for
    10^4 epochs over 3-5 days). Here one epoch collects ``num_envs x collect_steps``
    transitions (default 2048 x 16 = 32,768) and takes ``grad_steps`` (512) updates; the
    *replay ratio* ``grad_steps * batch_size / (num_envs * collect_steps)`` (default 8)
    is the number of times each transition is sampled on average and does not depend on
    the learning rate: fresh data is cheap with MJX, so a low ratio avoids overfitting
    stale data while the gradient-step count (default 1000 epochs -> 512k updates) sets
    how far the HJ backups propagate. ``total_env_steps`` (if set) overrides ``epochs``.
    On the CPU (tests, toy env) use small values: e.g. 64 envs, 2 x 64 networks.

    Behaviour policy (per environment, drawn again at every episode start):
    ``behaviour_nominal`` nominal + Gaussian noise of std ``exploration_noise``,
    ``behaviour_actor`` actor samples, the rest the *filtered* noisy nominal (kept where
    the current critic gives ``Q(z, a) >= filter_threshold``, else an actor sample). So
    the buffer holds the nominal's unsafe approaches and the actor's recoveries.
    """

    # What to train
    task: str = "safe_grab"  # label saved in the filter's spec (train() takes the env itself)
    obs_mode: str = "gt"
    filter_kind: str = "general"
    single_constraints: tuple[int, ...] | None = None  # Single: atomic codes to train (all)
    seed: int = 7
    # Value and schedule: objective None takes the task's own (Env.hj_objective: "reach" for
    # Stack Blocks, "avoid" elsewhere; see mjx_hj.hj)
    objective: str | None = None
    discount: str = "geometric:0.5:0.99:0.8"
    epochs: int = 1000
    total_env_steps: int | None = None
    num_envs: int = 2048
    collect_steps: int = 16
    grad_steps: int = 512
    batch_size: int = 512
    buffer_capacity: int = 1_000_000
    # Networks
    hidden_size: int = 512
    depth: int = 4
    # SAC-HJ (scalar: sweepable)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    weight_decay: float = 0.01
    grad_clip_norm: float = 10.0
    tau: float = 0.005
    init_alpha: float = 0.2
    target_entropy: float | None = None
    log_alpha_min: float = -8.0
    cost_scale: float = 0.1
    # Weight of the twins' minimum in the bootstrap V(s') (1: SAC's conservative min, the
    # paper's; 0: their mean). Not in the paper: each backup's min is biased low by about
    # half the twins' spread, and the HJ recursion compounds that bias over 1 / (1 - gamma)
    # steps (issue 16's ablation measures it).
    twin_min_weight: float = 1.0
    # Multi-step HJ targets (not in the paper; issue 16): each target backs up through up to
    # n_step consecutive collected transitions (1: the paper's one-step Eq. 1), and rho in
    # y = rho max(y_1, y_n) + (1 - rho) y_n (1: optimality tightening, the n-step value as a
    # lower bound; 0: the plain n-step target). Both are traced (sweepable); the static
    # segment_length (None: n_step; at most collect_steps) is how many transitions each
    # sample holds, so members with n_step <= segment_length share one program.
    # Online (GT) training only.
    n_step: int = 1
    n_step_tightening: float = 1.0
    segment_length: int | None = None
    # Data coverage (not in the paper; issue 16): the share of episode starts taken from
    # states seen along recent rollouts of every behaviour (train.loop.restart_from_pool)
    # instead of env.reset (traced, sweepable); restart_pool (static; None: on iff
    # restart_fraction > 0) keeps the pool of such states, one per env.
    restart_fraction: float = 0.0
    restart_pool: bool | None = None
    # Behaviour policy (scalar: sweepable)
    exploration_noise: float = 0.3
    # Noise levels spread over the envs (not in the paper; issue 16): env e of N adds noise of
    # std exploration_noise * (1 - spread * (e + 0.5) / N) (train.loop.noise_scales). 0: every
    # env at exploration_noise (the paper's mixture). Measured on Safe Grab: the nominal with
    # white noise of std 0.1 on its 7-D action grasps the block in 25% of episodes and never
    # reaches the goal; at 0.3, never grasps. So at 0 the buffer holds no grasp, transport or
    # goal state and the critic extrapolates where the filter hands back; at 1 the quietest
    # envs run the nominal nearly clean.
    exploration_noise_spread: float = 0.0
    behaviour_nominal: float = 0.4
    behaviour_actor: float = 0.3
    filter_threshold: float = 0.0
    # Logging and checkpoints
    checkpoint_every: int = 100
    log_every: int = 1
    storage_dtype: str = "float32"  # of the saved filter (float16 halves shipped files; loads as float32)
    # Warm start: a trained filter directory whose actor and critic start this run (same
    # sizes and kind; optimisers, alpha and replay start fresh). Ignored on resume.
    init_from: str | None = None

    def __post_init__(self):
        """Every field checked here, so no run (and no resume comparison) ever sees a NaN."""
        if isinstance(self.single_constraints, list):
            object.__setattr__(self, "single_constraints", tuple(self.single_constraints))
        if self.filter_kind not in FILTER_KINDS:
            raise ValueError(f"filter_kind {self.filter_kind!r} is not one of {list(FILTER_KINDS)}")
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode {self.obs_mode!r} is not one of {list(OBS_MODES)}")
        if self.storage_dtype not in STORAGE_DTYPES:
            raise ValueError(f"storage_dtype {self.storage_dtype!r} is not one of {list(STORAGE_DTYPES)}")
        self._check_single_constraints()
        validation.seed("seed", self.seed)
        for name in ("epochs", "num_envs", "collect_steps", "grad_steps", "batch_size",
                     "buffer_capacity", "hidden_size", "checkpoint_every", "log_every", "n_step"):
            validation.integer(name, getattr(self, name), 1)
        validation.integer("depth", self.depth, 0)
        if self.total_env_steps is not None:
            validation.integer("total_env_steps", self.total_env_steps, 1)
        if self.buffer_capacity < self.num_envs:
            raise ValueError(
                f"buffer_capacity={self.buffer_capacity} must hold one step of all "
                f"num_envs={self.num_envs} environments"
            )
        if self.segment_length is not None:
            validation.integer("segment_length", self.segment_length, 1)
            if self.segment_length < self.n_step:
                raise ValueError(f"segment_length={self.segment_length} is shorter than n_step={self.n_step}")
        if self.segments > self.collect_steps:
            raise ValueError(
                f"n_step={self.n_step} (segment_length={self.segments}) exceeds collect_steps="
                f"{self.collect_steps}: a segment must lie in the steps collected before the first update"
            )
        self._check_scalars()
        if self.restart_pool is False and self.restart_fraction > 0:
            raise ValueError(f"restart_fraction={self.restart_fraction} needs the pool: restart_pool=False keeps none")
        if self.behaviour_nominal + self.behaviour_actor > 1.0 + 1e-9:
            raise ValueError(
                f"behaviour_nominal + behaviour_actor = "
                f"{self.behaviour_nominal + self.behaviour_actor} exceeds 1"
            )
        hj.from_spec(self.discount)  # raises with the accepted formats
        if self.objective is not None and self.objective not in hj.OBJECTIVES:
            raise ValueError(f"objective {self.objective!r} is not one of {list(hj.OBJECTIVES)} (or None: the task's)")

    def _check_single_constraints(self) -> None:
        if self.single_constraints is None:
            return
        if self.filter_kind != "single":
            raise ValueError("single_constraints is only meaningful with filter_kind='single'")
        for k in self.single_constraints:
            validation.integer("single_constraints entry", k, 0)  # the env bounds it (loop.population_for)
        if len(set(self.single_constraints)) != len(self.single_constraints):
            raise ValueError(f"single_constraints={self.single_constraints!r} names a constraint twice")

    def _check_scalars(self) -> None:
        """The SAC-HJ and behaviour scalars: finite (in float32, as Hyper holds them) and in range."""
        top = FLOAT32_MAX
        for name in ("actor_lr", "critic_lr", "alpha_lr", "grad_clip_norm", "init_alpha", "cost_scale"):
            _scalar(name, getattr(self, name), 0.0, top, low_open=True)
        for name in ("weight_decay", "exploration_noise"):
            _scalar(name, getattr(self, name), 0.0, top)
        _scalar("tau", self.tau, 0.0, 1.0, low_open=True)
        for name in ("behaviour_nominal", "behaviour_actor", "twin_min_weight", "n_step_tightening",
                     "restart_fraction", "exploration_noise_spread"):
            _scalar(name, getattr(self, name), 0.0, 1.0)
        for name in ("log_alpha_min", "filter_threshold") + (() if self.target_entropy is None else ("target_entropy",)):
            _scalar(name, getattr(self, name), -top, top)

    # Derived numbers
    @property
    def keeps_restart_pool(self) -> bool:
        """Whether training keeps a pool of rollout states (static): ``restart_pool``, else
        ``restart_fraction > 0``."""
        return self.restart_fraction > 0 if self.restart_pool is None else bool(self.restart_pool)

    @property
    def segments(self) -> int:
        """Transitions per sampled segment (static): ``segment_length``, else ``n_step``."""
        return self.n_step if self.segment_length is None else self.segment_length

    @property
    def env_steps_per_epoch(self) -> int:
        return self.num_envs * self.collect_steps

    @property
    def num_epochs(self) -> int:
        """``epochs``, or enough epochs for ``total_env_steps`` when that is set."""
        if self.total_env_steps is None:
            return self.epochs
        return max(1, math.ceil(self.total_env_steps / self.env_steps_per_epoch))

    @property
    def replay_ratio(self) -> float:
        """Average number of times a collected transition is sampled for a gradient."""
        return self.grad_steps * self.batch_size / self.env_steps_per_epoch

    @property
    def schedule(self) -> hj.Schedule:
        return hj.from_spec(self.discount)

    def progress(self, epoch: int) -> float:
        """Training progress of ``epoch``: 0 at the first, 1 at the last."""
        return epoch / max(self.num_epochs - 1, 1)

    def hyper(self, action_size: int) -> Hyper:
        """The scalar hyperparameters as arrays (``target_entropy`` resolved)."""
        values = {name: getattr(self, name) for name in SCALAR_FIELDS}
        if values["target_entropy"] is None:
            values["target_entropy"] = -action_size / 2.0
        return Hyper(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})

    # JSON round trip
    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "TrainConfig":
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"unknown TrainConfig fields {unknown}; accepted: {names}")
        return cls(**values)

    @classmethod
    def from_json(cls, text: str) -> "TrainConfig":
        return cls.from_dict(json.loads(text))

    def differences(self, other: "TrainConfig", ignore: tuple[str, ...] = ()) -> list[str]:
        """``'field: self_value != other_value'`` for each differing field."""
        return [
            f"{f.name}: {getattr(self, f.name)!r} != {getattr(other, f.name)!r}"
            for f in dataclasses.fields(self)
            if f.name not in ignore and getattr(self, f.name) != getattr(other, f.name)
        ]
