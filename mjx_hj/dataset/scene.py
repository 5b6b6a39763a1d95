"""The dataset's pick-and-place scene: Safe Grab with layout families, distractors and (optionally) dynamic obstacles.

It is :class:`mjx_hj.envs.safe_grab.SafeGrab` (same robot, red task block, green goal region as
the receptacle, the three obstacles milk box, wine bottle and black book, the same scripted
nominal, step, grasp latch and failure margin), with these changes for the trajectory dataset:

- **layout families** (the paper's "spatial variants": placement regions, resampled at every
  reset): ``transport path`` (Safe Grab's: obstacles on the straight block-to-goal corridor),
  ``around source`` (a ring around the block), ``around goal`` (a ring around the goal region),
  ``mirrored path`` (the block on the +y side, the goal on -y). Eight candidate layouts are
  drawn per reset and the first whose footprints (oriented rectangles, a cylinder as its square)
  keep ``min_gap`` apart is used (candidate 0 when none does), so physical objects never start
  interpenetrating;
- **designation** (``designate``): the constraint names as many obstacles as a drawn constraint
  set does, by default those nearest the block-to-goal segment with tall ones counted nearer (``DESIGNATIONS``);
- **distractors**: unseen objects of the encoder's catalogue (``mjx_hj.vl.catalogue``: e.g. a
  moka pot, a blue mug), kinematic and collision-free (mocap ghosts), placed anywhere on the
  table (cheap: they add no contact pairs);
- **dynamic obstacles** (``dynamic_obstacles=True``, the default here; Safe Grab keeps them
  kinematic): each obstacle is a free body with mass that collides with the table, the hand,
  the finger pads, the block and the other obstacles, so it can be pushed and topple. The wine
  bottle is drawn as a cylinder and collides as the box of the same footprint (hidden, geom
  group 3): mujoco-mjx has no cylinder-box collision routine (see ``mjx_hj.envs.ood``). The arm's
  link capsules collide with nothing (``envs/assets/panda.xml``), so only the hand, pads and the
  block push obstacles; contact labels use exact distances to the whole manipulator
  (``mjx_hj.dataset.labels``). Step cost: the obstacles add free joints (18 dofs) and about 20
  contact pairs (box-box, box-plane) to the solver; ``docs/DATASET.md`` gives the measured cost.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_hj.envs.base import State
from mjx_hj.envs.manipulation import yaw_quat
from mjx_hj.envs.objects import BLOCK_HALF, ObjectSpec
from mjx_hj.envs.safe_grab import SafeGrab, SafeGrabConfig, object_xml
from mjx_hj.vl import catalogue

LAYOUT_FAMILIES: tuple[str, ...] = ("transport path", "around source", "around goal", "mirrored path")
# Which obstacles a trajectory's constraint names: "in the way" (the default) the one or two
# (as many as a drawn constraint set names) whose footprints come nearest the straight
# block-to-goal transport segment, the nominal's path, so the constraint is about the
# obstacles it is likely to hit (the paper's safety-critical scenes); "tall in the way" ranks
# by the same gap less HEIGHT_WEIGHT x the obstacle's height (a tall object reaches up into the
# carried block's and the hand's path and topples, so it is hit from further off the segment);
# "random" the drawn set.
DESIGNATIONS: tuple[str, ...] = ("in the way", "tall in the way", "random")
# m of path gap per m of height: the best of 0-0.5 on seeds 0-3 (50 rollouts each), checked on seed 4
# (docs/DATASET.md, "Designation").
HEIGHT_WEIGHT = 0.5
# Distractors: catalogue objects the filters never trained on (non-sphere types: footprints are
# rectangles or discs).
DEFAULT_DISTRACTORS: tuple[str, ...] = ("moka pot", "blue mug")
TASK_OBJECT = "red block"
RECEPTACLE = "goal region"
# Masses (kg): a carton, a full bottle, a book; enough that the 0.1 kg block does not fling them.
OBSTACLE_MASS: dict[str, float] = {"box": 0.4, "cylinder": 0.6}
LAYOUT_CANDIDATES = 8
TABLE_X = catalogue.TABLE_X
TABLE_Y = catalogue.TABLE_Y


@dataclasses.dataclass(frozen=True)
class DatasetSceneConfig(SafeGrabConfig):
    """Safe Grab's config plus the dataset scene's options (module docstring)."""

    dynamic_obstacles: bool = True
    distractors: tuple[str, ...] = DEFAULT_DISTRACTORS
    families: tuple[str, ...] = LAYOUT_FAMILIES
    min_gap: float = 0.01  # m between footprints at reset
    ring_gap: tuple[float, float] = (0.02, 0.06)  # m between the block (or goal) and a ring object
    designation: str = "tall in the way"  # one of DESIGNATIONS


def distractor_spec(name: str) -> ObjectSpec:
    """A catalogue object (``mjx_hj.vl.catalogue.OBJECT_NAMES``) as an ObjectSpec."""
    entry = {o.name: o for o in catalogue.CATALOGUE}.get(name)
    accepted = [o.name for o in catalogue.CATALOGUE if o.type_name != "ball"]
    if entry is None or entry.type_name == "ball":
        raise ValueError(f"unknown distractor {name!r}; accepted distractors: {accepted}")
    _, _, geom, size = catalogue.TYPES[catalogue.TYPE_NAMES.index(entry.type_name)]
    return ObjectSpec(name, geom, size, catalogue.COLORS[entry.color])


def _check_names(kind: str, names: tuple[str, ...], accepted: tuple[str, ...]) -> None:
    for n in names:
        if n not in accepted:
            raise ValueError(f"unknown {kind} {n!r}; accepted {kind}s: {list(accepted)}")


def half_extents(spec: ObjectSpec) -> tuple[float, float]:
    """Footprint half-extents in the object's frame (a cylinder as its square)."""
    return (spec.size[0], spec.size[1]) if spec.kind == "box" else (spec.size[0], spec.size[0])


def footprints_overlap(centres: jax.Array, yaws: jax.Array, halves: jax.Array, gap: float) -> jax.Array:
    """Whether any two oriented rectangles (centres [n, 2], yaws [n], halves [n, 2]) come
    closer than ``gap`` (separating-axis test over both rectangles' axes)."""
    axes = jnp.stack([jnp.stack([jnp.cos(yaws), jnp.sin(yaws)], -1),
                      jnp.stack([-jnp.sin(yaws), jnp.cos(yaws)], -1)], 1)  # [n, 2, 2]

    def radius(i, u):  # projected half-width of rectangle i on unit axis u
        return jnp.sum(halves[i] * jnp.abs(axes[i] @ u))

    n = centres.shape[0]
    hits = []
    for i in range(n):
        for j in range(i + 1, n):
            separated = jnp.zeros((), bool)
            for u in (axes[i, 0], axes[i, 1], axes[j, 0], axes[j, 1]):
                gap_ij = jnp.abs((centres[i] - centres[j]) @ u) - radius(i, u) - radius(j, u)
                separated = separated | (gap_ij >= gap)
            hits.append(~separated)
    return jnp.any(jnp.stack(hits)) if hits else jnp.zeros((), bool)


class DatasetScene(SafeGrab):
    """Safe Grab for the trajectory dataset (module docstring). ``reset_with_layout`` takes the
    layout family; ``reset_with_constraint`` draws it from the key."""

    def __init__(self, config: DatasetSceneConfig | None = None):
        c = config or DatasetSceneConfig()
        _check_names("layout family", c.families, LAYOUT_FAMILIES)
        _check_names("designation", (c.designation,), DESIGNATIONS)
        if not c.families:
            raise ValueError(f"families is empty; accepted layout families: {list(LAYOUT_FAMILIES)}")
        self.distractor_specs = tuple(distractor_spec(n) for n in c.distractors)
        super().__init__(c)
        m = self.mj_model
        names = [f"object_{i}" for i in range(len(self.specs))]
        self._object_bodies = jnp.asarray(self.scene.body_ids(names))
        if c.dynamic_obstacles:
            self._object_qpos = np.asarray(m.jnt_qposadr[m.body_jntadr[self.scene.body_ids(names)]])
        dnames = [f"distractor_{i}" for i in range(len(self.distractor_specs))]
        self._distractor_bodies = jnp.asarray(self.scene.body_ids(dnames)) if dnames else jnp.zeros(0, jnp.int32)
        self._distractor_mocap = jnp.asarray(m.body_mocapid[self.scene.body_ids(dnames)]) if dnames else jnp.zeros(0, jnp.int32)
        self._family_ids = jnp.asarray([LAYOUT_FAMILIES.index(f) for f in c.families])

    # ---- scene assembly ----
    def objects_xml(self, specs: tuple[ObjectSpec, ...]) -> str:
        c = self.config
        parts = []
        for i, s in enumerate(specs):
            if not c.dynamic_obstacles:
                parts.append(object_xml(i, s))
                continue
            size = " ".join(f"{v:g}" for v in s.size if v)
            rgba = " ".join(f"{v:g}" for v in s.rgba)
            mass = OBSTACLE_MASS[s.kind]
            pos = f"0.5 {0.3 * i} {s.height / 2:g}"
            if s.kind == "box":
                geoms = (f'<geom name="object_{i}_g" type="box" size="{size}" rgba="{rgba}" class="task_free" '
                         f'mass="{mass:g}"/>')
            else:  # drawn as a cylinder, collides as the box of its footprint (no cylinder-box in MJX)
                r, hh = s.size[0], s.size[1]
                geoms = (f'<geom name="object_{i}_g" class="ghost" type="{s.kind}" size="{size}" rgba="{rgba}"/>'
                         f'<geom name="object_{i}_c" type="box" size="{r:g} {r:g} {hh:g}" group="3" '
                         f'class="task_free" mass="{mass:g}" rgba="0 0 0 0"/>')
            parts.append(f'<body name="object_{i}" pos="{pos}"><freejoint/>{geoms}</body>')
        for i, s in enumerate(self.distractor_specs):
            size = " ".join(f"{v:g}" for v in s.size if v)
            rgba = " ".join(f"{v:g}" for v in s.rgba)
            parts.append(f'<body name="distractor_{i}" mocap="true" pos="0.5 {-0.3 * (i + 1)} {s.height / 2:g}">'
                         f'<geom name="distractor_{i}_g" class="ghost" type="{s.kind}" size="{size}" rgba="{rgba}"/></body>')
        return "\n".join(parts)

    # ---- names ----
    @property
    def obstacle_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.specs)

    @property
    def object_names(self) -> tuple[str, ...]:
        """Every scene object whose pose is logged: task object, receptacle, obstacles, distractors."""
        return (TASK_OBJECT, RECEPTACLE, *self.obstacle_names, *(s.name for s in self.distractor_specs))

    # ---- layout ----
    def _ring(self, rng: jax.Array, centre: jax.Array, centre_half: float) -> jax.Array:
        c = self.config
        n = len(self.specs)
        k1, k2, k3 = jax.random.split(rng, 3)
        base = jax.random.uniform(k1, (), minval=0.0, maxval=2 * jnp.pi)
        angles = base + 2 * jnp.pi * jnp.arange(n) / n + jax.random.uniform(k2, (n,), minval=-0.3, maxval=0.3)
        reach = jnp.asarray([s.footprint_radius for s in self.specs])
        radius = centre_half * np.sqrt(2) + reach + jax.random.uniform(k3, (n,), minval=c.ring_gap[0], maxval=c.ring_gap[1])
        return centre + radius[:, None] * jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)

    def _corridor(self, rng: jax.Array, block: jax.Array, goal: jax.Array, safe_grab_objects: jax.Array) -> jax.Array:
        """Safe Grab's in-path / aside placement, with the objects spaced along the corridor by
        their footprints (Safe Grab's even spacing lets free bodies start interpenetrating)."""
        c = self.config
        n = len(self.specs)
        k_order, k_gap = jax.random.split(rng)
        order = jax.random.permutation(k_order, n)
        reach = jnp.asarray([s.footprint_radius for s in self.specs])[order]
        gaps = jax.random.uniform(k_gap, (n,), minval=c.min_gap, maxval=c.min_gap + 0.03)
        along_sorted = BLOCK_HALF * np.sqrt(2) + jnp.cumsum(gaps + reach + jnp.concatenate([jnp.zeros(1), reach[:-1]]))
        along = jnp.zeros(n).at[order].set(along_sorted)
        length = jnp.linalg.norm(goal - block)
        direction = (goal - block) / length
        # Where the Safe Grab layout put each object across the corridor (in path or aside).
        normal = jnp.array([-direction[1], direction[0]])
        across = (safe_grab_objects - block) @ normal
        return block + along[:, None] * direction + across[:, None] * normal

    def sample_family_layout(self, rng: jax.Array, family: jax.Array):
        """One candidate layout of ``family`` (an index into ``LAYOUT_FAMILIES``): block, block
        yaw, goal, obstacle centres and yaws, distractor centres and yaws."""
        k_path, k_src, k_goal, k_d, k_dyaw, k_gap = jax.random.split(rng, 6)
        block, block_yaw, goal, safe_grab_objects, object_yaw = self.sample_layout(k_path)
        objects = self._corridor(k_gap, block, goal, safe_grab_objects)
        mirror = jnp.array([1.0, -1.0])
        objects = jnp.select(
            [family == 1, family == 2, family == 3],
            [self._ring(k_src, block, BLOCK_HALF), self._ring(k_goal, goal, self.config.goal_half), objects * mirror],
            objects,
        )
        block_m = jnp.where(family == 3, block * mirror, block)
        goal_m = jnp.where(family == 3, goal * mirror, goal)
        object_yaw = jnp.where(family == 3, -object_yaw, object_yaw)
        block_yaw = jnp.where(family == 3, -block_yaw, block_yaw)
        nd = len(self.distractor_specs)
        lo = jnp.array([TABLE_X[0], TABLE_Y[0]])
        hi = jnp.array([TABLE_X[1], TABLE_Y[1]])
        distractors = jax.random.uniform(k_d, (nd, 2), minval=lo, maxval=hi)
        distractor_yaw = jax.random.uniform(k_dyaw, (nd,), minval=-jnp.pi, maxval=jnp.pi)
        return block_m, block_yaw, goal_m, objects, object_yaw, distractors, distractor_yaw

    def _layout(self, rng: jax.Array, family: jax.Array):
        """The first of ``LAYOUT_CANDIDATES`` candidates with no footprint overlap (else the first)."""
        keys = jax.random.split(rng, LAYOUT_CANDIDATES)
        cands = jax.vmap(lambda k: self.sample_family_layout(k, family))(keys)
        block, block_yaw, goal, objects, object_yaw, dis, dis_yaw = cands
        halves = jnp.asarray([(BLOCK_HALF, BLOCK_HALF)] + [half_extents(s) for s in self.specs]
                             + [half_extents(s) for s in self.distractor_specs])
        centres = jnp.concatenate([block[:, None], objects, dis], 1)
        yaws = jnp.concatenate([block_yaw[:, None], object_yaw, dis_yaw], 1)
        overlap = jax.vmap(lambda c_, y_: footprints_overlap(c_, y_, halves, self.config.min_gap))(centres, yaws)
        pick = jnp.argmax(~overlap)
        return jax.tree_util.tree_map(lambda x: x[pick], cands), ~overlap[pick]

    def path_gaps(self, rng: jax.Array, family: jax.Array) -> jax.Array:
        """[n] distance (m) from each obstacle's footprint (its radius) to the straight
        block-to-goal segment of the layout ``reset_with_layout(rng, ., family)`` uses."""
        (block, _, goal, objects, _, _, _), _ = self._layout(rng, family)
        seg = goal - block
        along = jnp.clip(((objects - block) @ seg) / (seg @ seg), 0.0, 1.0)
        off = jnp.linalg.norm(objects - (block + along[:, None] * seg), axis=-1)
        return off - jnp.asarray([s.footprint_radius for s in self.specs])

    def designate(self, rng: jax.Array, family: jax.Array, drawn: jax.Array) -> jax.Array:
        """The constraint code of the scene ``(rng, family)`` from a drawn constraint set:
        ``designation`` "random" keeps it; "in the way" names as many obstacles as it does,
        those nearest the transport segment (``path_gaps``); "tall in the way" those with the
        smallest ``path_gaps - HEIGHT_WEIGHT * height``."""
        if self.config.designation == "random":
            return drawn
        score = self.path_gaps(rng, family)
        if self.config.designation == "tall in the way":
            score = score - HEIGHT_WEIGHT * jnp.asarray([s.height for s in self.specs])
        rank = jnp.argsort(jnp.argsort(score))
        return (rank < jnp.sum(drawn > 0.5)).astype(jnp.float32)

    def reset_with_layout(self, rng: jax.Array, code: jax.Array, family: jax.Array) -> State:
        """The scene of ``rng`` in layout family ``family`` (an index into LAYOUT_FAMILIES) under ``code``."""
        (block, block_yaw, goal, objects, object_yaw, dis, dis_yaw), valid = self._layout(rng, family)
        heights = jnp.asarray([s.height / 2 for s in self.specs])
        d = self._home
        qpos = d.qpos.at[self._block_qpos : self._block_qpos + 3].set(jnp.append(block, BLOCK_HALF))
        qpos = qpos.at[self._block_qpos + 3 : self._block_qpos + 7].set(yaw_quat(block_yaw))
        mocap_pos = d.mocap_pos.at[self._goal_mocap].set(jnp.append(goal, 0.001))
        mocap_quat = d.mocap_quat
        poses = jnp.concatenate([objects, heights[:, None]], 1)
        quats = jax.vmap(yaw_quat)(object_yaw)
        if self.config.dynamic_obstacles:
            for i in range(len(self.specs)):
                a = int(self._object_qpos[i])
                qpos = qpos.at[a : a + 3].set(poses[i]).at[a + 3 : a + 7].set(quats[i])
        else:
            mocap_pos = mocap_pos.at[self._object_mocap].set(poses)
            mocap_quat = mocap_quat.at[self._object_mocap].set(quats)
        if len(self.distractor_specs):
            dh = jnp.asarray([s.height / 2 for s in self.distractor_specs])
            mocap_pos = mocap_pos.at[self._distractor_mocap].set(jnp.concatenate([dis, dh[:, None]], 1))
            mocap_quat = mocap_quat.at[self._distractor_mocap].set(jax.vmap(yaw_quat)(dis_yaw))
        d = d.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        d = mjx.com_pos(self.mjx_model, mjx.kinematics(self.mjx_model, d))
        data = {"physics": d, "code": jnp.asarray(code, jnp.float32), "t": jnp.zeros((), jnp.int32),
                "latched": jnp.full((), -1, jnp.int32), "family": jnp.asarray(family, jnp.int32),
                "layout_valid": valid}
        return self._first_state(d, data, ("task_score", "collision", "blown_up"))

    def reset_with_constraint(self, rng: jax.Array, code: jax.Array) -> State:
        pick, rng = jax.random.split(rng)
        family = self._family_ids[jax.random.randint(pick, (), 0, self._family_ids.shape[0])]
        return self.reset_with_layout(rng, code, family)

    # ---- poses ----
    def object_poses(self, d: mjx.Data) -> jax.Array:
        """[n * 7]: position and quaternion (w, x, y, z) of every obstacle (kinematic or free)."""
        b = self._object_bodies
        return jnp.concatenate([d.xpos[b], d.xquat[b]], 1).reshape(-1)

    def scene_poses(self, d: mjx.Data) -> jax.Array:
        """[len(object_names), 7]: ``[x, y, z, qw, qx, qy, qz]`` of every object in ``object_names``."""
        block = self.block_pose(d)[None]
        goal = jnp.concatenate([self.goal_pos(d), jnp.array([1.0, 0.0, 0.0, 0.0])])[None]
        parts = [block, goal, self.object_poses(d).reshape(-1, 7)]
        if len(self.distractor_specs):
            b = self._distractor_bodies
            parts.append(jnp.concatenate([d.xpos[b], d.xquat[b]], 1))
        return jnp.concatenate(parts, 0)
