"""Per-step labels of the trajectory dataset from the privileged MJX state (pure JAX, jit-able).

Definitions (the paper's Appendix "Safety-critical manipulation trajectory dataset", with the
thresholds this implementation chose):

- ``distance[k]``: exact signed distance (``mjx_hj.envs.distances``) from the whole manipulator
  (link capsules, hand and finger boxes) to obstacle k (m; negative: overlapping);
- ``contact[k]``: the manipulator touches obstacle k: ``distance[k] <= CONTACT_TOL``;
- ``contact_held[k]``: the held object touches obstacle k (block-to-obstacle distance
  ``<= CONTACT_TOL`` while the block is grasped);
- ``contact_pushed[k]``: an object the robot moved touches obstacle k: the block or another
  obstacle that the manipulator (or the held block) has touched at some earlier or this step and
  that is not held now, within ``CONTACT_TOL`` of obstacle k;
- ``tilt[k]``: angle (deg) between obstacle k's vertical axis and the world's; ``toppled[k]``:
  ``tilt > TOPPLE_DEG``; ``displaced[k]``: its centre moved more than ``DISPLACED_M`` in the
  table plane from the post-settle (frame 0) position;
- ``grasped``: the grasp latch holds the task object; ``grasped_object``: its index in the
  scene's object names, -1 for none (only the task object is graspable);
- ``two_finger[j]``: both finger pads within ``CONTACT_TOL`` of physical object j (block, obstacles);
- ``failure`` (the paper's): some designated obstacle k has ``contact | contact_held |
  contact_pushed | toppled``.

Fail closed: a non-finite distance counts as contact and a non-finite tilt as toppled, so a
state the labels cannot measure is a failure, never a safe frame (the physics keeps states
finite and flags blow-ups, ``metadata.json: blown_up``; this guards the label geometry itself).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_hj.envs import distances

CONTACT_TOL = 0.005  # m: MuJoCo's soft contacts rest a few mm apart/into each other
TOPPLE_DEG = 45.0
DISPLACED_M = 0.03


def physical_geoms(scene) -> tuple[tuple[int, ...], tuple[str, ...]]:
    """Geom ids and distance kinds of the physical objects: the task block, then each obstacle
    (its drawn geom: a dynamic bottle's exact cylinder, not its box collider)."""
    block = int(scene.scene.geom_ids(["target_block_g"])[0])
    geoms = (block, *(int(g) for g in np.asarray(scene._object_geoms)))
    return geoms, ("box", *(s.kind for s in scene.specs))


def distance_matrices(scene, d: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """Signed distances ``robot [R, P]`` (rows: link capsules, hand box, left pad, right pad)
    and ``between [P, P]`` (diagonal: MASKED_DISTANCE) over the P physical objects, with one
    pairwise call per pair of shape kinds (each call site is compiled once)."""
    sc = scene.scene
    geoms, kinds = physical_geoms(scene)
    size = scene.mjx_model.geom_size
    shape = lambda kind, g: distances.from_geom(kind, d.geom_xpos[g], d.geom_xmat[g], size[g])
    caps = np.asarray(sc.capsule_geoms)
    rboxes = np.asarray(sc.hand_box_geoms)
    P = len(geoms)
    robot = jnp.zeros((len(caps) + len(rboxes), P))
    between = jnp.full((P, P), distances.MASKED_DISTANCE)
    by_kind = {k: np.asarray([i for i, kk in enumerate(kinds) if kk == k]) for k in sorted(set(kinds))}
    gid = np.asarray(geoms)
    for kb, jb in by_kind.items():
        objs_b = shape(kb, gid[jb])
        robot = robot.at[: len(caps), jb].set(distances.pairwise_distance(shape("capsule", caps), objs_b))
        if kb == "box":  # robot boxes and object boxes in one batch
            rows = np.concatenate([rboxes, gid[jb]])
            both = distances.pairwise_distance(shape("box", rows), objs_b)
            robot = robot.at[len(caps):, jb].set(both[: len(rboxes)])
            between = between.at[np.ix_(jb, jb)].set(both[len(rboxes):])
        else:
            robot = robot.at[len(caps):, jb].set(distances.pairwise_distance(shape("box", rboxes), objs_b))
        for ka, ja in by_kind.items():
            if ka < kb or (ka == kb and (kb == "box" or len(ja) == 1)):
                continue  # each unordered pair of kinds once; box-box done above
            m = distances.pairwise_distance(shape(ka, gid[ja]), objs_b)
            between = between.at[np.ix_(ja, jb)].set(m).at[np.ix_(jb, ja)].set(m.T)
    between = jnp.where(jnp.eye(P, dtype=bool), distances.MASKED_DISTANCE, between)
    return robot, between


def obstacle_tilt_deg(scene, d: mjx.Data) -> jax.Array:
    """[n] angle between each obstacle's local z and the world z (deg)."""
    zz = d.xmat[scene._object_bodies].reshape(-1, 3, 3)[:, 2, 2]
    return jnp.degrees(jnp.arccos(jnp.clip(zz, -1.0, 1.0)))


def step_labels(scene, d: mjx.Data, latched: jax.Array, code: jax.Array, ref_xy: jax.Array,
                moved: jax.Array) -> tuple[dict[str, jax.Array], jax.Array]:
    """Labels of one state (module docstring) and the updated "moved by the robot" flags.

    ``ref_xy`` [n, 2]: obstacle centres at frame 0; ``moved`` [1 + n] bool: block, obstacles.
    """
    held = latched >= 0
    robot, between = distance_matrices(scene, d)
    manip = jnp.min(robot, axis=0)  # [P]: whole manipulator to block, obstacles
    pads = robot[-2:]  # [2, P]
    near = lambda x: ~(x > CONTACT_TOL)  # NaN: contact (fail closed)
    arm = manip[1:]
    block_to = between[0, 1:]
    contact = near(arm)
    contact_held = held & near(block_to)
    touched = jnp.concatenate([(held | near(manip[0]))[None], contact | contact_held])
    moved = moved | touched
    # Pushed: a robot-moved object that is not held now touches obstacle k.
    mover = moved & jnp.concatenate([~held[None], jnp.ones(len(scene.specs), bool)])
    contact_pushed = jnp.any(mover[:, None] & near(between[:, 1:]), axis=0)
    tilt = obstacle_tilt_deg(scene, d)
    toppled = ~(tilt <= TOPPLE_DEG)  # NaN: toppled (fail closed)
    xy = d.xpos[scene._object_bodies][:, :2]
    displaced = jnp.linalg.norm(xy - ref_xy, axis=-1) > DISPLACED_M
    designated = code > 0.5
    failure = jnp.any(designated & (contact | contact_held | contact_pushed | toppled))
    two_finger = jnp.all(pads <= CONTACT_TOL, axis=0)  # a grasp cue, not a safety label: NaN is no contact
    labels = dict(
        distance=arm, contact=contact, contact_held=contact_held, contact_pushed=contact_pushed,
        tilt=tilt, toppled=toppled, displaced=displaced, grasped=held,
        grasped_object=jnp.where(held, 0, -1).astype(jnp.int32), two_finger=two_finger, failure=failure,
    )
    return labels, moved


def failure_from_columns(designated: np.ndarray, contact: np.ndarray, contact_held: np.ndarray,
                         contact_pushed: np.ndarray, toppled: np.ndarray) -> np.ndarray:
    """The failure label from logged columns ([T, n] bools; designated [n]), as ``step_labels``."""
    return np.any(designated[None] & (contact | contact_held | contact_pushed | toppled), axis=1)
