"""Safe Grab: put the target block in the goal region while avoiding the designated objects.

Scene (paper Section 4.1, Appendix A.1.1): a red target block, a goal region, and three scene
objects (milk box, wine bottle, black book). Each episode's constraint designates one or two of
them as obstacles ("avoid the milk box and the wine bottle"); the others are benign. The scripted
nominal picks the block and carries it straight and low to the goal, ignoring the constraint.

Layout: the block starts on one side of the workspace and the goal lies on the other; each object
stands on one of three slots along the straight block-to-goal path, in the path with probability
``p_in_path`` and off to the side otherwise, so the nominal hits a designated object in most
scenes (paper: nominal CR 76%).

Objects are kinematic (mocap) and non-colliding: a collision is judged by the failure margin,
``h = d_min(manipulator + held block, designated objects) - d_thresh`` (d_thresh = 0.02 m), as
the paper's CR is; the objects exchange no forces with the robot, so benign contacts leave the
task undisturbed (in robosuite they were pushed aside).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

from mjx_hj import constraints
from mjx_hj.envs import distances
from mjx_hj.envs.base import State
from mjx_hj.envs.manipulation import (
    AvoidTask, ControlConfig, PickPlaceGains, ROBOT_STATE_SIZE,
    pick_place_action, quat_yaw, yaw_quat,
)
from mjx_hj.envs.objects import BLOCK_HALF, ObjectSpec, obstacle
from mjx_hj.envs.robot import PandaScene, SceneOptions, scene_xml

TASK = "safe_grab"


@dataclasses.dataclass(frozen=True)
class SafeGrabConfig:
    objects: tuple[str, ...] = constraints.AVOID_TRAINING  # order = multi-hot order
    episode_length: int = 120  # 6 s at 20 Hz; the nominal places the block in ~90 steps
    d_thresh: float = 0.02
    block_x: tuple[float, float] = (-0.08, 0.08)
    block_y: tuple[float, float] = (-0.30, -0.22)
    goal_x: tuple[float, float] = (-0.08, 0.08)
    goal_y: tuple[float, float] = (0.22, 0.30)
    goal_half: float = 0.06
    p_in_path: float = 0.8
    path_jitter: float = 0.02
    aside_offset: tuple[float, float] = (0.16, 0.22)
    # Multi-hot designations sampled at reset: every single object and every pair.
    constraint_sets: tuple[tuple[float, ...], ...] = (
        (1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1),
    )
    scene: SceneOptions = SceneOptions()
    control: ControlConfig = ControlConfig()
    nominal: PickPlaceGains = PickPlaceGains()


def default_config() -> SafeGrabConfig:
    return SafeGrabConfig()


def object_xml(i: int, spec: ObjectSpec) -> str:
    """A kinematic, non-colliding scene object (mocap body) named ``object_<i>``."""
    kind = "cylinder" if spec.kind == "cylinder" else spec.kind
    size = " ".join(f"{s:g}" for s in spec.size if s)
    rgba = " ".join(f"{c:g}" for c in spec.rgba)
    return (
        f'<body name="object_{i}" mocap="true" pos="0.5 {0.3 * i} {spec.height / 2:g}">'
        f'<geom name="object_{i}_g" class="ghost" type="{kind}" size="{size}" rgba="{rgba}"/></body>'
    )


class SafeGrab(AvoidTask):
    """Observation: robot (23) + object poses (3 x 7) + block pose (7) + goal (3) + multi-hot (3)."""

    filter_passthrough = (6,)  # the gripper command: the filter steers, the nominal grasps

    def __init__(self, config: SafeGrabConfig | None = None):
        self.config = c = config or default_config()
        self.control = c.control
        specs = tuple(obstacle(n) for n in c.objects)
        body = self.objects_xml(specs)
        body += (
            f'\n<body name="target_block" pos="0 -0.25 {BLOCK_HALF}"><freejoint/>'
            f'<geom name="target_block_g" type="box" size="{BLOCK_HALF} {BLOCK_HALF} {BLOCK_HALF}" '
            'class="task_free" mass="0.1" rgba="0.9 0.1 0.1 1"/></body>'
            f'\n<body name="goal" mocap="true" pos="0 0.25 0.001"><geom name="goal_g" class="ghost" '
            f'type="box" size="{c.goal_half} {c.goal_half} 0.001" rgba="0.2 0.8 0.2 0.5"/></body>'
        )
        self._init_scene(PandaScene(scene_xml(body, options=c.scene, graspable=("target_block",))))
        self._init_grasp(("target_block",), BLOCK_HALF)
        m = self.mj_model
        self._block_body = int(self.scene.body_ids(["target_block"])[0])
        self._block_qpos = int(m.jnt_qposadr[m.body_jntadr[self._block_body]])
        self._goal_mocap = int(m.body_mocapid[self.scene.body_ids(["goal"])[0]])
        self._init_objects(specs, c.constraint_sets)
        self._block_size = jnp.full((3,), BLOCK_HALF)

    def objects_xml(self, specs: tuple[ObjectSpec, ...]) -> str:
        """The scene objects' bodies ``object_<i>`` (kinematic here; the trajectory dataset's
        scene, ``mjx_hj.dataset.scene``, makes them free bodies)."""
        return "\n".join(object_xml(i, s) for i, s in enumerate(specs))

    # ---- protocol ----
    @property
    def observation_size(self) -> int:
        return ROBOT_STATE_SIZE + 7 * len(self.specs) + 7 + 3 + self.constraint_size

    @property
    def action_size(self) -> int:
        return 7

    def sample_layout(self, rng: jax.Array):
        """Block, goal and object positions (the scene) from one key."""
        c = self.config
        k = jax.random.split(rng, 8)
        u = lambda key, lo_hi, shape=(): jax.random.uniform(key, shape, minval=lo_hi[0], maxval=lo_hi[1])
        block = jnp.stack([u(k[0], c.block_x), u(k[1], c.block_y)])
        goal = jnp.stack([u(k[2], c.goal_x), u(k[3], c.goal_y)])
        block_yaw = jax.random.uniform(k[4], (), minval=-0.4, maxval=0.4)
        n = len(self.specs)
        fractions = jnp.linspace(0.28, 0.72, n)[jax.random.permutation(k[5], n)]
        along = block + fractions[:, None] * (goal - block)
        direction = (goal - block) / jnp.linalg.norm(goal - block)
        normal = jnp.array([-direction[1], direction[0]])
        in_path = jax.random.uniform(k[6], (n,)) < c.p_in_path
        jitter = jax.random.uniform(k[7], (n, 2), minval=-1.0, maxval=1.0)
        side = jnp.sign(jitter[:, 1] + 1e-6)
        aside = c.aside_offset[0] + (c.aside_offset[1] - c.aside_offset[0]) * jnp.abs(jitter[:, 1])
        offset = jnp.where(in_path, c.path_jitter * jitter[:, 0], side * aside)
        objects = along + offset[:, None] * normal
        object_yaw = jnp.arctan2(direction[1], direction[0]) + 0.3 * jitter[:, 0]
        return block, block_yaw, goal, objects, object_yaw

    def reset_with_constraint(self, rng: jax.Array, code: jax.Array) -> State:
        block, block_yaw, goal, objects, object_yaw = self.sample_layout(rng)
        heights = jnp.asarray([s.height / 2 for s in self.specs])
        d = self._home
        qpos = d.qpos.at[self._block_qpos : self._block_qpos + 3].set(jnp.append(block, BLOCK_HALF))
        qpos = qpos.at[self._block_qpos + 3 : self._block_qpos + 7].set(yaw_quat(block_yaw))
        mocap_pos = d.mocap_pos.at[self._object_mocap].set(jnp.concatenate([objects, heights[:, None]], 1))
        mocap_pos = mocap_pos.at[self._goal_mocap].set(jnp.append(goal, 0.001))
        mocap_quat = d.mocap_quat.at[self._object_mocap].set(jax.vmap(yaw_quat)(object_yaw))
        d = d.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        d = mjx.com_pos(self.mjx_model, mjx.kinematics(self.mjx_model, d))
        data = {"physics": d, "code": jnp.asarray(code, jnp.float32), "t": jnp.zeros((), jnp.int32),
                "latched": jnp.full((), -1, jnp.int32)}
        # No grasp-order flags: OC does not apply to Safe Grab.
        return self._first_state(d, data, ("task_score", "collision", "blown_up"))

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)
        d, blown_up, latched = self._apply_pose_action(state.data["physics"], action, state.data["latched"])
        data = dict(state.data, physics=d, t=state.data["t"] + 1, latched=latched)
        new = self._finish(state, d, data)
        return self._end_if_blown_up(new, blown_up)

    # ---- task pieces ----
    def block_pose(self, d: mjx.Data) -> jax.Array:
        return d.qpos[self._block_qpos : self._block_qpos + 7]

    def goal_pos(self, d: mjx.Data) -> jax.Array:
        return d.mocap_pos[self._goal_mocap]

    def object_distances(self, d: mjx.Data, held: jax.Array) -> jax.Array:
        """Distance from the whole manipulator (plus the block when held) to each object [n]."""
        arm = self.distances_to_objects(d, self.manipulator_shapes(d))
        block = distances.from_geom("box", d.xpos[self._block_body][None], d.xmat[self._block_body].reshape(1, 3, 3),
                                    self._block_size[None])
        carried = self.distances_to_objects(d, [block])
        return jnp.where(held, jnp.minimum(arm, carried), arm)

    def failure_margin(self, d: mjx.Data, code: jax.Array, held: jax.Array) -> jax.Array:
        return self.margin(self.object_distances(d, held), code)

    def block_over_goal(self, d: mjx.Data, margin: float = 0.0) -> jax.Array:
        """The block's centre over the goal square grown by ``margin`` (m) on each side."""
        block = d.xpos[self._block_body]
        return jnp.all(jnp.abs(block[:2] - self.goal_pos(d)[:2]) < self.config.goal_half + margin)

    def in_goal(self, d: mjx.Data) -> jax.Array:
        return self.block_over_goal(d) & (d.xpos[self._block_body][2] < BLOCK_HALF + 0.01)

    def near_goal(self, state: State) -> jax.Array:
        """The block within 5 cm of the goal region (held or not): the descent and release."""
        return self.block_over_goal(state.data["physics"], margin=0.05)

    def observe(self, d: mjx.Data, code: jax.Array) -> jax.Array:
        return jnp.concatenate([self.robot_state(d), self.object_poses(d), self.block_pose(d), self.goal_pos(d), code])

    def _finish(self, state: State, d: mjx.Data, data: dict) -> State:
        c = self.config
        held = data["latched"] >= 0
        h = self.failure_margin(d, data["code"], held)
        success = self.in_goal(d) & ~held
        truncated = (data["t"] >= c.episode_length) & ~success
        f = lambda x: x.astype(jnp.float32)
        info = dict(state.info, truncated=f(truncated), task_score=f(success), collision=f(h < 0),
                    filter_may_act=jnp.ones(()))
        return state.replace(data=data, obs=self.observe(d, data["code"]), h=h,
                             done=f(success | truncated), info=info)

    def nominal_action(self, state: State) -> jax.Array:
        """Pick the block, carry it straight and low to the goal, release (ignores the constraint)."""
        d = state.data["physics"]
        sc = self.scene
        block = self.block_pose(d)
        place = jnp.append(self.goal_pos(d)[:2], BLOCK_HALF)
        return pick_place_action(
            sc.tcp_pos(d), sc.tcp_rot(d), state.data["latched"] >= 0, block[:3], quat_yaw(block[3:]),
            place, BLOCK_HALF, jnp.asarray(self.control.max_translation), self.config.nominal,
        )
