"""The Panda robot: scene assembly, cached MuJoCo ids, and vectorised differential IK.

End-effector commands become joint targets by damped least squares on the MJX Jacobian of the
tool-centre-point (TCP) site, with a null-space pull towards the home posture so the redundant
seventh degree of freedom does not drift. Joint targets feed position servos.
"""

from __future__ import annotations

import dataclasses
import re
from importlib import resources

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_hj.envs import mjx_solver_fix

mjx_solver_fix.apply()  # before any scene is traced: MJX's elliptic line search can go NaN

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
# mujoco_menagerie's home keyframe: gripper pointing down, in front of the base.
HOME_QPOS = np.array([0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853], np.float32)
FINGER_OPEN = 0.04  # per finger: 8 cm between pads
TCP_DEPTH = 0.0934  # tool-centre point below the hand frame (between the pads)
GRASP_OFFSET = 0.005  # the TCP sits this far above a grasped block's centre
GRASP_DEPTH = TCP_DEPTH + GRASP_OFFSET  # grasped block centre in the hand frame
LINK_CAPSULES = (
    "link0_c", "link1_c", "link2_c", "link3_c", "link3_elbow_c", "link4_c",
    "link5_c", "link5_wrist_c", "link6_c", "link7_c",
)
HAND_BOXES = ("hand_c", "left_pad", "right_pad")
WRIST_ACTUATED = {"joint5", "joint6", "joint7"}


def _panda_parts() -> tuple[str, str]:
    text = resources.files("mjx_hj.envs").joinpath("assets/panda.xml").read_text()
    default = re.search(r"<default>(.*)</default>\s*<worldbody>", text, re.S).group(1)
    body = re.search(r"<worldbody>(.*)</worldbody>", text, re.S).group(1)
    return default, body


@dataclasses.dataclass(frozen=True)
class SceneOptions:
    timestep: float = 0.01  # 5 physics substeps per 20 Hz control step
    solver_iterations: int = 4
    ls_iterations: int = 6


def scene_xml(
    worldbody: str,
    *,
    options: SceneOptions = SceneOptions(),
    hand_attachments: str = "",
    fingers_actuated: bool = True,
    graspable: tuple[str, ...] = (),
) -> str:
    """A full task scene: table, lights, cameras, the Panda, and the task's bodies."""
    default, panda = _panda_parts()
    panda = panda.replace("<!--HAND_ATTACHMENTS-->", hand_attachments)
    arm_act = "\n".join(
        f'    <position name="act_{j}" joint="{j}" class="{"wrist_act" if j in WRIST_ACTUATED else "panda"}"'
        + (' ctrlrange="-1.7628 1.7628"' if j == "joint2" else "")
        + (' ctrlrange="-3.0718 -0.0698"' if j == "joint4" else "")
        + (' ctrlrange="-0.0175 3.7525"' if j == "joint6" else "")
        + "/>"
        for j in ARM_JOINTS
    )
    finger_act = (
        "\n".join(
            f'    <position name="act_{j}" joint="{j}" kp="300" kv="10" ctrlrange="0 0.04" forcerange="-40 40"/>'
            for j in FINGER_JOINTS
        )
        if fingers_actuated
        else ""
    )
    # A grasp latch per graspable body (see manipulation.py): a weld to the hand at the canonical
    # grasp pose, switched on per environment, and no finger-pad contact with that body.
    equality = "\n".join(
        f'    <weld name="grasp_{b}" body1="hand" body2="{b}" relpose="0 0 {GRASP_DEPTH:g} 0 0.7071068 0.7071068 0" '
        'active="false" solref="0.02 1"/>'
        for b in graspable
    )
    exclude = "\n".join(
        f'    <exclude body1="{f}" body2="{b}"/>' for b in graspable for f in ("left_finger", "right_finger")
    )
    return f"""<mujoco model="mjx_hj_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{options.timestep}" integrator="implicitfast" cone="elliptic" impratio="10"
          iterations="{options.solver_iterations}" ls_iterations="{options.ls_iterations}">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="0"/></visual>
  <default>{default}
    <default class="task_free"><geom condim="4" friction="1.2 0.02 0.002"/></default>
    <default class="ghost"><geom contype="0" conaffinity="0" mass="0"/></default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.45 0.35" rgb2="0.5 0.4 0.3" width="64" height="64"/>
    <material name="table" texture="grid" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
    <light pos="1 1 1.5" dir="-1 -1 -1" diffuse="0.3 0.3 0.3"/>
    <geom name="table" type="plane" size="0.8 0.8 0.01" material="table" contype="1" conaffinity="1"/>
    <!-- agentview keeps the whole arm in frame over every task workspace (envs/views.py) -->
    <camera name="agentview" pos="1.0 0 1.2" xyaxes="0 1 0 -0.5615 0 0.8275" fovy="50"/>
    <camera name="frontview" pos="1.6 0 0.75" xyaxes="0 1 0 -0.2169 0 0.9762" fovy="45"/>
    <camera name="birdview" pos="-0.2 0 2.3" xyaxes="0 -1 0 1 0 0" fovy="45"/>
    <camera name="sideview" pos="-0.1 1.7 0.9" xyaxes="-1 0 0 0 -0.3078 0.9514" fovy="50"/>
    <camera name="galleryview" pos="1.1 1.1 1.1" xyaxes="-0.6459 0.7634 0 -0.3246 -0.2747 0.9051" fovy="45"/>
{panda}
{worldbody}
  </worldbody>
  <equality>
{equality}
  </equality>
  <contact>
{exclude}
  </contact>
  <actuator>
{arm_act}
{finger_act}
  </actuator>
</mujoco>"""


def _ids(model: mujoco.MjModel, kind: mujoco.mjtObj, names) -> np.ndarray:
    out = []
    for n in names:
        i = mujoco.mj_name2id(model, kind, n)
        if i < 0:
            raise ValueError(f"model has no {kind.name} named {n!r}")
        out.append(i)
    return np.asarray(out, np.int32)


class PandaScene:
    """A compiled scene with the ids every task needs, cached once (playground style)."""

    def __init__(self, xml: str):
        self.xml = xml
        self.mj_model = mujoco.MjModel.from_xml_string(xml)
        self.mjx_model = mjx.put_model(self.mj_model)
        m = self.mj_model
        self.arm_qpos_adr = m.jnt_qposadr[_ids(m, mujoco.mjtObj.mjOBJ_JOINT, ARM_JOINTS)]
        self.arm_dof_adr = m.jnt_dofadr[_ids(m, mujoco.mjtObj.mjOBJ_JOINT, ARM_JOINTS)]
        self.finger_qpos_adr = m.jnt_qposadr[_ids(m, mujoco.mjtObj.mjOBJ_JOINT, FINGER_JOINTS)]
        self.finger_dof_adr = m.jnt_dofadr[_ids(m, mujoco.mjtObj.mjOBJ_JOINT, FINGER_JOINTS)]
        self.tcp_site = int(_ids(m, mujoco.mjtObj.mjOBJ_SITE, ["tcp"])[0])
        self.hand_body = int(_ids(m, mujoco.mjtObj.mjOBJ_BODY, ["hand"])[0])
        self.capsule_geoms = _ids(m, mujoco.mjtObj.mjOBJ_GEOM, LINK_CAPSULES)
        self.hand_box_geoms = _ids(m, mujoco.mjtObj.mjOBJ_GEOM, HAND_BOXES)
        self.arm_ranges = m.jnt_range[_ids(m, mujoco.mjtObj.mjOBJ_JOINT, ARM_JOINTS)].astype(np.float32)
        self.n_arm_act = len(ARM_JOINTS)
        self.fingers_actuated = m.nu > self.n_arm_act

    def geom_ids(self, names) -> np.ndarray:
        return _ids(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, names)

    def body_ids(self, names) -> np.ndarray:
        return _ids(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, names)

    def home_data(self) -> mjx.Data:
        """An mjx.Data at the home posture, every leaf strongly typed (one compile)."""
        d = mujoco.MjData(self.mj_model)
        d.qpos[self.arm_qpos_adr] = HOME_QPOS
        d.qpos[self.finger_qpos_adr] = FINGER_OPEN
        d.ctrl[: self.n_arm_act] = HOME_QPOS
        if self.fingers_actuated:
            d.ctrl[self.n_arm_act :] = FINGER_OPEN
        mujoco.mj_forward(self.mj_model, d)
        data = mjx.put_data(self.mj_model, d)
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x) if hasattr(x, "dtype") else x, data)

    # ---- kinematics helpers (pure, jit-able) ----
    def tcp_pos(self, d: mjx.Data) -> jax.Array:
        return d.site_xpos[self.tcp_site]

    def tcp_rot(self, d: mjx.Data) -> jax.Array:
        return d.site_xmat[self.tcp_site].reshape(3, 3)

    def ik_joint_targets(
        self, d: mjx.Data, delta_pos: jax.Array, delta_rot: jax.Array, damping: float = 0.05
    ) -> jax.Array:
        """Damped least squares: dq = J^T (J J^T + lambda^2 I)^-1 [dx; dw] + null-space pull.

        ``delta_pos`` [3] (m) and ``delta_rot`` [3] (axis-angle, rad) are world-frame.
        """
        jacp, jacr = mjx.jac(self.mjx_model, d, self.tcp_pos(d), self.hand_body)
        jac = jnp.concatenate([jacp, jacr], axis=1).T[:, self.arm_dof_adr]  # [6, 7]
        err = jnp.concatenate([delta_pos, delta_rot])
        jjt = jac @ jac.T + (damping**2) * jnp.eye(6)
        dq = jac.T @ jnp.linalg.solve(jjt, err)
        q = d.qpos[self.arm_qpos_adr]
        pinv = jac.T @ jnp.linalg.solve(jjt, jnp.eye(6))
        null = jnp.eye(7) - pinv @ jac
        dq = dq + null @ (0.1 * (jnp.asarray(HOME_QPOS) - q))
        lo, hi = self.arm_ranges[:, 0], self.arm_ranges[:, 1]
        return jnp.clip(q + dq, lo + 0.01, hi - 0.01)
