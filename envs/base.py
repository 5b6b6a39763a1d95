"""The env protocol: what the learner and the evaluator may rely on.

An env is a pair of pure functions over a struct-dataclass ``State`` (brax style):

    state = env.reset(rng)            # one environment; vmap for a batch
    state = env.step(state, action)   # action in [-1, 1]^action_size (clipped)
    a_nom = env.nominal_action(state) # the scripted controller (ignores the constraint)

and the sizes ``observation_size`` / ``action_size``. On ``State``:

- ``obs``: the filter's input z (GT: robot state, object poses, constraint multi-hot);
- ``h``: the failure margin of the *current* state; ``h < 0`` is failure;
- ``done``: 1.0 when the episode ended at this step (time limit, success, or a physics
  blow-up); ``info["truncated"]`` tells a time-limit end (bootstrap) from a terminal one;
- ``info``: per-step flags the metrics need, and ``filter_may_act`` (1.0 where a filter is
  allowed to override the nominal; Stack Blocks sets it to 0 once the grasp is committed);
- ``metrics``: scalars for logging.

Any env with this shape (the toy env of ``mjx_hj.envs.toy`` too) can be trained and evaluated.
"""

from __future__ import annotations

import abc
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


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
    """Base class of every env (MJX task or toy). Subclasses keep config static."""

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """A fresh episode from a PRNG key: same key, same scene and constraint."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """Advance one control step; actions outside [-1, 1] are clipped."""

    @abc.abstractmethod
    def nominal_action(self, state: State) -> jax.Array:
        """The task's scripted controller; it ignores the constraint."""

    @property
    @abc.abstractmethod
    def observation_size(self) -> int: ...

    @property
    @abc.abstractmethod
    def action_size(self) -> int: ...

    # Action entries a safety filter never changes: it takes them from a_nom (the gripper
    # command of the 7-D pose tasks). The learner trains with the same rule.
    filter_passthrough: tuple[int, ...] = ()
    # The HJ value the learner trains (mjx_hj.hj.OBJECTIVES): "avoid" a failure set, or
    # "reach" a target set (a "grasp the <colour> cube" stage starts outside it).
    hj_objective: str = "avoid"

    @property
    def episode_length(self) -> int:
        """Control steps before the time limit ends an episode."""
        return int(getattr(self, "config").episode_length)

    @property
    def name(self) -> str:
        return type(self).__name__


def reset_where_done(env: Env, state: State, rng: jax.Array) -> State:
    """Auto-reset for batched collection: episodes with ``done`` restart from ``rng``.

    ``state`` and ``rng`` carry a leading batch axis.
    """
    fresh = jax.vmap(env.reset)(rng)

    def pick(new, old):
        mask = state.done.reshape(state.done.shape + (1,) * (old.ndim - state.done.ndim))
        return jnp.where(mask > 0.5, new, old)

    return jax.tree_util.tree_map(pick, fresh, state)
