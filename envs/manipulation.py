"""Shared machinery of the MJX manipulation tasks (playground style: one base, one module per task).

- action mapping: ``[dx, dy, dz, dRx, dRy, dRz, grip]`` (or ``[dx, dy, dz]`` for Safe Wipe) in
  [-1, 1], scaled to metres / radians per 20 Hz step, turned into joint targets by differential IK;
- physics: ``physics_substeps`` MJX steps per control step, then kinematics so ``obs`` and ``h``
  describe the state the step ended in;
- grasping: a latch per graspable block. When the pads have closed to a block's width around
  it (TCP at the block, yaw aligned, gripper closing), a weld to the hand switches on for that
  environment; opening the gripper releases it. Pads do not collide with graspable blocks: on
  MJX's few-iteration solver, box pads squeezing a 5 cm cube ejected it (measured: 4-50
  iterations, 2-10 ms steps, several contact settings), while the latch holds at 4 iterations;
- robustness: a NaN or blow-up ends that episode with ``info["blown_up"] = 1``; the last finite
  physics state is kept so no NaN leaks into batches;
- observations: the 23-D robot state ``[q(7), qdot(7), tcp_pos(3), tcp_quat(4), fingers(2)]``;
- the whole-manipulator geometry for signed distances (link capsules, hand and finger boxes).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_hj import constraints
from mjx_hj.envs import distances
from mjx_hj.envs.base import ConstrainedEnv, State
from mjx_hj.envs.robot import FINGER_OPEN, GRASP_OFFSET, PandaScene

# TCP orientation with the gripper pointing down and the fingers closing along world x.
DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], np.float32)
# The robot state's layout (PandaTask.robot_state), the first ROBOT_STATE_SIZE entries of every
# task's GT observation: arm joint angles, arm joint speeds, TCP position, TCP orientation
# (quaternion w, x, y, z), finger joints.
ROBOT_JOINTS = slice(0, 7)
ROBOT_JOINT_SPEEDS = slice(7, 14)
ROBOT_TCP_POS = slice(14, 17)
ROBOT_TCP_QUAT = slice(17, 21)
ROBOT_FINGERS = slice(21, 23)
ROBOT_STATE_SIZE = 23


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    max_translation: tuple[float, float, float] = (0.05, 0.05, 0.05)  # m per step (paper: 0.05)
    max_rotation: float = 0.5  # rad per step (paper)
    ik_damping: float = 0.05
    blow_up_speed: float = 1e3  # |qvel| above this counts as a physics blow-up


def rot_z(yaw: jax.Array) -> jax.Array:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(yaw), jnp.ones_like(yaw)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def mat_to_quat(mat: jax.Array) -> jax.Array:
    """Rotation matrix [3, 3] -> unit quaternion (w, x, y, z), w >= 0, branch-free."""
    m = mat
    t = jnp.trace(m)
    cands = jnp.stack([
        jnp.stack([1 + t, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]),
        jnp.stack([m[2, 1] - m[1, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2], m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]]),
        jnp.stack([m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 - m[0, 0] + m[1, 1] - m[2, 2], m[1, 2] + m[2, 1]]),
        jnp.stack([m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1 - m[0, 0] - m[1, 1] + m[2, 2]]),
    ])
    diag = jnp.stack([1 + t, 1 + m[0, 0] - m[1, 1] - m[2, 2], 1 - m[0, 0] + m[1, 1] - m[2, 2],
                      1 - m[0, 0] - m[1, 1] + m[2, 2]])
    q = cands[jnp.argmax(diag)]
    q = q / jnp.linalg.norm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def orientation_error(current: jax.Array, target: jax.Array) -> jax.Array:
    """Small-angle world-frame rotation taking ``current`` to ``target`` (axis * angle)."""
    return 0.5 * jnp.sum(jnp.cross(current.T, target.T), axis=0)


def towards(current: jax.Array, target: jax.Array, scale: jax.Array, speed: float = 1.0) -> jax.Array:
    """Normalised action moving ``current`` to ``target`` at up to ``speed`` of full scale."""
    return jnp.clip((target - current) / scale, -speed, speed)


class PandaTask(ConstrainedEnv):
    """Base of the MJX Panda tasks; subclasses build the scene and define the task.

    ``_init_scene`` sets the protocol's ``mj_model`` and ``physics_substeps`` from the scene.
    """

    scene: PandaScene
    control: ControlConfig
    physics_substeps: int

    def _init_scene(self, scene: PandaScene, control_dt: float = 0.05):
        self.scene = scene
        self.mj_model = scene.mj_model
        self.mjx_model = scene.mjx_model
        self.physics_substeps = int(round(control_dt / scene.mj_model.opt.timestep))
        self._home = scene.home_data()
        m = scene.mj_model
        self._capsule_size = jnp.asarray(m.geom_size[scene.capsule_geoms])
        self._box_size = jnp.asarray(m.geom_size[scene.hand_box_geoms])

    def _init_grasp(self, block_names: tuple[str, ...], half: float):
        m = self.mj_model
        self._grasp_bodies = jnp.asarray(self.scene.body_ids(block_names))
        import mujoco as _mj

        eq = [_mj.mj_name2id(m, _mj.mjtObj.mjOBJ_EQUALITY, f"grasp_{b}") for b in block_names]
        if min(eq) < 0:
            raise ValueError(f"scene lacks grasp welds for {block_names}")
        self._grasp_eq = jnp.asarray(eq)
        self._grasp_half = half

    def grasp_candidates(self, d: mjx.Data) -> jax.Array:
        """[n_blocks] bool: the block sits between the pads, aligned, and the pads reached it."""
        sc = self.scene
        tcp, rot = sc.tcp_pos(d), sc.tcp_rot(d)
        blocks = d.xpos[self._grasp_bodies]
        block_rot = d.xmat[self._grasp_bodies].reshape(-1, 3, 3)
        near = jnp.linalg.norm(tcp - (blocks + jnp.array([0.0, 0.0, GRASP_OFFSET])), axis=-1) < 0.015
        hand_yaw = jnp.arctan2(rot[1, 1], rot[0, 1])  # fingers' closing axis (TCP y) in world xy
        block_yaw = jnp.arctan2(block_rot[:, 1, 0], block_rot[:, 0, 0])
        rel = jnp.mod(hand_yaw - block_yaw + jnp.pi, 2 * jnp.pi) - jnp.pi
        aligned = (jnp.abs(rel) < 0.3) & (rot[2, 2] < -0.95) & (block_rot[:, 2, 2] > 0.95)
        closed_enough = self.finger_opening(d) < 2 * self._grasp_half + 0.004
        return near & aligned & closed_enough

    def _update_latch(self, d: mjx.Data, latched: jax.Array, grip: jax.Array) -> jax.Array:
        """Latched block index (-1: none) after this command: open releases, closing grasps."""
        candidates = self.grasp_candidates(d)
        first = jnp.argmax(candidates)
        grasp = (latched < 0) & (grip > 0) & jnp.any(candidates)
        latched = jnp.where(grasp, first, latched)
        return jnp.where(grip < 0, -1, latched).astype(jnp.int32)

    # ---- actuation ----
    def _joint_targets(self, d: mjx.Data, delta_pos: jax.Array, delta_rot: jax.Array) -> jax.Array:
        return self.scene.ik_joint_targets(d, delta_pos, delta_rot, self.control.ik_damping)

    def _physics(self, d: mjx.Data, arm_target: jax.Array, finger_target: jax.Array, latched=None):
        """Run the substeps; return (data, blown_up). A blown-up env keeps its old data."""
        if latched is not None:
            # Latched: the pads rest on the block's faces; the weld holds it.
            finger_target = jnp.where(latched >= 0, jnp.maximum(finger_target, self._grasp_half - 0.0005), finger_target)
            active = d.eq_active.at[self._grasp_eq].set(jnp.arange(self._grasp_eq.shape[0]) == latched)
            d = d.replace(eq_active=active)
        ctrl = jnp.concatenate([arm_target, jnp.stack([finger_target, finger_target])])
        new = d.replace(ctrl=ctrl)
        m = self.mjx_model
        new = jax.lax.fori_loop(0, self.physics_substeps, lambda _, x: mjx.step(m, x), new)
        new = mjx.com_pos(m, mjx.kinematics(m, new))
        finite = jnp.all(jnp.isfinite(new.qpos)) & jnp.all(jnp.isfinite(new.qvel))
        blown_up = ~finite | (jnp.max(jnp.abs(jnp.where(finite, new.qvel, 0.0))) > self.control.blow_up_speed)
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(blown_up, a, b), d, new)
        return new, blown_up

    def _first_state(self, d: mjx.Data, data: dict, flags: tuple[str, ...]) -> State:
        """The State at reset: ``flags`` (and ``truncated``) zero, the filter may act;
        the task's ``_finish`` fills in obs, h and the flags' values."""
        zero = jnp.zeros(())
        info = {"truncated": zero, "filter_may_act": jnp.ones(()), **{k: zero for k in flags}}
        state = State(data=data, obs=jnp.zeros(self.observation_size), h=zero, done=zero, info=info, metrics={})
        return self._finish(state, d, data)

    @staticmethod
    def _end_if_blown_up(state, blown_up: jax.Array):
        """A physics blow-up ends the episode (done) as a terminal end, never a time limit."""
        flag = blown_up.astype(jnp.float32)
        truncated = jnp.where(blown_up, 0.0, state.info["truncated"])
        return state.replace(done=jnp.maximum(state.done, flag), info=dict(state.info, blown_up=flag, truncated=truncated))

    def _apply_pose_action(self, d: mjx.Data, action: jax.Array, latched: jax.Array):
        """7-D action: translation, axis-angle rotation, gripper (-1 open ... +1 closed).

        Returns (data, blown_up, latched block index).
        """
        scale = jnp.asarray(self.control.max_translation)
        delta_pos = scale * action[:3]
        delta_rot = self.control.max_rotation * action[3:6]
        arm = self._joint_targets(d, delta_pos, delta_rot)
        fingers = FINGER_OPEN * (1.0 - action[6]) / 2.0
        latched = self._update_latch(d, latched, action[6])
        d, blown_up = self._physics(d, arm, fingers, latched)
        return d, blown_up, jnp.where(blown_up, -1, latched)

    def _apply_translation_action(self, d: mjx.Data, action: jax.Array, target_rot: jax.Array, fingers: float):
        """3-D action: translation only; orientation is servoed to ``target_rot``."""
        scale = jnp.asarray(self.control.max_translation)
        delta_rot = orientation_error(self.scene.tcp_rot(d), target_rot)
        arm = self._joint_targets(d, scale * action[:3], delta_rot)
        return self._physics(d, arm, jnp.asarray(fingers, jnp.float32))

    # ---- observation pieces ----
    def robot_state(self, d: mjx.Data) -> jax.Array:
        sc = self.scene
        return jnp.concatenate([
            d.qpos[sc.arm_qpos_adr], d.qvel[sc.arm_dof_adr], sc.tcp_pos(d),
            mat_to_quat(sc.tcp_rot(d)), d.qpos[sc.finger_qpos_adr],
        ])

    def finger_opening(self, d: mjx.Data) -> jax.Array:
        return jnp.sum(d.qpos[self.scene.finger_qpos_adr])

    def manipulator_shapes(self, d: mjx.Data) -> list[distances.Shape]:
        sc = self.scene
        caps = distances.from_geom("capsule", d.geom_xpos[sc.capsule_geoms], d.geom_xmat[sc.capsule_geoms], self._capsule_size)
        boxes = distances.from_geom("box", d.geom_xpos[sc.hand_box_geoms], d.geom_xmat[sc.hand_box_geoms], self._box_size)
        return [caps, boxes]


@dataclasses.dataclass(frozen=True)
class PickPlaceGains:
    hover: float = 0.10  # TCP height above the object before descending
    grasp_offset: float = GRASP_OFFSET  # TCP above the object's centre when closing
    align_tol: float = 0.008  # xy alignment before descending
    height_tol: float = 0.012
    place_tol: float = 0.012
    descend_speed: float = 0.5
    transport_height: float = 0.08  # above the place point's z: low and direct, like the paper's nominal


def pick_place_action(
    tcp: jax.Array,
    tcp_rot: jax.Array,
    held: jax.Array,
    obj_pos: jax.Array,
    obj_yaw: jax.Array,
    place_pos: jax.Array,
    half: float,
    scale: jax.Array,
    gains: PickPlaceGains = PickPlaceGains(),
) -> jax.Array:
    """A stateless scripted pick-and-place: stages chosen from privileged state with jnp.where.

    Stages: approach above the object, descend, close, lift and transport straight to above
    ``place_pos`` (the object's centre when placed), lower, release, retreat upwards.
    """
    g = gains
    up = jnp.array([0.0, 0.0, 1.0])
    placed = (jnp.linalg.norm(obj_pos[:2] - place_pos[:2]) < g.place_tol) & (
        jnp.abs(obj_pos[2] - place_pos[2]) < 0.01
    )
    grasp_point = obj_pos + g.grasp_offset * up
    aligned = jnp.linalg.norm(tcp[:2] - obj_pos[:2]) < g.align_tol
    at_height = tcp[2] - grasp_point[2] < g.height_tol
    above_place = jnp.linalg.norm(tcp[:2] - place_pos[:2]) < g.align_tol
    carry_z = place_pos[2] + g.grasp_offset + g.transport_height
    lifted = tcp[2] > carry_z - 0.02

    # Approach / descend / close (not holding).
    approach_target = jnp.where(aligned, grasp_point, jnp.concatenate([obj_pos[:2], grasp_point[2:] + g.hover]))
    approach_speed = jnp.where(aligned, g.descend_speed, 1.0)
    approach_grip = jnp.where(aligned & at_height, 1.0, -1.0)
    # Transport / lower / release (holding).
    carry_xy = jnp.where(lifted, place_pos[:2], tcp[:2])
    carry_target = jnp.where(above_place, place_pos + g.grasp_offset * up, jnp.concatenate([carry_xy, carry_z[None]]))
    release = above_place & (tcp[2] - (place_pos[2] + g.grasp_offset) < 0.008)
    carry_grip = jnp.where(release, -1.0, 1.0)
    carry_speed = jnp.where(above_place, g.descend_speed, 1.0)
    # Retreat once placed.
    retreat_target = place_pos + jnp.array([0.0, 0.0, g.hover + 0.05])

    target = jnp.where(placed & ~held, retreat_target, jnp.where(held, carry_target, approach_target))
    speed = jnp.where(placed & ~held, 0.5, jnp.where(held, carry_speed, approach_speed))
    grip = jnp.where(placed & ~held, -1.0, jnp.where(held, carry_grip, approach_grip))
    # Align the fingers with the block's yaw (the grasp latch needs it within 0.3 rad).
    rot = orientation_error(tcp_rot, rot_z(obj_yaw) @ jnp.asarray(DOWN))
    return jnp.concatenate([
        towards(tcp, target, scale, 1.0) * speed,  # direction kept, magnitude scaled
        jnp.clip(rot / 0.5, -1.0, 1.0),
        grip[None],
    ])


def quat_yaw(quat: jax.Array) -> jax.Array:
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class AvoidTask(PandaTask):
    """Shared pieces of the collision-avoidance tasks (Safe Grab, Safe Wipe): kinematic scene
    objects named by the constraint, constraint sampling, per-object signed distances and
    ``h = d_min(designated) - d_thresh``. Objects are bodies ``object_<i>`` (geom ``object_<i>_g``)."""

    def _init_objects(self, specs, constraint_sets) -> None:
        m = self.mj_model
        self.specs = tuple(specs)
        names = [f"object_{i}" for i in range(len(self.specs))]
        self._object_mocap = jnp.asarray(m.body_mocapid[self.scene.body_ids(names)])
        self._object_geoms = self.scene.geom_ids([f"{n}_g" for n in names])
        self._sets = jnp.asarray(constraint_sets, jnp.float32)
        if self._sets.shape[1:] != (len(self.specs),):
            raise ValueError(f"constraint_sets rows need {len(self.specs)} entries, got shape {tuple(self._sets.shape)}")

    @property
    def constraint_size(self) -> int:
        return len(self.specs)

    @property
    def vocabulary(self) -> tuple[str, ...]:
        return self.config.objects

    def constraint_text(self, code: np.ndarray) -> str:
        """"avoid the <object>[ and the <object>]" over the objects the code names (its slots'
        names: the training objects, or an OOD suite's unseen ones)."""
        names = constraints.named_words(code, tuple(self.vocabulary), f"code of {self.name}")
        return constraints.Constraint("avoid", names).text() if names else constraints.NO_CONSTRAINT_TEXT

    def reset(self, rng: jax.Array):
        rng, pick = jax.random.split(rng)
        code = self._sets[jax.random.randint(pick, (), 0, self._sets.shape[0])]
        return self.reset_with_constraint(rng, code)

    def object_poses(self, d: mjx.Data) -> jax.Array:
        """[n * 7]: position and quaternion of every scene object."""
        return jnp.concatenate([d.mocap_pos[self._object_mocap], d.mocap_quat[self._object_mocap]], 1).reshape(-1)

    def distances_to_objects(self, d: mjx.Data, shapes: list[distances.Shape]) -> jax.Array:
        """[n]: the smallest signed distance from any of ``shapes`` to each scene object."""
        out = jnp.zeros(len(self.specs))
        for kind in ("box", "cylinder", "capsule"):
            idx = [i for i, s in enumerate(self.specs) if s.kind == kind]
            if idx:
                g = self._object_geoms[idx]
                objects = distances.from_geom(kind, d.geom_xpos[g], d.geom_xmat[g], self.mjx_model.geom_size[g])
                out = out.at[jnp.asarray(idx)].set(distances.min_distance_to_each(shapes, objects))
        return out

    def margin(self, object_distances: jax.Array, code: jax.Array) -> jax.Array:
        """h = min over designated objects of the distance, minus d_thresh."""
        masked = jnp.where(code > 0.5, object_distances, distances.MASKED_DISTANCE)
        return jnp.min(masked) - self.config.d_thresh
