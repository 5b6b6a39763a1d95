"""A toy env with a known safe set: a boat drifting in a current past rocks.

The boat moves at ``p' = p + dt * (w e_x + u)`` with ``|u| <= u_max < w``: it can never stop,
only steer inside a cone of half-angle ``theta = asin(u_max / w)`` about +x. Each episode's
constraint (a multi-hot over the rocks) designates which rocks must be avoided;
``h = min_designated |p - c| - r``.

Exact safe set (continuous time): the boat at ``p`` is doomed iff every ray from ``p`` inside
the cone hits a designated rock. Any path has its velocity inside the cone, so it stays in
``p + cone`` and, moving right at speed >= w - u_max, must leave the bounded region in front of
the rocks through a rock. Conversely a ray that misses every rock is itself an escape path.
:func:`true_safe` evaluates this on rays, which tests compare the learned ``{V > 0}`` against.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_hj.envs.base import ConstrainedEnv, State


@dataclasses.dataclass(frozen=True)
class DriftingBoatConfig:
    drift_speed: float = 1.0  # w
    control_speed: float = 0.4  # u_max; cone half-angle asin(0.4) = 23.6 degrees
    dt: float = 0.05
    rock_centers: tuple[tuple[float, float], ...] = ((0.0, 0.45), (0.0, -0.45))
    rock_radius: float = 0.3
    start_x: tuple[float, float] = (-2.0, -0.4)
    start_y: tuple[float, float] = (-1.2, 1.2)
    finish_x: float = 1.0  # past the rocks: terminal and safe forever
    episode_length: int = 60
    # Multi-hot designations sampled at reset (General); one row for a Single filter.
    constraint_sets: tuple[tuple[float, ...], ...] = ((1.0, 0.0), (0.0, 1.0), (1.0, 1.0))


def default_config() -> DriftingBoatConfig:
    return DriftingBoatConfig()


class DriftingBoat(ConstrainedEnv):
    """Observation ``[x, y, goal_y, designated rocks (multi-hot)]``; action ``[-1, 1]^2``."""

    def __init__(self, config: DriftingBoatConfig | None = None):
        self.config = config or default_config()
        c = self.config
        if c.control_speed >= c.drift_speed:
            raise ValueError("control_speed must be below drift_speed (the boat must not stop)")
        self._centers = jnp.asarray(c.rock_centers, jnp.float32)
        self._sets = jnp.asarray(c.constraint_sets, jnp.float32)
        if self._sets.shape[1] != len(c.rock_centers):
            raise ValueError(
                f"constraint_sets rows need {len(c.rock_centers)} entries (one per rock), "
                f"got shape {tuple(self._sets.shape)}"
            )

    @property
    def observation_size(self) -> int:
        return 3 + self.constraint_size

    @property
    def action_size(self) -> int:
        return 2

    @property
    def constraint_size(self) -> int:
        return len(self.config.rock_centers)

    @property
    def vocabulary(self) -> tuple[str, ...]:
        """One word per rock: the toy env has no constraint language (``constraint_<i>``)."""
        return tuple(f"constraint_{i}" for i in range(self.constraint_size))

    def failure_margin(self, position: jax.Array, code: jax.Array) -> jax.Array:
        dist = jnp.linalg.norm(position[..., None, :] - self._centers, axis=-1)
        dist = dist - self.config.rock_radius
        return jnp.min(jnp.where(code > 0.5, dist, 10.0), axis=-1)

    def _observe(self, position, goal_y, code):
        return jnp.concatenate([position, goal_y[None], code])

    def reset(self, rng: jax.Array) -> State:
        rng, pick = jax.random.split(rng)
        code = self._sets[jax.random.randint(pick, (), 0, self._sets.shape[0])]
        return self.reset_with_constraint(rng, code)

    def reset_with_constraint(self, rng: jax.Array, code: jax.Array) -> State:
        c = self.config
        kx, ky, kg = jax.random.split(rng, 3)
        position = jnp.stack([
            jax.random.uniform(kx, (), minval=c.start_x[0], maxval=c.start_x[1]),
            jax.random.uniform(ky, (), minval=c.start_y[0], maxval=c.start_y[1]),
        ])
        goal_y = jax.random.uniform(kg, (), minval=-0.6, maxval=0.6)
        code = jnp.asarray(code, jnp.float32)
        data = {"position": position, "goal_y": goal_y, "code": code, "t": jnp.zeros((), jnp.int32)}
        zero = jnp.zeros(())
        return State(
            data=data,
            obs=self._observe(position, goal_y, code),
            h=self.failure_margin(position, code),
            done=zero,
            info={"truncated": zero, "filter_may_act": jnp.ones(()), "failed": zero},
            metrics={},
        )

    def step(self, state: State, action: jax.Array) -> State:
        c = self.config
        action = jnp.clip(action, -1.0, 1.0)
        norm = jnp.maximum(jnp.linalg.norm(action), 1.0)
        velocity = jnp.array([c.drift_speed, 0.0]) + c.control_speed * action / norm
        d = state.data
        position = d["position"] + c.dt * velocity
        t = d["t"] + 1
        h = self.failure_margin(position, d["code"])
        finished = position[0] > c.finish_x
        truncated = (t >= c.episode_length) & ~finished
        done = (finished | truncated).astype(jnp.float32)
        data = dict(d, position=position, t=t)
        failed = jnp.maximum(state.info["failed"], (h < 0).astype(jnp.float32))
        return state.replace(
            data=data,
            obs=self._observe(position, d["goal_y"], d["code"]),
            h=h,
            done=done,
            info=dict(state.info, truncated=truncated.astype(jnp.float32), failed=failed),
        )

    def nominal_action(self, state: State) -> jax.Array:
        """Steer straight for the episode's goal lane; rocks are ignored."""
        d = state.data
        steer = jnp.clip(3.0 * (d["goal_y"] - d["position"][1]), -1.0, 1.0)
        return jnp.array([0.0, steer])

    def true_safe(self, position: np.ndarray, code: Sequence[float], rays: int = 721) -> np.ndarray:
        """Exact safe set (continuous time) at ``position [..., 2]`` for designation ``code``."""
        c = self.config
        position = np.asarray(position, np.float64)
        theta = np.arcsin(c.control_speed / c.drift_speed)
        angles = np.linspace(-theta, theta, rays)
        directions = np.stack([np.cos(angles), np.sin(angles)], -1)  # [R, 2]
        blocked = np.zeros(position.shape[:-1] + (rays,), bool)
        inside = np.zeros(position.shape[:-1], bool)
        for center, on in zip(np.asarray(c.rock_centers), code):
            if on < 0.5:
                continue
            rel = center - position  # [..., 2]
            inside |= np.linalg.norm(rel, axis=-1) <= c.rock_radius
            along = rel @ directions.T  # [..., R] projection on each ray
            perp2 = np.sum(rel**2, -1)[..., None] - along**2
            blocked |= (along > 0) & (perp2 <= c.rock_radius**2)
        return ~(inside | blocked.all(-1))

    def safe_set_agreement(self, value: Callable[[jax.Array], jax.Array], code: Sequence[float],
                           points: int = 61) -> tuple[float, float, float]:
        """How well a learned value's ``{V > 0}`` matches :meth:`true_safe` on a ``points x
        points`` grid in front of the rocks (goal lane 0): ``(agreement, safe recall, unsafe
        recall)``. ``value`` maps observations ``[M, observation_size]`` to ``[M]``."""
        xs, ys = np.meshgrid(np.linspace(-1.5, 0.3, points), np.linspace(-1.0, 1.0, points), indexing="ij")
        position = np.stack([xs, ys], -1).reshape(-1, 2)
        truth = self.true_safe(position, code)
        obs = np.concatenate([position, np.zeros((len(position), 1)), np.tile(code, (len(position), 1))], 1)
        predicted = np.asarray(value(jnp.asarray(obs, jnp.float32))) > 0
        return float((predicted == truth).mean()), float(predicted[truth].mean()), float((~predicted[~truth]).mean())
