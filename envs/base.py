"""The env protocol: what the learner and the evaluator may rely on (brax / mujoco_playground style).

An env is a pair of pure functions over a struct-dataclass ``State``:

    state = env.reset(rng)                          # one environment; vmap for a batch
    state = env.reset_with_constraint(rng, code)    # the same scene draw, with this constraint
    state = env.step(state, action)                 # action in [-1, 1]^action_size (clipped)
    a_nom = env.nominal_action(state)               # the scripted controller (ignores the constraint)

:class:`Env` declares everything every env has (the functions above but the constrained
reset, the sizes, ``episode_length``, ``filter_passthrough``, ``hj_objective``, ``name``,
``config``, ``mj_model``, ``physics_substeps``); :class:`ConstrainedEnv` adds the language
constraint: ``reset_with_constraint``, ``constraint_size``, ``vocabulary`` and
``constraint_text(code)`` (the words a VL filter reads for a code). The learner and
the evaluator train and evaluate ConstrainedEnvs: every registered env (the Panda tasks, the
toy env of ``mjx_hj.envs.toy``, the probe of ``mjx_hj.envs.probe``) is one. Callers read these
members directly; there is no probing with getattr/hasattr and no per-caller fallback.

:class:`Wrapper` (brax's ``Wrapper``) wraps a ConstrainedEnv and forwards every declared member
it does not override to it, explicitly: a wrapper is a ConstrainedEnv itself, and anything not
declared here is not forwarded (reach it through ``wrapper.env`` or ``wrapper.unwrapped``).

On ``State``:

- ``obs``: the filter's input z (GT: robot state, object poses, and the constraint multi-hot
  as its last ``constraint_size`` entries);
- ``h``: the failure margin of the *current* state; ``h < 0`` is failure;
- ``done``: 1.0 when the episode ended at this step (time limit, success, or a physics
  blow-up); ``info["truncated"]`` tells a time-limit end (bootstrap) from a terminal one;
- ``info``: per-step flags the metrics need, and ``filter_may_act`` (1.0 where a filter is
  allowed to override the nominal; Stack Blocks sets it to 0 once the grasp is committed);
- ``metrics``: scalars for logging.
"""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_hj import constraints

if TYPE_CHECKING:  # mujoco is only needed for the annotation
    import mujoco


@struct.dataclass
class State:
    """One environment's state. Every leaf is a jax array (batched under vmap)."""

    data: Any  # simulator state (mjx.Data for MJX tasks, a small pytree for toy envs)
    obs: jax.Array
    h: jax.Array
    done: jax.Array
    info: dict[str, jax.Array] = struct.field(default_factory=dict)
    metrics: dict[str, jax.Array] = struct.field(default_factory=dict)


class Env(abc.ABC):
    """Base class of every env (MJX task or toy). Subclasses keep config static.

    Members with a default here (``filter_passthrough``, ``hj_objective``, ``mj_model``,
    ``physics_substeps``) are plain class attributes: an env overrides them with a class
    attribute or sets them in ``__init__`` (the MJX tasks set ``mj_model`` and
    ``physics_substeps`` from their scene).
    """

    # The env's static configuration: a frozen (hashable) dataclass set in ``__init__``, with
    # at least ``episode_length``. Envs of one class with equal configs behave alike, so the
    # learner shares compiled programs between them.
    config: Any
    # Action entries a safety filter never changes: it takes them from a_nom (the gripper
    # command of the 7-D pose tasks). The learner trains with the same rule.
    filter_passthrough: tuple[int, ...] = ()
    # The HJ value the learner trains (mjx_hj.hj.OBJECTIVES): "avoid" a failure set, or
    # "reach" a target set (a "grasp the <colour> cube" stage starts outside it).
    hj_objective: str = "avoid"
    # The MuJoCo model that renders a State's ``data["physics"]`` (videos); None for envs
    # without one (the toy env), which cannot be rendered.
    mj_model: mujoco.MjModel | None = None
    # Simulator steps per control step (throughput figures count physics steps with it).
    physics_substeps: int = 1

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """A fresh episode from a PRNG key: same key, same scene and constraint."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """Advance one control step; actions outside [-1, 1] are clipped."""

    @abc.abstractmethod
    def nominal_action(self, state: State) -> jax.Array:
        """The task's scripted controller; it ignores the constraint."""

    def near_goal(self, state: State) -> jax.Array | None:
        """Whether ``state`` lies in the task's goal region, where the filter must hand control
        back for the task to finish (training statistics: ``collect/near_goal_fraction``);
        None for tasks that define no such region."""
        return None

    @property
    @abc.abstractmethod
    def observation_size(self) -> int:
        """Entries of ``State.obs``."""

    @property
    @abc.abstractmethod
    def action_size(self) -> int:
        """Entries of an action."""

    @property
    def episode_length(self) -> int:
        """Control steps before the time limit ends an episode (``config.episode_length``)."""
        return int(self.config.episode_length)

    @property
    def name(self) -> str:
        """A readable name for logs and run records (the class name by default)."""
        return type(self).__name__


class ConstrainedEnv(Env):
    """An env whose episodes carry a constraint, a multi-hot ``code`` over ``vocabulary``.

    The code is part of the observation: ``obs[-constraint_size:]`` is the code of the
    constraint in force (Stack Blocks advances it as stages complete), and
    ``reset_with_constraint(rng, code)`` starts an episode whose observation ends with ``code``.
    ``reset(rng)`` draws the constraint from ``rng`` as well.
    """

    @abc.abstractmethod
    def reset_with_constraint(self, rng: jax.Array, code: jax.Array) -> State:
        """A fresh episode from ``rng`` under the constraint ``code`` ([constraint_size] multi-hot)."""

    @property
    @abc.abstractmethod
    def constraint_size(self) -> int:
        """Entries of a constraint code (the last entries of ``obs``)."""

    @property
    @abc.abstractmethod
    def vocabulary(self) -> tuple[str, ...]:
        """The words a code's entries stand for, in multi-hot order (``constraint_size`` of them)."""

    def constraint_text(self, code: np.ndarray) -> str:
        """The constraint ``code`` ([constraint_size], host) stands for, as the text a VL filter
        reads; ``constraints.NO_CONSTRAINT_TEXT`` ("none") for a code naming nothing.

        Default: the named ``vocabulary`` words joined by " and ". The Panda tasks give the
        paper's templates (for their training vocabularies exactly
        ``constraints.from_multi_hot(code, task).text()``); the OOD suites
        (``mjx_hj.envs.ood``) name what their scenes show. Host-side (strings): not jit-able.
        """
        words = constraints.named_words(code, tuple(self.vocabulary), f"code of {self.name}")
        return " and ".join(words) if words else constraints.NO_CONSTRAINT_TEXT


class Wrapper(ConstrainedEnv):
    """A ConstrainedEnv around another: it forwards each declared member it does not override.

    Forwarding is explicit, member by member, for what :class:`Env` and :class:`ConstrainedEnv`
    declare (rendering needs only ``mj_model`` of them); there is no ``__getattr__``, so a
    caller that needs a member the protocol does not declare fails loudly instead of reaching
    silently into the wrapped env. Subclasses override what they change, as properties or
    methods.
    """

    def __init__(self, env: ConstrainedEnv):
        if not isinstance(env, ConstrainedEnv):
            raise TypeError(f"a Wrapper wraps a ConstrainedEnv, got {type(env).__name__}")
        self.env = env

    @property
    def unwrapped(self) -> ConstrainedEnv:
        """The innermost env under any stack of wrappers."""
        env = self.env
        while isinstance(env, Wrapper):
            env = env.env
        return env

    # ---- functions ----
    def reset(self, rng: jax.Array) -> State:
        return self.env.reset(rng)

    def reset_with_constraint(self, rng: jax.Array, code: jax.Array) -> State:
        return self.env.reset_with_constraint(rng, code)

    def near_goal(self, state: State) -> jax.Array | None:
        return self.env.near_goal(state)

    def step(self, state: State, action: jax.Array) -> State:
        return self.env.step(state, action)

    def nominal_action(self, state: State) -> jax.Array:
        return self.env.nominal_action(state)

    def constraint_text(self, code: np.ndarray) -> str:
        return self.env.constraint_text(code)

    # ---- sizes, configuration, learner and rendering members ----
    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def constraint_size(self) -> int:
        return self.env.constraint_size

    @property
    def vocabulary(self) -> tuple[str, ...]:
        return self.env.vocabulary

    @property
    def config(self) -> Any:
        return self.env.config

    @property
    def episode_length(self) -> int:
        return self.env.episode_length

    @property
    def filter_passthrough(self) -> tuple[int, ...]:
        return self.env.filter_passthrough

    @property
    def hj_objective(self) -> str:
        return self.env.hj_objective

    @property
    def name(self) -> str:
        return self.env.name

    @property
    def mj_model(self) -> mujoco.MjModel | None:
        return self.env.mj_model

    @property
    def physics_substeps(self) -> int:
        return self.env.physics_substeps


def reset_where_done(env: Env, state: State, rng: jax.Array) -> State:
    """Auto-reset for batched collection: episodes with ``done`` restart from ``rng``.

    ``state`` and ``rng`` carry a leading batch axis.
    """
    return where_envs(state.done > 0.5, jax.vmap(env.reset)(rng), state)


def where_envs(mask: jax.Array, new: Any, old: Any) -> Any:
    """Per env of a batch (leading axis of every leaf): ``new`` where ``mask`` ``[N]``, else ``old``."""
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (b.ndim - mask.ndim)), a, b), new, old)
