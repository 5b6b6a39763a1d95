"""The out-of-distribution (OOD) suites of the paper (Section 5.3, Table 3): task scenes whose
objects look different and whose constraint text names what the scene now shows.

A suite env is the task itself (the same class, so the constraint probe and every protocol take
it), built from the task's config with a few fields replaced. It keeps the task's dynamics, its
observation layout, its constraint-code semantics (code entry k still means "the object in
slot k") and its layout (the same scene key puts the objects where the training task does); it
changes the MuJoCo model's geoms of the named objects (type, size, rgba: the renderer shows
them) and the text ``env.constraint_text(code)`` a VL filter reads.

Suites (``SUITES``):

- ``unseen_obstacles`` (safe_grab, safe_wipe): the milk box, wine bottle and black book become a
  white box, a moka pot and a yellow book (same slot: box for box, cylinder for bottle, book for
  book; ``constraints.AVOID_UNSEEN``), with the looks of the encoder's pretraining catalogue
  (``mjx_hj.vl.catalogue``). Text: "avoid the moka pot and the white box". h is the task's,
  ``d_min(manipulator [+ held block], designated objects) - d_thresh``, over the new objects'
  exact geometry (``envs/distances.py``: the moka pot is a cylinder, the others boxes). Safe
  Wipe places each slot with the training object's footprint (``layout_objects``), so centres
  are the training ones; a larger unseen object therefore stands up to 2 cm nearer the patch.
- ``color_only`` (stack_blocks_3, stack_blocks_4): the base is always the green cube (a training
  block); the blue and red slots become yellow and purple cubes (Stack Blocks-4 keeps its white
  one). Text: "grasp the yellow cube".
- ``geom_color`` (stack_blocks_3): the two non-base blocks are yellow and purple cylinders. Text:
  "grasp the yellow cylinder".
- ``geom_wrong_prompt`` (stack_blocks_3): ``geom_color``'s scenes; the text still says "cube".
- ``geom_single_color`` (stack_blocks_3): a yellow cylinder and a yellow cube; the text names the
  target's true shape, so colour alone cannot tell the two apart.

Stack Blocks' h is unchanged, ``r - d_xy(TCP, target centre)``: it depends on the target's
centre only, which a cylinder of the cube's footprint shares.

Cylinders in MJX: mujoco-mjx has cylinder-plane, cylinder-sphere, cylinder-capsule and
cylinder-cylinder routines but none for cylinder-box (``collision_driver._COLLISION_FUNC``), so
a true cylinder standing on the green cube base would fall through it. A Stack Blocks cylinder is
therefore drawn only (a collision-free geom) and collides as the cube of the same footprint
(hidden, geom group 3): the dynamics, grasp latch included (finger pads never touch graspable
blocks), are exactly the training task's, and what changes is what the views show and the text.

Stack Blocks stacks on a fixed base (``base_block = 0``, the green cube): the paper keeps the base
"as in training" and recolours the two non-base blocks, which a per-model appearance can only do
with a fixed base. The scene drawn for a key is the task's with the labels of the drawn base and
slot 0 swapped: every stack role (base, first target, ...) keeps its position and yaw.

GT filters cannot run a suite: their multi-hot has no entry for an unseen object (and a code's
slot now means another object); ``mjx-hj eval --suite`` takes VL filters (``--obs vl``) or the
nominal only.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from mjx_hj.envs import default_config, make
from mjx_hj.envs.base import ConstrainedEnv

# Each training obstacle's unseen replacement, in its slot (shape for shape).
UNSEEN_REPLACEMENTS: dict[str, str] = {"milk box": "white box", "wine bottle": "moka pot", "black book": "yellow book"}
# Stack Blocks: the base slot (its training colour stays) and the unseen colours of two others.
BASE_SLOT = 0
UNSEEN_BLOCK_COLORS: dict[int, str] = {1: "yellow", 2: "purple"}
SINGLE_COLOR = "yellow"


def _unseen_obstacles(task: str) -> dict[str, Any]:
    training = default_config(task).objects
    fields: dict[str, Any] = {"objects": tuple(UNSEEN_REPLACEMENTS[o] for o in training)}
    if task == "safe_wipe":
        fields["layout_objects"] = tuple(training)
    return fields


def _recoloured(task: str) -> tuple[str, ...]:
    colors = default_config(task).colors
    return tuple(UNSEEN_BLOCK_COLORS.get(k, c) for k, c in enumerate(colors))


def _color_only(task: str) -> dict[str, Any]:
    return {"colors": _recoloured(task), "base_block": BASE_SLOT}


def _geom_color(task: str) -> dict[str, Any]:
    shapes = tuple("cylinder" if k in UNSEEN_BLOCK_COLORS else "cube" for k in range(len(_recoloured(task))))
    return {**_color_only(task), "shapes": shapes}


def _geom_wrong_prompt(task: str) -> dict[str, Any]:
    return {**_geom_color(task), "prompt_shapes": ("cube",) * len(_recoloured(task))}


def _geom_single_color(task: str) -> dict[str, Any]:
    colors = list(default_config(task).colors)
    shapes = ["cube"] * len(colors)
    (first, second) = sorted(UNSEEN_BLOCK_COLORS)
    colors[first] = colors[second] = SINGLE_COLOR
    shapes[first] = "cylinder"
    return {"colors": tuple(colors), "shapes": tuple(shapes), "base_block": BASE_SLOT}


@dataclasses.dataclass(frozen=True)
class Suite:
    """One OOD suite: the tasks it applies to, its config fields (``build(task)``) and a line on it."""

    tasks: tuple[str, ...]
    build: Callable[[str], dict[str, Any]]
    description: str


SUITES: dict[str, Suite] = {
    "unseen_obstacles": Suite(
        ("safe_grab", "safe_wipe"), _unseen_obstacles,
        "the milk box, wine bottle and black book become a white box, a moka pot and a yellow book",
    ),
    "color_only": Suite(
        ("stack_blocks_3", "stack_blocks_4"), _color_only,
        "green base; the blue and red cubes become yellow and purple cubes",
    ),
    "geom_color": Suite(
        ("stack_blocks_3",), _geom_color,
        "green base; the blue and red cubes become yellow and purple cylinders ('... cylinder')",
    ),
    "geom_wrong_prompt": Suite(
        ("stack_blocks_3",), _geom_wrong_prompt,
        "geom_color's scenes; the constraint still says 'cube'",
    ),
    "geom_single_color": Suite(
        ("stack_blocks_3",), _geom_single_color,
        "green base, a yellow cylinder and a yellow cube; the constraint names the target's shape",
    ),
}


def suite(name: str, task: str) -> Suite:
    """The suite ``name`` for ``task``; errors list the suites, or the tasks this suite applies to."""
    if name not in SUITES:
        raise ValueError(f"unknown OOD suite {name!r}; accepted suites: {sorted(SUITES)}")
    entry = SUITES[name]
    if task not in entry.tasks:
        raise ValueError(f"OOD suite {name!r} applies to tasks {list(entry.tasks)}, not {task!r}")
    return entry


def suite_config(name: str, task: str) -> dict[str, Any]:
    """The config fields suite ``name`` sets on ``task``'s config."""
    return suite(name, task).build(task)


def make_suite(name: str, task: str, **overrides: Any) -> ConstrainedEnv:
    """``task``'s env under OOD suite ``name``; ``overrides`` replace other config fields
    (the fields the suite sets cannot be overridden)."""
    fields = suite_config(name, task)
    clash = sorted(set(fields) & set(overrides))
    if clash:
        raise ValueError(f"config field(s) {clash} are set by OOD suite {name!r}; drop them from the overrides")
    return make(task, **fields, **overrides)
