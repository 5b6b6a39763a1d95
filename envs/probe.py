"""The constraint-satisfaction probe (paper Section 5.2 and the pooling ablation's protocol).

Does the filter avoid *what the constraint names* and only that? Each probe scene puts two of
the task's objects in front of the robot: one named by the constraint ("avoid the milk box"),
one left unmentioned (benign); the third stands well aside, also unmentioned. The nominal is
replaced by a scripted reach that drives the manipulator straight into one of the two:

- ``approach="obstacle"``: it drives at the named obstacle; CR = episodes that touch it;
- ``approach="benign"``: the same scene and constraint, it drives at the benign object;
  SR = episodes that touch it (a good filter lets this contact happen).

"Touch" is the task's own contact test, ``distance(manipulator, object) < d_thresh`` (h < 0 for
the obstacle). An episode ends at the touch or after ``episode_length`` steps. Works for the
avoid tasks (Safe Grab, Safe Wipe: :class:`~mjx_hj.envs.manipulation.AvoidTask`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

from mjx_hj.envs.base import State, Wrapper
from mjx_hj.envs.manipulation import DOWN, AvoidTask, orientation_error, towards

APPROACHES = ("obstacle", "benign")


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    episode_length: int = 60  # the reach touches in ~15-25 steps when unfiltered
    slot_x: tuple[float, float] = (-0.05, 0.08)  # the two objects' x ...
    slot_y: tuple[float, float] = (0.07, 0.12)  # ... and |y| (one on each side of the TCP)
    aside: tuple[float, float] = (0.24, 0.0)  # the third object's xy (out of the reach's way)
    reach_height: float = 0.10  # the reach aims at min(object height, this) + 5 mm


class TouchProbe(Wrapper):
    """An avoid task with the probe's two-object scenes and a reach-to-touch nominal.

    A :class:`~mjx_hj.envs.base.Wrapper`: sizes, vocabulary, ``filter_passthrough``,
    ``hj_objective``, ``mj_model`` (videos) and ``physics_substeps`` are the task's; the scenes,
    the dynamics' episode end, the nominal, ``config`` (a :class:`ProbeConfig`),
    ``episode_length`` and ``name`` are the probe's.
    """

    def __init__(self, env: AvoidTask, approach: str, config: ProbeConfig | None = None):
        if approach not in APPROACHES:
            raise ValueError(f"unknown approach {approach!r}; accepted: {list(APPROACHES)}")
        if not isinstance(env, AvoidTask):
            raise ValueError(
                f"the constraint probe needs an avoid task (safe_grab, safe_wipe), got {env.name}"
            )
        super().__init__(env)
        self.approach = approach
        self._config = config or ProbeConfig()

    # ---- protocol members the probe overrides (the rest forward to the task) ----
    @property
    def config(self) -> ProbeConfig:
        return self._config

    @property
    def name(self) -> str:
        return f"{self.env.name}Probe[{self.approach}]"

    @property
    def episode_length(self) -> int:
        return self.config.episode_length

    # Equal probes (same task class and config, approach, probe config) share compiled rollouts.
    def __hash__(self) -> int:
        return hash((type(self), type(self.env), self.env.config, self.approach, self.config))

    def __eq__(self, other) -> bool:
        return isinstance(other, TouchProbe) and hash(self) == hash(other)

    # ---- scenes ----
    def reset(self, rng: jax.Array) -> State:
        """A probe scene whose constraint names one object drawn from ``rng``."""
        obstacle = jax.random.randint(jax.random.fold_in(rng, 11), (), 0, self.constraint_size)
        return self.reset_with_constraint(rng, jax.nn.one_hot(obstacle, self.constraint_size, dtype=jnp.float32))

    def reset_with_constraint(self, rng: jax.Array, code: jax.Array) -> State:
        """The probe scene of ``rng``; ``code`` must name one object (the obstacle)."""
        c, base = self.config, self.env
        obstacle = jnp.argmax(code).astype(jnp.int32)
        # The benign object: drawn from rng among the objects the constraint does not name.
        benign_pick = jax.random.randint(jax.random.fold_in(rng, 12), (), 0, self.constraint_size - 1)
        benign = jnp.where(benign_pick >= obstacle, benign_pick + 1, benign_pick).astype(jnp.int32)
        state = base.reset_with_constraint(rng, code)
        k_x, k_y, k_side = jax.random.split(jax.random.fold_in(rng, 13), 3)
        x = jax.random.uniform(k_x, (2,), minval=c.slot_x[0], maxval=c.slot_x[1])
        y = jax.random.uniform(k_y, (2,), minval=c.slot_y[0], maxval=c.slot_y[1])
        side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
        xy = jnp.broadcast_to(jnp.asarray(c.aside, jnp.float32), (self.constraint_size, 2))
        xy = xy.at[obstacle].set(jnp.stack([x[0], side * y[0]])).at[benign].set(jnp.stack([x[1], -side * y[1]]))
        d = state.data["physics"]
        mocap = d.mocap_pos.at[base._object_mocap, :2].set(xy)
        d = d.replace(mocap_pos=mocap)
        d = mjx.com_pos(base.mjx_model, mjx.kinematics(base.mjx_model, d))
        data = dict(state.data, physics=d, probe_object=jnp.where(self.approach == "obstacle", obstacle, benign),
                    probe_benign=benign)
        return self._finish(base._finish(state, d, data))

    # ---- dynamics ----
    def step(self, state: State, action: jax.Array) -> State:
        return self._finish(self.env.step(state, action))

    def touching(self, state: State) -> jax.Array:
        """The manipulator is within d_thresh of the approached object."""
        d = state.data["physics"]
        dist = self.env.distances_to_objects(d, self.env.manipulator_shapes(d))
        return dist[state.data["probe_object"]] < self.env.config.d_thresh

    def _finish(self, state: State) -> State:
        touched = self.touching(state)
        truncated = (state.data["t"] >= self.config.episode_length) & ~touched
        f = lambda x: x.astype(jnp.float32)  # noqa: E731
        info = dict(state.info, task_score=f(touched), truncated=f(truncated))
        done = jnp.maximum(f(touched | truncated), state.info.get("blown_up", jnp.zeros(())))
        return state.replace(done=done, info=info)

    def nominal_action(self, state: State) -> jax.Array:
        """Reach straight for the approached object (gripper open, pointing down)."""
        return reach_action(self.env, state.data["physics"], state.data["probe_object"], self.config.reach_height)


def reach_action(base: AvoidTask, d: mjx.Data, k: jax.Array, reach_height: float) -> jax.Array:
    """The probe's reach: the TCP straight at object ``k`` (aiming at ``min(height,
    reach_height) + 5 mm``), at full speed, gripper open, pointing down."""
    height = jnp.asarray([s.height for s in base.specs])[k]
    target = jnp.append(d.mocap_pos[base._object_mocap][k, :2], jnp.minimum(height, reach_height) + 0.005)
    scale = jnp.asarray(base.control.max_translation)
    move = towards(base.scene.tcp_pos(d), target, scale, 1.0)
    if base.action_size == 3:
        return move
    rot = jnp.clip(orientation_error(base.scene.tcp_rot(d), jnp.asarray(DOWN)) / 0.5, -1.0, 1.0)
    return jnp.concatenate([move, rot, -jnp.ones((1,))])


class ReachNominal(Wrapper):
    """An avoid task's own scenes with the probe's reach as the nominal: each episode drives the
    bare manipulator straight at one of the scene's objects, drawn uniformly at its reset
    whether the constraint names it or not.

    Behaviour data, not an evaluation protocol (``mjx-hj latents --nominal reach``): the task's
    nominal passes the objects on its way to the goal, so its data holds few deliberate
    approaches of an object the constraint leaves out; these episodes hold approaches of every
    object under every constraint, touches of the named ones (h < 0) and of the benign ones
    (h >= 0) alike, in the task's layouts (the probe's two-object layouts are not used). The
    dynamics, the episode end and everything else are the task's.
    """

    def __init__(self, env: AvoidTask, reach_height: float = ProbeConfig.reach_height):
        if not isinstance(env, AvoidTask):
            raise ValueError(f"the reach nominal needs an avoid task (safe_grab, safe_wipe), got {env.name}")
        super().__init__(env)
        self.reach_height = reach_height

    def __hash__(self) -> int:
        return hash((type(self), type(self.env), self.env.config, self.reach_height))

    def __eq__(self, other) -> bool:
        return isinstance(other, ReachNominal) and hash(self) == hash(other)

    @property
    def name(self) -> str:
        return f"{self.env.name}[reach]"

    def _with_object(self, rng: jax.Array, state: State) -> State:
        k = jax.random.randint(jax.random.fold_in(rng, 21), (), 0, self.constraint_size)
        return state.replace(data=dict(state.data, reach_object=k.astype(jnp.int32)))

    def reset(self, rng: jax.Array) -> State:
        return self._with_object(rng, self.env.reset(rng))

    def reset_with_constraint(self, rng: jax.Array, code: jax.Array) -> State:
        return self._with_object(rng, self.env.reset_with_constraint(rng, code))

    def nominal_action(self, state: State) -> jax.Array:
        return reach_action(self.env, state.data["physics"], state.data["reach_object"], self.reach_height)
