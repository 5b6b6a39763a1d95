"""The pretraining catalogue and its rendered scenes (for the default encoder only).

The catalogue is *wider* than what the filters train on (``mjx_hj.envs.objects``): every task
object (milk box, wine bottle, black book, cubes of the task colours), the OOD ones (moka pot,
yellow book, white box, purple / yellow / orange / pink / cyan cubes and cylinders), and more
types, colours and shapes (balls, mugs, bottles, plates, books of any colour), so that objects
the filters never saw are still inside the encoder's pretraining distribution (pi0.5's argument
for broad VLM pretraining). The tasks' scenes and objects are not changed.

A scene is the Panda table scene (``mjx_hj.envs.robot.scene_xml``) with K catalogue objects at
random table poses and a random arm posture, drawn from the filters' views
(``mjx_hj.envs.render.FILTER_VIEWS``). One MuJoCo model serves every scene: a pool of mocap
(kinematic, collision-free) bodies, ``SLOTS`` per object type, parked under the table when
unused; a scene's colours are written to ``geom_rgba`` before it is drawn. So no model is
compiled per scene (measured speed in docs/ENCODER_CARD.md).
"""

from __future__ import annotations

import dataclasses
import itertools

import mujoco
import numpy as np

from mjx_hj import validation
from mjx_hj.envs import objects as task_objects
from mjx_hj.envs import render, robot

# Object types: (type name, geometric shape, MuJoCo geom type, size). Sizes follow MuJoCo's
# convention (box: half-sizes; cylinder: radius, half-height; sphere: radius).
TYPES: tuple[tuple[str, str, str, tuple[float, float, float]], ...] = (
    ("cube", "cube", "box", (task_objects.BLOCK_HALF,) * 3),
    ("cylinder", "cylinder", "cylinder", (task_objects.BLOCK_HALF, task_objects.BLOCK_HALF, 0)),
    ("ball", "sphere", "sphere", (0.03, 0, 0)),
    ("book", "flat box", "box", (0.07, 0.095, 0.02)),
    ("box", "cube", "box", (0.05, 0.05, 0.05)),
    ("milk box", "tall box", "box", (0.035, 0.035, 0.09)),
    ("bottle", "tall cylinder", "cylinder", (0.035, 0.13, 0)),
    ("pot", "cylinder", "cylinder", (0.05, 0.08, 0)),
    ("mug", "cylinder", "cylinder", (0.04, 0.045, 0)),
    ("plate", "disc", "cylinder", (0.08, 0.008, 0)),
)
TYPE_NAMES = tuple(t[0] for t in TYPES)
SHAPES = tuple(sorted({t[1] for t in TYPES}))

COLORS: dict[str, tuple[float, float, float, float]] = {
    **task_objects.COLORS,
    "black": (0.08, 0.08, 0.08, 1),
    "gray": (0.6, 0.6, 0.62, 1),
    "brown": (0.45, 0.28, 0.12, 1),
    "wine red": (0.35, 0.05, 0.1, 1),
}
COLOR_NAMES = tuple(COLORS)

# The task objects under their language names: (name, type, colour), colours as in envs/objects.
NAMED: tuple[tuple[str, str, str], ...] = (
    ("milk box", "milk box", "white"),
    ("wine bottle", "bottle", "wine red"),
    ("black book", "book", "black"),
    ("moka pot", "pot", "gray"),
    ("yellow book", "book", "yellow"),
    ("white box", "box", "white"),
)
SLOTS = 2  # bodies per type: a scene holds at most two objects of one type
MAX_OBJECTS = 3
PARK_Z = -1.0  # unused bodies wait under the table, out of every view
TABLE_X = (-0.22, 0.22)  # where objects stand: the tasks' workspace (envs/safe_grab.py)
TABLE_Y = (-0.33, 0.33)
MIN_GAP = 0.02  # m between objects' footprints


@dataclasses.dataclass(frozen=True)
class CatalogueObject:
    """One catalogue entry: its language name, object type, colour and shape."""

    name: str
    type_name: str
    color: str

    @property
    def shape(self) -> str:
        return TYPES[TYPE_NAMES.index(self.type_name)][1]


def catalogue() -> tuple[CatalogueObject, ...]:
    """Every (colour, type) pair (named "<colour> <type>"), with the task objects under their
    own names ("milk box", "moka pot", ...) in place of their generic pairs."""
    named = {(t, c): n for n, t, c in NAMED}
    return tuple(
        CatalogueObject(named.get((t, c), f"{c} {t}"), t, c) for t, c in itertools.product(TYPE_NAMES, COLOR_NAMES)
    )


CATALOGUE = catalogue()
OBJECT_NAMES = tuple(o.name for o in CATALOGUE)


def _footprint(type_index: int) -> float:
    _, _, geom, size = TYPES[type_index]
    return float(np.hypot(size[0], size[1])) if geom == "box" else float(size[0])


def _half_height(type_index: int) -> float:
    _, _, geom, size = TYPES[type_index]
    return {"box": size[2], "cylinder": size[1], "sphere": size[0]}[geom]


def scene_model_xml() -> str:
    """The table scene with ``SLOTS`` parked mocap bodies per object type."""
    bodies = []
    for t, (name, _, geom, size) in enumerate(TYPES):
        for s in range(SLOTS):
            size_text = " ".join(f"{v:g}" for v in size if v)
            bodies.append(
                f'    <body name="obj_{t}_{s}" mocap="true" pos="0 0 {PARK_Z}">'
                f'<geom name="obj_{t}_{s}" class="ghost" type="{geom}" size="{size_text}" rgba="1 1 1 1"/></body>'
            )
    return robot.scene_xml("\n".join(bodies), fingers_actuated=True)


@dataclasses.dataclass(frozen=True)
class Scenes:
    """Rendered scenes and their labels.

    ``views`` uint8 [N, V, H, W, 3] (V = len(FILTER_VIEWS)); ``objects`` int [N, K] catalogue
    indices (-1: no object in that place); ``positions`` [N, K, 3] object centres (m);
    ``tcp`` [N, 3] the gripper's tool-centre point; ``distances`` [N, K] TCP-to-object-centre
    (m; NaN where no object); ``arm_state`` [N, 9] arm joints + fingers (rad, m)."""

    views: np.ndarray
    objects: np.ndarray
    positions: np.ndarray
    tcp: np.ndarray
    distances: np.ndarray
    arm_state: np.ndarray

    def __len__(self) -> int:
        return int(self.views.shape[0])


class SceneRenderer:
    """One compiled scene model and one GL renderer, reused for every scene."""

    def __init__(self, size: int = 64):
        validation.integer("size", size, 16, 512)
        self.size = size
        self.model = mujoco.MjModel.from_xml_string(scene_model_xml())
        self.data = mujoco.MjData(self.model)
        m = self.model
        joint = lambda n: m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]  # noqa: E731
        self.arm_adr = np.array([joint(j) for j in robot.ARM_JOINTS])
        self.finger_adr = np.array([joint(j) for j in robot.FINGER_JOINTS])
        arm_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in robot.ARM_JOINTS]
        self.arm_range = m.jnt_range[arm_ids].copy()
        self.tcp_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self.slot_mocap = np.zeros((len(TYPES), SLOTS), int)
        self.slot_geom = np.zeros((len(TYPES), SLOTS), int)
        for t in range(len(TYPES)):
            for s in range(SLOTS):
                body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"obj_{t}_{s}")
                self.slot_mocap[t, s] = m.body_mocapid[body]
                self.slot_geom[t, s] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obj_{t}_{s}")
        self.cameras = tuple(render.camera_id(m, c) for c in render.FILTER_VIEWS)
        self.renderer = render.StateRenderer(shadows=False, multisamples=0)

    def close(self) -> None:
        self.renderer.close()

    def _layout(self, rng: np.random.Generator, num_objects: int,
                chosen: tuple[int, ...] = ()) -> list[tuple[int, np.ndarray, float]]:
        """``num_objects`` (catalogue index, position, yaw) without overlapping footprints: the
        ``chosen`` catalogue indices first, then random ones."""
        placed: list[tuple[int, np.ndarray, float]] = []
        used_types: dict[int, int] = {}
        while len(placed) < num_objects:
            index = chosen[len(placed)] if len(placed) < len(chosen) else int(rng.integers(len(CATALOGUE)))
            t = TYPE_NAMES.index(CATALOGUE[index].type_name)
            if used_types.get(t, 0) >= SLOTS or any(p[0] == index for p in placed):
                continue
            for _ in range(50):
                xy = np.array([rng.uniform(*TABLE_X), rng.uniform(*TABLE_Y)])
                ok = all(
                    np.linalg.norm(xy - p[1][:2])
                    > _footprint(t) + _footprint(TYPE_NAMES.index(CATALOGUE[p[0]].type_name)) + MIN_GAP
                    for p in placed
                )
                if ok:
                    break
            else:
                continue
            used_types[t] = used_types.get(t, 0) + 1
            placed.append((index, np.array([xy[0], xy[1], _half_height(t)]), float(rng.uniform(0, np.pi))))
        return placed

    def _arm(self, rng: np.random.Generator) -> np.ndarray:
        """A random arm posture around home (gripper over the table) and finger opening."""
        q = robot.HOME_QPOS + rng.normal(0.0, [0.35, 0.25, 0.25, 0.3, 0.25, 0.25, 0.5])
        q = np.clip(q, self.arm_range[:, 0] + 0.01, self.arm_range[:, 1] - 0.01)
        return np.concatenate([q, np.full(2, rng.uniform(0.0, robot.FINGER_OPEN))]).astype(np.float32)

    def scene(self, rng: np.random.Generator, num_objects: int, chosen: tuple[int, ...] = ()):
        """One random scene: (views [V, H, W, 3], objects [MAX_OBJECTS], positions, tcp, arm).
        ``chosen``: catalogue indices that must be in it (distinct; the rest are random)."""
        if len(chosen) > num_objects or len(set(chosen)) != len(chosen):
            raise ValueError(f"chosen={chosen!r} must be at most {num_objects} distinct catalogue indices")
        m, d = self.model, self.data
        d.mocap_pos[:] = (0.0, 0.0, PARK_Z)
        d.mocap_quat[:] = (1.0, 0.0, 0.0, 0.0)
        layout = self._layout(rng, num_objects, tuple(int(c) for c in chosen))
        objects = np.full(MAX_OBJECTS, -1, int)
        positions = np.full((MAX_OBJECTS, 3), np.nan)
        slot_used: dict[int, int] = {}
        for k, (index, pos, yaw) in enumerate(layout):
            obj = CATALOGUE[index]
            t = TYPE_NAMES.index(obj.type_name)
            s = slot_used.get(t, 0)
            slot_used[t] = s + 1
            mocap = self.slot_mocap[t, s]
            d.mocap_pos[mocap] = pos
            d.mocap_quat[mocap] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
            m.geom_rgba[self.slot_geom[t, s]] = COLORS[obj.color]
            objects[k], positions[k] = index, pos
        arm = self._arm(rng)
        qpos = d.qpos.copy()
        qpos[self.arm_adr], qpos[self.finger_adr] = arm[:7], arm[7:]
        fields = {"qpos": qpos[None], "mocap_pos": d.mocap_pos.copy()[None], "mocap_quat": d.mocap_quat.copy()[None]}
        views = self.renderer.render_fields(m, fields, self.cameras, self.size, self.size)[0]
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        tcp = d.site_xpos[self.tcp_site].copy()
        return views, objects, positions, tcp, arm


def make_scenes(count: int, seed: int, *, size: int = 64, min_objects: int = 1, max_objects: int = MAX_OBJECTS,
                renderer: SceneRenderer | None = None) -> Scenes:
    """``count`` random scenes (``min_objects``..``max_objects`` objects each), deterministic
    in ``seed``."""
    validation.integer("count", count, 1, 10_000_000)
    validation.seed("seed", seed)
    validation.integer("min_objects", min_objects, 1, MAX_OBJECTS)
    validation.integer("max_objects", max_objects, min_objects, MAX_OBJECTS)
    own = renderer is None
    renderer = renderer or SceneRenderer(size)
    rng = np.random.default_rng(seed)
    views, objs, poss, tcps, arms = [], [], [], [], []
    try:
        for _ in range(count):
            v, o, p, t, a = renderer.scene(rng, int(rng.integers(min_objects, max_objects + 1)))
            views.append(v), objs.append(o), poss.append(p), tcps.append(t), arms.append(a)
    finally:
        if own:
            renderer.close()
    positions = np.stack(poss)
    tcp = np.stack(tcps)
    distances = np.linalg.norm(positions - tcp[:, None], axis=-1)
    return Scenes(np.stack(views), np.stack(objs), positions, tcp, distances, np.stack(arms))


def caption(index: int) -> str:
    """The caption of catalogue object ``index``: "the <name>"."""
    return f"the {CATALOGUE[index].name}"


def text_vocabulary() -> tuple[str, ...]:
    """Every caption the contrastive objective scores against a scene: one per catalogue object
    ("the red cube"), one per colour ("something purple") and one per type ("a mug")."""
    return (
        tuple(caption(i) for i in range(len(CATALOGUE)))
        + tuple(f"something {c}" for c in COLOR_NAMES)
        + tuple(f"a {t}" for t in TYPE_NAMES)
    )


def vocabulary_targets(objects: np.ndarray) -> np.ndarray:
    """Multi-hot [N, len(text_vocabulary())]: which captions are true of each scene."""
    n_obj, n_col = len(CATALOGUE), len(COLOR_NAMES)
    targets = np.zeros((objects.shape[0], n_obj + n_col + len(TYPE_NAMES)), np.float32)
    for row, indices in enumerate(objects):
        for i in indices[indices >= 0]:
            obj = CATALOGUE[i]
            targets[row, i] = 1
            targets[row, n_obj + COLOR_NAMES.index(obj.color)] = 1
            targets[row, n_obj + n_col + TYPE_NAMES.index(obj.type_name)] = 1
    return targets
