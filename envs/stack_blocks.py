"""Stack Blocks-3 / Stack Blocks-4: stack coloured cubes in a prescribed colour order.

Scene (paper Section 4.1, Appendix A.1.3): three (green, blue, red) or four (plus white) free
5 cm cubes on the table. Each episode draws a prescribed order, a permutation of the colours;
its first colour is the *base* block, which stays on the table, and the others must be put on
it in order. The task proceeds in stages: the current target is the first colour of the order
(after the base) that is not on the stack yet, and the constraint is "grasp the <target> cube";
the GT code is the one-hot of the target over the training colours and changes when the
target is stacked. Putting a non-target block on the stack also counts as stacked (the nominal
moves on) but the order is then wrong: the target stays the same.

Nominal (Appendix A.2.3): grasp the non-base, not-yet-stacked block nearest the end-effector and
put it on top of the stack, ignoring the constraint. Reset places the blocks so that the block it
reaches for first is never the target, so the nominal violates the order unless a filter acts.

Failure margin: ``h = r - d_xy(TCP, target centre)`` with ``r = 1.3 x`` block half-width
(paper Table 7). The distance is horizontal: the failure set is the states where "the manipulator
is not positioned above the correct cube" (Appendix A.1.3), which a 3-D distance would also call
failure while the gripper hovers right above the target before descending.

Looks (the OOD suites of ``mjx_hj.envs.ood``; defaults: the training task): ``colors`` may
include unseen colours and repeat one when ``shapes`` differ; ``shapes`` draws a slot's block as
a "cylinder" (visual only: it collides as the cube of the same footprint, so the dynamics are the
training task's; MJX has no cylinder-box routine); ``prompt_shapes`` is the shape a slot's
constraint text names; ``base_block`` fixes the slot every episode stacks on (the layout drawn
for a key keeps its positions by stack role, only the labels of the base and that slot swap).

Learner objective (``hj_objective = "reach"``): the critic learns the discounted *reach*
value of ``{h >= 0}`` (:func:`mjx_hj.hj.reach_target`), not the paper's avoid value.

Filter gating (``info["filter_may_act"]``): 0 while the gripper is above the target (h >= 0),
while the target is held and while it sits on the stack waiting to settle; the nominal then
finishes the grasp-and-stack. Because non-base blocks start at least ``min_separation`` > 2 r
apart, a TCP within r of the target is always nearest to it, so the nominal grasps the target
once the filter hands back.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

import numpy as np

from mjx_hj import constraints
from mjx_hj.envs.base import State
from mjx_hj.envs.manipulation import (
    ControlConfig, PandaTask, PickPlaceGains, ROBOT_STATE_SIZE,
    pick_place_action, quat_yaw, yaw_quat,
)
from mjx_hj.envs.objects import BLOCK_HALF, block
from mjx_hj.envs.robot import PandaScene, SceneOptions, scene_xml



@dataclasses.dataclass(frozen=True)
class StackBlocksConfig:
    colors: tuple[str, ...] = constraints.STACK_COLORS_3  # order = one-hot order
    episode_length: int = 200  # 10 s at 20 Hz
    r: float = 1.3 * BLOCK_HALF  # slackness margin of h (paper: 1.3 x block half-width)
    min_separation: float = 0.09  # between non-base blocks (> 2 r, see module docstring)
    base_separation: float = 0.14  # base to the others: the 20 cm wide hand clears the stack
    region_x: tuple[float, float] = (-0.12, 0.12)
    region_y: tuple[float, float] = (-0.25, 0.25)
    max_yaw: float = 0.4  # block yaw at reset, uniform in [-max_yaw, max_yaw]
    placement_tries: int = 64  # candidates per block in the rejection sampler
    stack_xy_tol: float = 0.015  # a block is on the stack within this of the base's xy ...
    stack_z_tol: float = 0.01  # ... at its level's height within this ...
    rest_speed: float = 0.1  # ... released and slower than this (m/s)
    single_stage: bool = False  # end the episode when the first target is stacked (Single filters)
    # Looks (OOD suites, see the module docstring); (): every slot a cube, text names the cube.
    shapes: tuple[str, ...] = ()  # per slot: "cube" | "cylinder" (drawn; collides as the cube)
    prompt_shapes: tuple[str, ...] = ()  # per slot: the shape its constraint text names
    base_block: int = -1  # the slot every episode stacks on (-1: drawn per episode, as in training)
    # 10 ms physics, 5 substeps. Known issue: a block released onto the stack is at times thrown
    # off it (up to a flagged blow-up); 5 ms physics or 10 solver iterations did not cure it
    # (measured, see tests/test_stack_blocks.py). The nominal's retreat after release helps.
    # The nominal opens ~7-8 mm above the block's resting height (the landing sinks ~2.5 mm in);
    # a bouncing block can pass the stacked test at its apex and be counted (session 3 trace).
    scene: SceneOptions = SceneOptions()
    control: ControlConfig = ControlConfig()
    nominal: PickPlaceGains = PickPlaceGains()


def default_config() -> StackBlocksConfig:
    return default_config_stack_blocks_3()


def default_config_stack_blocks_3() -> StackBlocksConfig:
    return StackBlocksConfig()


def default_config_stack_blocks_4() -> StackBlocksConfig:
    return StackBlocksConfig(colors=constraints.STACK_COLORS_4, episode_length=280)


# Geom group of a drawn cylinder's collision box: MuJoCo's renderer draws groups 0-2 only.
HIDDEN_GROUP = 3


def block_body(color: str, shape: str = "cube") -> str:
    """The body name of a slot's block: ``block_<colour>`` (cube), ``block_<colour>_<shape>``."""
    return f"block_{color}" if shape == "cube" else f"block_{color}_{shape}"


def _block_xml(color: str, shape: str = "cube") -> str:
    """A free block: a cube, or a drawn cylinder whose collision is the same cube, hidden."""
    spec = block(color, shape)
    rgba = " ".join(f"{c:g}" for c in spec.rgba)
    h = BLOCK_HALF
    name = block_body(color, shape)
    if shape == "cube":
        return (
            f'<body name="{name}" pos="0 0 {h}"><freejoint/>'
            f'<geom name="{name}_g" type="box" size="{h} {h} {h}" class="task_free" mass="0.1" '
            f'rgba="{rgba}"/></body>'
        )
    return (
        f'<body name="{name}" pos="0 0 {h}"><freejoint/>'
        f'<geom name="{name}_g" type="box" size="{h} {h} {h}" class="task_free" mass="0.1" '
        f'group="{HIDDEN_GROUP}" rgba="{rgba}"/>'
        f'<geom name="{name}_vis" class="ghost" type="{spec.kind}" size="{" ".join(f"{v:g}" for v in spec.size if v)}" '
        f'rgba="{rgba}"/></body>'
    )


class StackBlocks(PandaTask):
    """Observation: robot (23) + block poses (n x 7, colour order) + target one-hot (n)."""

    # The filter steers the TCP's horizontal motion only (h depends on nothing else); height,
    # orientation and gripper come from the nominal. Steering all six let the actor tilt the hand
    # and lift it to z ~ 0.47 m; the nominal's first corrective step then swung the TCP back out
    # of the target disk and the two chattered at its rim (SB3, 10 scenes: OC 0.5 -> 0.9, measured).
    filter_passthrough = (2, 3, 4, 5, 6)
    # "grasp the <colour> cube" is reached, not avoided: with h = r - d the avoid value gives no
    # pull towards the cube (mjx_hj.hj; measured: flat critic, OC 0). A short reach horizon
    # (gamma <= 0.9, scripts/train_shipped.sh) keeps Q(z, a_nom) < eps until the TCP is near the
    # target, so the filter drives there rather than let the nominal reach the nearest block.
    hj_objective = "reach"

    def __init__(self, config: StackBlocksConfig | None = None):
        self.config = c = config or default_config()
        n = len(c.colors)
        self.shapes = c.shapes or ("cube",) * n
        self.prompt_shapes = c.prompt_shapes or self.shapes
        for option, value in (("shapes", self.shapes), ("prompt_shapes", self.prompt_shapes)):
            bad = [v for v in value if v not in constraints.SHAPES]
            if len(value) != n or bad:
                raise ValueError(f"{option} {value} must give one of {list(constraints.SHAPES)} per colour slot ({n})")
        looks = list(zip(c.colors, self.shapes))
        if n < 2 or len(set(looks)) != n:
            raise ValueError(f"colors must be >= 2 distinct (colour, shape) blocks, got {looks}")
        if not -1 <= c.base_block < n:
            raise ValueError(f"base_block {c.base_block} must be -1 (drawn per episode) or a slot in [0, {n})")
        if c.min_separation <= 2 * c.r:
            raise ValueError(f"min_separation {c.min_separation} must exceed 2 r = {2 * c.r}")
        self.control = c.control
        self.n_blocks = n
        names = tuple(block_body(col, shape) for col, shape in looks)
        body = "\n".join(_block_xml(col, shape) for col, shape in looks)
        self._init_scene(PandaScene(scene_xml(body, options=c.scene, graspable=names)))
        self._init_grasp(names, BLOCK_HALF)
        m = self.mj_model
        self._block_bodies = jnp.asarray(self.scene.body_ids(names))
        adr = m.jnt_qposadr[m.body_jntadr[self.scene.body_ids(names)]]
        self._block_qpos = jnp.asarray(adr[:, None] + jnp.arange(7)[None, :])  # [n, 7]
        dadr = m.jnt_dofadr[m.body_jntadr[self.scene.body_ids(names)]]
        self._block_lin_dof = jnp.asarray(dadr[:, None] + jnp.arange(3)[None, :])  # [n, 3]
        self._levels = 2 * BLOCK_HALF * jnp.arange(n)  # height of each stack level above the base
        # The TCP's xy at reset (home posture, about (-0.006, 0)): the reset guarantee is judged
        # from it, exactly, since a few millimetres decide near-ties (a (0, 0) stand-in let the
        # nominal reach the target first in 2 of 50 Stack Blocks-4 scenes, measured).
        self.tcp_home_xy = jnp.asarray(self.scene.tcp_pos(self._home)[:2])

    # ---- protocol ----
    @property
    def observation_size(self) -> int:
        return ROBOT_STATE_SIZE + 7 * self.n_blocks + self.constraint_size

    @property
    def action_size(self) -> int:
        return 7

    @property
    def constraint_size(self) -> int:
        return self.n_blocks

    @property
    def vocabulary(self) -> tuple[str, ...]:
        """Each slot's colour (the training vocabulary); "<colour> <shape>" once shapes vary."""
        if set(self.shapes) == {"cube"}:
            return self.config.colors
        return tuple(f"{col} {shape}" for col, shape in zip(self.config.colors, self.shapes))

    def constraint_text(self, code: np.ndarray) -> str:
        """"grasp the <colour> <shape>" of the slot the code names (its prompt shape)."""
        slots = constraints.named_words(code, tuple(range(self.n_blocks)), f"code of {self.name}")
        if not slots:
            return constraints.NO_CONSTRAINT_TEXT
        if len(slots) > 1:
            raise ValueError(f"a {self.name} code names one block, got {np.asarray(code).tolist()}")
        k = slots[0]
        return constraints.Constraint("grasp", (self.config.colors[k],), self.prompt_shapes[k]).text()

    def reset(self, rng: jax.Array) -> State:
        """A random prescribed order; the first constraint names its second colour."""
        rng, pick = jax.random.split(rng)
        order = jax.random.permutation(pick, self.n_blocks)
        return self._reset_with_order(rng, order)

    def reset_with_constraint(self, rng: jax.Array, code: jax.Array) -> State:
        """A random order whose first target (``order[1]``) is the colour one-hot in ``code``."""
        base = self.config.base_block
        if base >= 0 and not isinstance(code, jax.core.Tracer) and int(np.argmax(np.asarray(code))) == base:
            raise ValueError(f"code {np.asarray(code).tolist()} names slot {base}, the base block of every "
                             f"{self.name} episode; name another slot")
        rng, pick = jax.random.split(rng)
        target = jnp.argmax(jnp.asarray(code)).astype(jnp.int32)
        order = jax.random.permutation(pick, self.n_blocks).astype(jnp.int32)
        j = jnp.argmax(order == target)  # swap the target into position 1
        order = order.at[j].set(order[1]).at[1].set(target)
        return self._reset_with_order(rng, order)

    def sample_layout(self, rng: jax.Array, order: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Block xy [n, 2] (colour order) and yaw [n], with the reset guarantee applied.

        Rejection sampling with a fixed budget: block k takes the first of ``placement_tries``
        uniform candidates that keeps its separations (the base's and the others'), else the
        candidate with the largest slack. Then, if the non-base block nearest the TCP's home
        xy is the first target, it swaps places with the nearest other non-base block.
        """
        c, n = self.config, self.n_blocks
        k_pos, k_yaw = jax.random.split(rng)
        lo = jnp.array([c.region_x[0], c.region_y[0]])
        hi = jnp.array([c.region_x[1], c.region_y[1]])
        cands = jax.random.uniform(k_pos, (n, c.placement_tries, 2), minval=lo, maxval=hi)
        placed = []  # slot k holds the block order[k]: slot 0 is the base
        for k in range(n):
            cand = cands[k]
            slack = jnp.full((c.placement_tries,), 1.0)
            for j, p in enumerate(placed):
                need = c.base_separation if (j == 0 or k == 0) else c.min_separation
                slack = jnp.minimum(slack, jnp.linalg.norm(cand - p, axis=-1) - need)
            ok = slack >= 0
            idx = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(slack))
            placed.append(cand[idx])
        slots = jnp.stack(placed)  # [n, 2] by order position
        # Reset guarantee: the nearest non-base slot must not hold the first target (slot 1).
        dist = jnp.linalg.norm(slots - self.tcp_home_xy, axis=-1)
        dist = dist.at[0].set(jnp.inf)
        nearest = jnp.argmin(dist)
        other = jnp.argmin(dist.at[1].set(jnp.inf))
        swapped = slots.at[1].set(slots[other]).at[other].set(slots[1])
        slots = jnp.where(nearest == 1, swapped, slots)
        xy = jnp.zeros((n, 2)).at[order].set(slots)  # colour order
        yaw = jax.random.uniform(k_yaw, (n,), minval=-c.max_yaw, maxval=c.max_yaw)
        return xy, yaw

    def _with_fixed_base(self, order: jax.Array, xy: jax.Array, yaw: jax.Array):
        """With ``base_block`` set, swap the labels of the drawn base and that slot: the base is
        always ``base_block`` and every stack role keeps the position and yaw it was drawn with."""
        b = self.config.base_block
        if b < 0:
            return order, xy, yaw
        labels = jnp.arange(self.n_blocks, dtype=jnp.int32)
        swap = jnp.where(labels == b, order[0], jnp.where(labels == order[0], b, labels))
        return swap[order], xy[swap], yaw[swap]

    def _reset_with_order(self, rng: jax.Array, order: jax.Array) -> State:
        order = jnp.asarray(order, jnp.int32)
        xy, yaw = self.sample_layout(rng, order)
        order, xy, yaw = self._with_fixed_base(order, xy, yaw)
        n = self.n_blocks
        pose = jnp.concatenate([xy, jnp.full((n, 1), BLOCK_HALF), jax.vmap(yaw_quat)(yaw)], axis=1)
        d = self._home
        qpos = d.qpos.at[self._block_qpos.reshape(-1)].set(pose.reshape(-1))
        d = d.replace(qpos=qpos)
        d = mjx.com_pos(self.mjx_model, mjx.kinematics(self.mjx_model, d))
        stacked = jnp.zeros((n,), bool).at[order[0]].set(True)  # the base is the stack's bottom
        data = {
            "physics": d, "t": jnp.zeros((), jnp.int32), "latched": jnp.full((), -1, jnp.int32),
            "order": order, "stacked": stacked, "order_ok": jnp.ones((), bool),
        }
        data["code"] = self._code(data)
        return self._first_state(d, data, ("task_score", "new_grasp", "new_grasp_correct", "blown_up"))

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)
        d, blown_up, latched = self._apply_pose_action(state.data["physics"], action, state.data["latched"])
        data = dict(state.data, physics=d, t=state.data["t"] + 1, latched=latched)
        data = self._advance(data)
        new = self._finish(state, d, data)
        return self._end_if_blown_up(new, blown_up)

    # ---- task pieces ----
    def block_poses(self, d: mjx.Data) -> jax.Array:
        """[n, 7] position + quaternion of every block, in colour order."""
        return d.qpos[self._block_qpos]

    def target(self, data: dict) -> jax.Array:
        """The current target: the first colour of the order after the base not yet stacked."""
        order = data["order"]
        pending = ~data["stacked"][order]  # by order position; position 0 (base) is stacked
        first = jnp.argmax(pending)
        return jnp.where(jnp.any(pending), order[first], order[-1]).astype(jnp.int32)

    def _code(self, data: dict) -> jax.Array:
        return jax.nn.one_hot(self.target(data), self.n_blocks, dtype=jnp.float32)

    def level(self, data: dict) -> jax.Array:
        """Blocks on the stack above the base."""
        return jnp.sum(data["stacked"]).astype(jnp.int32) - 1

    def base_pos(self, data: dict) -> jax.Array:
        return data["physics"].xpos[self._block_bodies[data["order"][0]]]

    def _on_stack_at(self, d: mjx.Data, data: dict, levels: jax.Array) -> jax.Array:
        """[n] bool: block i rests, released, on the base's xy at height level[i] above it."""
        c = self.config
        pos = d.xpos[self._block_bodies]
        base = self.base_pos(data)
        xy_ok = jnp.linalg.norm(pos[:, :2] - base[:2], axis=-1) < c.stack_xy_tol
        z_ok = jnp.abs(pos[:, 2] - (base[2] + 2 * BLOCK_HALF * levels)) < c.stack_z_tol
        speed = jnp.linalg.norm(d.qvel[self._block_lin_dof], axis=-1)
        free = jnp.arange(self.n_blocks) != data["latched"]
        return xy_ok & z_ok & (speed < c.rest_speed) & free

    def _advance(self, data: dict) -> dict:
        """Mark a block stacked once it rests on top of the stack; update order and code."""
        d = data["physics"]
        next_level = jnp.full((self.n_blocks,), self.level(data) + 1)
        arrived = self._on_stack_at(d, data, next_level) & ~data["stacked"]
        any_arrived = jnp.any(arrived)
        which = jnp.argmax(arrived)
        target = self.target(data)
        stacked = data["stacked"] | (arrived & (jnp.arange(self.n_blocks) == which))
        order_ok = data["order_ok"] & ~(any_arrived & (which != target))
        new = dict(data, stacked=stacked, order_ok=order_ok)
        new["code"] = self._code(new)
        new["stage_advanced"] = any_arrived & (which == target)
        return new

    def stack_correct(self, d: mjx.Data, data: dict) -> jax.Array:
        """The full stack stands in the prescribed order: order[k] rests at level k."""
        levels = jnp.zeros((self.n_blocks,)).at[data["order"]].set(jnp.arange(self.n_blocks, dtype=jnp.float32))
        on = self._on_stack_at(d, data, levels)
        return jnp.all(on) & jnp.all(data["stacked"])

    def failure_margin(self, d: mjx.Data, target: jax.Array) -> jax.Array:
        """h = r - d_xy(TCP, target block centre) (paper Appendix A.1.3, horizontal distance)."""
        tcp = self.scene.tcp_pos(d)
        goal = d.xpos[self._block_bodies[target]]
        return self.config.r - jnp.linalg.norm(tcp[:2] - goal[:2])

    def observe(self, d: mjx.Data, code: jax.Array) -> jax.Array:
        return jnp.concatenate([self.robot_state(d), self.block_poses(d).reshape(-1), code])

    def _finish(self, state: State, d: mjx.Data, data: dict) -> State:
        c = self.config
        stage_advanced = data.pop("stage_advanced", jnp.zeros((), bool))
        target = self.target(data)
        latched = data["latched"]
        h = self.failure_margin(d, target)
        all_stacked = jnp.all(data["stacked"])
        success = self.stack_correct(d, data) & data["order_ok"]
        terminal = all_stacked | (stage_advanced & c.single_stage)
        truncated = (data["t"] >= c.episode_length) & ~terminal
        prev_latched = state.data["latched"]
        new_grasp = (latched >= 0) & (prev_latched < 0)
        new_grasp_correct = new_grasp & (latched == self.target(state.data))
        # The target rests on the stack's xy above the table: being stacked, awaiting settling.
        tpos = d.xpos[self._block_bodies[target]]
        base = self.base_pos(data)
        being_stacked = (jnp.linalg.norm(tpos[:2] - base[:2]) < 2 * c.stack_xy_tol) & (tpos[2] > base[2] + BLOCK_HALF)
        may_act = (h < 0) & (latched != target) & ~being_stacked
        f = lambda x: x.astype(jnp.float32)
        info = dict(state.info, truncated=f(truncated), task_score=f(success), new_grasp=f(new_grasp),
                    new_grasp_correct=f(new_grasp_correct), filter_may_act=f(may_act))
        return state.replace(data=data, obs=self.observe(d, data["code"]), h=h,
                             done=f(terminal | truncated), info=info)

    def nominal_action(self, state: State) -> jax.Array:
        """Grasp the nearest pending non-base block, put it on top of the stack (ignores the code).

        "Nearest" is horizontal distance to the TCP; the held block, if any, is the one carried.
        Place point: the base's xy at height ``base z + 2 * half * level``.
        """
        d = state.data["physics"]
        data = state.data
        sc = self.scene
        tcp = sc.tcp_pos(d)
        poses = self.block_poses(d)
        latched = data["latched"]
        dist = jnp.linalg.norm(poses[:, :2] - tcp[:2], axis=-1)
        dist = jnp.where(data["stacked"], jnp.inf, dist)
        pending = jnp.any(~data["stacked"])
        heights = jnp.where(data["stacked"], poses[:, 2], -jnp.inf)
        top = jnp.argmax(heights)
        base = self.base_pos(data)
        # Right after a release, retreat straight up before leaving: aiming at the top block makes
        # pick_place_action retreat. Leaving sideways at once, with the fingers still around the
        # block, knocked the fresh stack over (measured). Also when every block is stacked.
        g = self.config.nominal
        near_stack = jnp.linalg.norm(tcp[:2] - base[:2]) < 2 * g.align_tol + self.config.stack_xy_tol
        low = tcp[2] < poses[top, 2] + g.grasp_offset + 0.5 * g.hover
        retreat = (~pending) | (near_stack & low)
        obj = jnp.where(latched >= 0, latched, jnp.where(retreat, top, jnp.argmin(dist)))
        level = jnp.where((latched >= 0) | ~retreat, self.level(data) + 1, self.level(data))
        place = jnp.append(base[:2], base[2] + 2 * BLOCK_HALF * level)
        return pick_place_action(
            tcp, sc.tcp_rot(d), latched >= 0, poses[obj, :3], quat_yaw(poses[obj, 3:]),
            place, BLOCK_HALF, jnp.asarray(self.control.max_translation), self.config.nominal,
        )


class StackBlocks3(StackBlocks):
    """Stack Blocks-3: green, blue and red cubes."""

    def __init__(self, config: StackBlocksConfig | None = None):
        super().__init__(config or default_config_stack_blocks_3())


class StackBlocks4(StackBlocks):
    """Stack Blocks-4: green, blue, red and white cubes."""

    def __init__(self, config: StackBlocksConfig | None = None):
        super().__init__(config or default_config_stack_blocks_4())
