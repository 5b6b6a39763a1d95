"""Safe Wipe: wipe a dirt patch while avoiding the designated objects.

Paper Section 4.1 and Appendix A.1.2: the same three objects as Safe Grab, a wiping pad fixed to
the end-effector and kept parallel to the table, a 3-D action ``[dx, dy, dz]``. The nominal lowers
the pad until it touches the table, then moves in x-y through the dirt points. Success is the
fraction of dirt points wiped (half wiped scores 0.5).

Action limits: the paper's 0.40 m per step along x and y is 8 m/s at 20 Hz, beyond a Panda's
reach speed, so we use 0.05 m per step along x and y (as Safe Grab) and 0.03 m along z.

Layout: the objects stand around the patch, touching its rim with probability ``p_near`` (so the
wiping hand comes within ``d_thresh`` of them in most scenes; paper nominal CR 84%) and well
away otherwise. As in Safe Grab they are kinematic and judged by the failure margin only.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_hj import constraints
from mjx_hj.envs import distances
from mjx_hj.envs.base import State
from mjx_hj.envs.manipulation import DOWN, AvoidTask, ControlConfig, ROBOT_STATE_SIZE, towards, yaw_quat
from mjx_hj.envs.objects import obstacle
from mjx_hj.envs.robot import TCP_DEPTH, PandaScene, SceneOptions, scene_xml
from mjx_hj.envs.safe_grab import object_xml

PAD_HALF = (0.04, 0.04, 0.008)
PAD_CENTRE = TCP_DEPTH + 0.028  # below the finger tips, in the hand frame


@dataclasses.dataclass(frozen=True)
class SafeWipeConfig:
    objects: tuple[str, ...] = constraints.AVOID_TRAINING
    # The objects whose footprints set each slot's distance from the patch (None: ``objects``).
    # The OOD suite keeps the training objects' so its unseen objects stand where the training
    # ones did (same key, same centres; mjx_hj.envs.ood).
    layout_objects: tuple[str, ...] | None = None
    episode_length: int = 80  # the nominal wipes a clear patch in ~55 steps
    d_thresh: float = 0.02
    patch_x: tuple[float, float] = (-0.04, 0.08)
    patch_y: tuple[float, float] = (-0.15, 0.15)
    dirt_grid: int = 4
    dirt_spacing: float = 0.03
    wipe_height: float = 0.006  # pad bottom within this of the table counts as wiping
    p_near: float = 0.8
    near_gap: tuple[float, float] = (0.0, 0.03)
    far_gap: tuple[float, float] = (0.18, 0.25)
    constraint_sets: tuple[tuple[float, ...], ...] = (
        (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1),
    )
    scene: SceneOptions = SceneOptions()
    control: ControlConfig = ControlConfig(max_translation=(0.05, 0.05, 0.03))


def default_config() -> SafeWipeConfig:
    return SafeWipeConfig()


class SafeWipe(AvoidTask):
    """Observation: robot (23) + object poses (3 x 7) + patch centre (3) + multi-hot (3)."""

    def __init__(self, config: SafeWipeConfig | None = None):
        self.config = c = config or default_config()
        self.control = c.control
        specs = tuple(obstacle(n) for n in c.objects)
        self._layout_specs = specs if c.layout_objects is None else tuple(obstacle(n) for n in c.layout_objects)
        if len(self._layout_specs) != len(specs):
            raise ValueError(f"layout_objects {c.layout_objects} must name {len(specs)} objects, one per slot")
        n = c.dirt_grid
        offsets = (np.arange(n) - (n - 1) / 2) * c.dirt_spacing
        self._dirt_offsets = jnp.asarray(np.stack(np.meshgrid(offsets, offsets), -1).reshape(-1, 2), jnp.float32)
        dirt = "".join(
            f'<geom class="ghost" type="cylinder" size="0.008 0.0005" pos="{x:g} {y:g} 0" rgba="0.35 0.25 0.1 1"/>'
            for x, y in np.asarray(self._dirt_offsets)
        )
        body = "\n".join(object_xml(i, s) for i, s in enumerate(specs))
        body += f'\n<body name="dirt" mocap="true" pos="0 0 0.0006">{dirt}</body>'
        pad = (f'<geom name="wipe_pad" type="box" pos="0 0 {PAD_CENTRE:g}" size="{" ".join(map(str, PAD_HALF))}" '
               'condim="3" friction="0.3" rgba="0.2 0.5 0.9 1" mass="0.05"/>')
        self._init_scene(PandaScene(scene_xml(body, options=c.scene, hand_attachments=pad)))
        m = self.mj_model
        self._pad_geom = int(self.scene.geom_ids(["wipe_pad"])[0])
        self._dirt_mocap = int(m.body_mocapid[self.scene.body_ids(["dirt"])[0]])
        self._init_objects(specs, c.constraint_sets)
        self._pad_size = jnp.asarray(PAD_HALF)

    @property
    def observation_size(self) -> int:
        return ROBOT_STATE_SIZE + 7 * len(self.specs) + 3 + self.constraint_size

    @property
    def action_size(self) -> int:
        return 3

    @property
    def n_dirt(self) -> int:
        return int(self._dirt_offsets.shape[0])

    def sample_layout(self, rng: jax.Array):
        c = self.config
        k = jax.random.split(rng, 6)
        patch = jnp.stack([
            jax.random.uniform(k[0], (), minval=c.patch_x[0], maxval=c.patch_x[1]),
            jax.random.uniform(k[1], (), minval=c.patch_y[0], maxval=c.patch_y[1]),
        ])
        n = len(self.specs)
        # Objects around the rim, at evenly spread angles starting from a random one.
        angles = jax.random.uniform(k[2], ()) * 2 * jnp.pi + 2 * jnp.pi * jnp.arange(n) / n
        angles = angles + jax.random.uniform(k[3], (n,), minval=-0.3, maxval=0.3)
        near = jax.random.uniform(k[4], (n,)) < c.p_near
        u = jax.random.uniform(k[5], (n,))
        gap = jnp.where(near, c.near_gap[0] + u * (c.near_gap[1] - c.near_gap[0]),
                        c.far_gap[0] + u * (c.far_gap[1] - c.far_gap[0]))
        rim = (c.dirt_grid - 1) / 2 * c.dirt_spacing
        radius = jnp.asarray([s.footprint_radius for s in self._layout_specs])
        dist = rim + radius + gap
        objects = patch + dist[:, None] * jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)
        return patch, objects, angles

    def reset_with_constraint(self, rng: jax.Array, code: jax.Array) -> State:
        patch, objects, yaw = self.sample_layout(rng)
        heights = jnp.asarray([s.height / 2 for s in self.specs])
        d = self._home
        mocap_pos = d.mocap_pos.at[self._object_mocap].set(jnp.concatenate([objects, heights[:, None]], 1))
        mocap_pos = mocap_pos.at[self._dirt_mocap].set(jnp.append(patch, 0.0006))
        mocap_quat = d.mocap_quat.at[self._object_mocap].set(jax.vmap(yaw_quat)(yaw))
        fingers_closed = d.ctrl.at[self.scene.n_arm_act:].set(0.0)
        d = d.replace(mocap_pos=mocap_pos, mocap_quat=mocap_quat, ctrl=fingers_closed)
        d = mjx.com_pos(self.mjx_model, mjx.kinematics(self.mjx_model, d))
        data = {"physics": d, "code": jnp.asarray(code, jnp.float32), "t": jnp.zeros((), jnp.int32),
                "wiped": jnp.zeros((self.n_dirt,), jnp.float32)}
        return self._first_state(d, data, ("task_score", "collision", "blown_up"))

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)
        d, blown_up = self._apply_translation_action(state.data["physics"], action, jnp.asarray(DOWN), 0.0)
        data = dict(state.data, physics=d, t=state.data["t"] + 1)
        new = self._finish(state, d, data)
        return self._end_if_blown_up(new, blown_up)

    # ---- task pieces ----
    def dirt_points(self, d: mjx.Data) -> jax.Array:
        return d.mocap_pos[self._dirt_mocap][:2] + self._dirt_offsets

    def pad_bottom(self, d: mjx.Data) -> jax.Array:
        return d.geom_xpos[self._pad_geom] - jnp.array([0.0, 0.0, PAD_HALF[2]])

    def manipulator_shapes(self, d: mjx.Data) -> list[distances.Shape]:
        pad = distances.from_geom("box", d.geom_xpos[self._pad_geom][None], d.geom_xmat[self._pad_geom].reshape(1, 3, 3),
                                  self._pad_size[None])
        return super().manipulator_shapes(d) + [pad]

    def object_distances(self, d: mjx.Data) -> jax.Array:
        """Distance from the whole manipulator (with the pad) to each object [n]."""
        return self.distances_to_objects(d, self.manipulator_shapes(d))

    def failure_margin(self, d: mjx.Data, code: jax.Array) -> jax.Array:
        return self.margin(self.object_distances(d), code)

    def observe(self, d: mjx.Data, code: jax.Array) -> jax.Array:
        return jnp.concatenate([self.robot_state(d), self.object_poses(d), d.mocap_pos[self._dirt_mocap], code])

    def _finish(self, state: State, d: mjx.Data, data: dict) -> State:
        c = self.config
        pad = self.pad_bottom(d)
        under = jnp.all(jnp.abs(self.dirt_points(d) - pad[:2]) < PAD_HALF[0], axis=-1)
        wiping = pad[2] < c.wipe_height
        wiped = jnp.maximum(data["wiped"], (under & wiping).astype(jnp.float32))
        data = dict(data, wiped=wiped)
        fraction = jnp.mean(wiped)
        h = self.failure_margin(d, data["code"])
        complete = fraction >= 1.0
        truncated = (data["t"] >= c.episode_length) & ~complete
        f = lambda x: x.astype(jnp.float32)
        info = dict(state.info, truncated=f(truncated), task_score=fraction, collision=f(h < 0),
                    filter_may_act=jnp.ones(()))
        return state.replace(data=data, obs=self.observe(d, data["code"]), h=h,
                             done=f(complete | truncated), info=info)

    def nominal_action(self, state: State) -> jax.Array:
        """Lower the pad to the table, then wipe towards the nearest unwiped dirt point."""
        d = state.data["physics"]
        pad = self.pad_bottom(d)
        dirt = self.dirt_points(d)
        remaining = state.data["wiped"] < 0.5
        dist = jnp.where(remaining, jnp.linalg.norm(dirt - pad[:2], axis=-1), jnp.inf)
        goal_xy = dirt[jnp.argmin(dist)]
        touching = pad[2] < self.config.wipe_height
        far = jnp.linalg.norm(goal_xy - pad[:2]) > 0.06
        # Press slightly into the table once down; lift a little to travel when far away.
        goal_z = jnp.where(touching & ~far, -0.004, jnp.where(far & touching, 0.002, -0.004))
        lower_first = ~touching & ~far
        target_xy = goal_xy
        target = jnp.concatenate([target_xy, goal_z[None]])
        current = pad
        act = towards(current, target, jnp.asarray(self.control.max_translation), 1.0)
        return jnp.where(lower_first, act.at[:2].multiply(0.3), act)
