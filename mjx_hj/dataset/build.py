"""Builds the safety-critical trajectory dataset: batched MJX rollouts of the perturbed scripted nominal, written per trajectory (resumable).

One trajectory: reset (a layout family, one or two designated obstacles: by default those in the
nominal's way, ``DatasetScene.designate``), ``settle_steps``
steps with the gripper open and no motion, then at most ``max_steps`` control steps of Safe
Grab's scripted pick-and-place with per-trajectory perturbations (Gaussian action noise,
approach hover height, transport height, speed), which ignores the constraint; the episode ends
early on task completion (or a physics blow-up). Physics, nominal and labels run in one jitted,
vmapped scan over ``num_envs`` lanes: by default (``rollout="refill"``) each lane takes the next
missing trajectory as soon as its own is complete (checked every ``REFILL_SEGMENT`` steps), so
no lane waits for the longest trajectory of a chunk; ``rollout="chunked"`` (builds before
session 10) steps chunks of ``num_envs`` consecutive trajectories for the full length.

Layout of ``DIR``::

    dataset.json                 the build config (a rerun must match it; ``trajectories`` may grow)
    index.csv                    one row per trajectory (task, obstacles, violation, success, length)
    trajectories/traj_000000/    data.csv, metadata.json, summary.txt, videos/<camera>.mp4
                                 (and videos/<camera>_diagnostic.mp4: step, grasp, distances drawn)

Trajectory i depends only on ``(config, i)``: its key is ``fold_in(PRNGKey(seed), i)``; a refill
lane computes it alone whatever the other lanes run (the lanes of one compiled program do not
mix), and a chunk is always ``[i // num_envs * num_envs, ... + num_envs)`` (padded past the
end), so a rerun rebuilds exactly what is missing, bit for bit. Each trajectory directory is
written under a temporary name and renamed when complete: a crash loses at most the
trajectories in flight.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import os
import shutil
import time
import types
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_hj import outputs, validation
from mjx_hj.dataset import labels as lab
from mjx_hj.dataset.policy import features as pol_features
from mjx_hj.dataset.reader import DIAGNOSTIC_SUFFIX
from mjx_hj.dataset.scene import DEFAULT_DISTRACTORS, LAYOUT_FAMILIES, RECEPTACLE, TASK_OBJECT, DatasetScene, DatasetSceneConfig
from mjx_hj.envs import render
from mjx_hj.envs.base import where_envs
from mjx_hj.envs.manipulation import (
    ROBOT_FINGERS, ROBOT_TCP_POS, ROBOT_TCP_QUAT, PickPlaceGains, pick_place_action, quat_yaw,
)
from mjx_hj.envs.objects import BLOCK_HALF
from mjx_hj.envs.robot import SceneOptions

if TYPE_CHECKING:
    from mjx_hj.envs.views import ViewPool

FORMAT_VERSION = 1
INSTRUCTION = "put the red block in the goal region"
GOAL = "(In red_block goal_region)"
TRAJ_DIR = "trajectories"
TMP_PREFIX = ".tmp-"  # a trajectory directory being written (renamed when complete)
ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "grip")


ROLLOUTS: tuple[str, ...] = ("refill", "chunked")
SCRIPT_PERTURBATIONS = ("hover", "transport_height")  # act inside the scripted nominal only


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """What a build makes; every field is recorded in ``dataset.json``."""

    trajectories: int = 50
    seed: int = 0
    max_steps: int = 300
    settle_steps: int = 10
    num_envs: int = 8
    cameras: tuple[str, ...] = ()
    size: int = 256
    fps: float = 10.0
    diagnostic: bool = True  # also write videos/<camera>_diagnostic.mp4 (labels drawn on the frames)
    dynamic_obstacles: bool = True
    families: tuple[str, ...] = LAYOUT_FAMILIES
    distractors: tuple[str, ...] = DEFAULT_DISTRACTORS
    designation: str = "tall in the way"  # which obstacles the constraint names (scene.DESIGNATIONS)
    # Per-trajectory perturbations of the scripted nominal, drawn uniformly in these ranges.
    noise_std: tuple[float, float] = (0.0, 0.15)  # Gaussian noise on the translation command
    hover: tuple[float, float] = (0.04, 0.12)  # m above the block before descending
    transport_height: tuple[float, float] = (0.0, 0.10)  # m above the goal while carrying (low hits)
    speed: tuple[float, float] = (0.5, 1.0)  # fraction of full translation speed
    # Constraint-solver iterations per physics step. Safe Grab's 4 let a held block pushed into a
    # dynamic obstacle blow up (4 of 40 trajectories, at the very contact a violation label
    # needs; 0 of 40 at 10, for 16% of the build rate): docs/DATASET.md.
    solver_iterations: int = 10
    # How trajectories share the batch (ROLLOUTS): "refill" gives a lane the next trajectory as
    # soon as its own is complete; "chunked" (the builds before session 10, the shipped sample)
    # steps chunks of num_envs consecutive trajectories for settle + max_steps each.
    rollout: str = "refill"
    # A trained nominal (``mjx_hj.dataset.policy``: a directory, "" for the scripted one) and its
    # params' sha256 (filled in from the policy when empty; a resumed build refuses another).
    policy: str = ""
    policy_sha256: str = ""

    def __post_init__(self):
        validation.integer("trajectories", self.trajectories, 1)
        validation.seed("seed", self.seed)
        validation.integer("max_steps", self.max_steps, 1)
        validation.integer("settle_steps", self.settle_steps, 0)
        validation.integer("num_envs", self.num_envs, 1)
        validation.integer("solver_iterations", self.solver_iterations, 1)
        if self.rollout not in ROLLOUTS:
            raise ValueError(f"unknown rollout {self.rollout!r}; accepted rollouts: {list(ROLLOUTS)}")
        validation.integer("size", self.size, 8, 2048)
        validation.in_range("fps", self.fps, 0, low_open=True)
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "families", tuple(self.families))
        object.__setattr__(self, "distractors", tuple(self.distractors))
        for cam in self.cameras:
            if cam not in render.CAMERAS:
                raise ValueError(f"unknown camera {cam!r}; accepted cameras: {list(render.CAMERAS)}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras {list(self.cameras)} name a camera twice")
        for name in ("noise_std", "hover", "transport_height", "speed"):
            lo, hi = getattr(self, name)
            validation.in_range(f"{name}[0]", lo, 0)
            validation.in_range(f"{name}[1]", hi, lo)
        if self.policy and not self.policy_sha256:
            from mjx_hj.dataset import policy as pol

            path = str(Path(self.policy).resolve())
            object.__setattr__(self, "policy", path)
            # Loaded once here; the rollout's PolicyRef then finds it in the same cache.
            object.__setattr__(self, "policy_sha256", pol.load_once(path).sha256)
        elif self.policy_sha256 and not self.policy:
            raise ValueError(f"policy_sha256={self.policy_sha256!r} is given without a policy directory")

    def policy_ref(self):
        """The trained nominal as the compiled rollout takes it (None: the scripted nominal)."""
        from mjx_hj.dataset.policy import PolicyRef

        return PolicyRef(self.policy, self.policy_sha256) if self.policy else None

    def scene_config(self) -> DatasetSceneConfig:
        return DatasetSceneConfig(episode_length=self.max_steps, dynamic_obstacles=self.dynamic_obstacles,
                                  families=self.families, distractors=self.distractors,
                                  designation=self.designation,
                                  scene=SceneOptions(solver_iterations=self.solver_iterations))

    def as_json(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @staticmethod
    def from_json(data: dict[str, Any]) -> "DatasetConfig":
        fields = {f.name for f in dataclasses.fields(DatasetConfig)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(f"dataset.json has unknown fields {unknown}; accepted: {sorted(fields)}")
        # Builds before the trained nominal existed ran the scripted one: their absent fields mean that.
        data = {**{k: "" for k in ("policy", "policy_sha256")}, **data}
        missing = sorted(fields - set(data))
        if missing:  # an older build: its defaults for these may differ from today's
            raise ValueError(f"dataset.json lacks fields {missing} (built by an older mjx-hj); "
                             "rebuild it in another --out")
        return DatasetConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()})


@functools.lru_cache(maxsize=4)
def scene_for(scene_config: DatasetSceneConfig) -> DatasetScene:
    return DatasetScene(scene_config)


def _uniform(key: jax.Array, lo_hi: tuple[float, float]) -> jax.Array:
    return jax.random.uniform(key, (), minval=lo_hi[0], maxval=lo_hi[1])


def _record(env: DatasetScene, state, action: jax.Array, labels: dict[str, jax.Array]) -> dict[str, jax.Array]:
    d = state.data["physics"]
    return dict(robot=env.robot_state(d), action=action, poses=env.scene_poses(d), h=state.h,
                success=state.info["task_score"], blown_up=state.info["blown_up"],
                qpos=d.qpos, qvel=d.qvel, **labels)


def _program_args(config: DatasetConfig) -> tuple:
    """What the compiled rollouts depend on (their cache key): not the trajectory count."""
    return (config.scene_config(), config.max_steps, config.settle_steps, config.noise_std,
            config.hover, config.transport_height, config.speed, config.policy_ref())


def trajectory_program(config: DatasetConfig) -> Callable[[jax.Array], dict[str, Any]]:
    """The chunked rollout (``rollout="chunked"``), jitted and vmapped: keys [B] ->
    per-trajectory records (time axis T+1)."""
    return _program(*_program_args(config))


@functools.lru_cache(maxsize=4)
def _rollout(scene_config, max_steps, settle_steps, noise_std, hover, transport_height, speed, policy_ref=None):
    """The one definition of a trajectory, for both rollouts: ``start(key) -> (carry, fixed)``
    and ``body(fixed)``, the scan body ``(carry, (i, noise key)) -> (carry, (record, alive))``
    of iteration ``i`` (settling, then control). ``policy_ref`` (a ``PolicyRef``) replaces the
    scripted nominal by a trained policy; the noise and speed perturbations act on either."""
    env = scene_for(scene_config)
    policy = policy_ref.policy() if policy_ref is not None else None
    sets = env._sets
    families = env._family_ids
    scale = jnp.asarray(env.control.max_translation)
    settle = jnp.zeros(7).at[6].set(-1.0)  # no motion, gripper open
    n = len(env.specs)
    total = settle_steps + max_steps + 1

    def start(key: jax.Array) -> tuple[Any, dict[str, Any]]:
        k_code, k_fam, k_scene, k_p, k_noise = jax.random.split(key, 5)
        code = sets[jax.random.randint(k_code, (), 0, sets.shape[0])]
        family = families[jax.random.randint(k_fam, (), 0, families.shape[0])]
        kp = jax.random.split(k_p, 4)
        params = dict(noise_std=_uniform(kp[0], noise_std), hover=_uniform(kp[1], hover),
                      transport_height=_uniform(kp[2], transport_height), speed=_uniform(kp[3], speed))
        code = env.designate(k_scene, family, code)
        state = env.reset_with_layout(k_scene, code, family)
        carry = (state, jnp.zeros(7), jnp.zeros((n, 2)), jnp.zeros(1 + n, bool), jnp.zeros((), bool))
        d0 = state.data["physics"]
        fixed = dict(code=code, family=family, params=params, layout_valid=state.data["layout_valid"],
                     mocap_pos=d0.mocap_pos, mocap_quat=d0.mocap_quat,
                     step_keys=jax.random.split(k_noise, total))
        return carry, fixed

    def body(fixed: dict[str, Any]) -> Callable:
        code, params = fixed["code"], fixed["params"]
        gains = PickPlaceGains(hover=params["hover"], transport_height=params["transport_height"])

        def nominal(s, k):
            d = s.data["physics"]
            held = s.data["latched"] >= 0
            if policy is not None:
                a = policy.act(pol_features(env.robot_state(d), env.scene_poses(d), held))
            else:
                sc = env.scene
                block = env.block_pose(d)
                place = jnp.append(env.goal_pos(d)[:2], BLOCK_HALF)
                a = pick_place_action(sc.tcp_pos(d), sc.tcp_rot(d), held, block[:3],
                                      quat_yaw(block[3:]), place, BLOCK_HALF, scale, gains)
            noise = params["noise_std"] * jax.random.normal(k, (3,))
            return jnp.clip(a.at[:3].set(a[:3] * params["speed"] + noise), -1.0, 1.0)

        # One scan body over settling and control, so the step and the labels are traced
        # (compiled) once: iteration i records state i (with the action that produced it) and
        # then steps. Frame 0 is state ``settle_steps``; the episode clock restarts there.
        def step(carry, xs):
            s, prev_a, ref_xy, moved, ended = carry
            i, k = xs
            first = i == settle_steps
            s = s.replace(data=dict(s.data, t=jnp.where(first, 0, s.data["t"])))
            d = s.data["physics"]
            ref_xy = jnp.where(first, d.xpos[env._object_bodies][:, :2], ref_xy)
            moved = jnp.where(first, jnp.zeros_like(moved), moved)
            labels, moved = lab.step_labels(env, d, s.data["latched"], code, ref_xy, moved)
            rec = _record(env, s, jnp.where(first, jnp.zeros(7), prev_a), labels)
            alive = ~ended
            a = jnp.where(i < settle_steps, settle, nominal(s, k))
            new = env.step(s, a)
            control = i >= settle_steps
            # A blow-up while settling ends the trajectory at frame 0.
            ends = jnp.where(control, new.done > 0.5, new.info["blown_up"] > 0.5)
            new = jax.tree_util.tree_map(lambda old, nw: jnp.where(ended, old, nw), s, new)
            return (new, a, ref_xy, moved, ended | ends), (rec, alive)

        return step

    return start, body


def _trajectory_length(alive: jax.Array, settle_steps: int, max_steps: int) -> jax.Array:
    """Frames of a trajectory from its per-iteration ``alive`` [..., iterations]: frame 0 always
    exists; frame j > 0 exists if the step that made it (iteration settle_steps + j - 1) ran
    before the episode ended."""
    return 1 + alive[..., settle_steps : settle_steps + max_steps].sum(-1)


@functools.lru_cache(maxsize=4)
def _program(scene_config, max_steps, settle_steps, noise_std, hover, transport_height, speed, policy_ref=None):
    start, body = _rollout(scene_config, max_steps, settle_steps, noise_std, hover, transport_height, speed, policy_ref)
    total = settle_steps + max_steps + 1

    def one(key: jax.Array) -> dict[str, Any]:
        carry, fixed = start(key)
        _, (recs, alive) = jax.lax.scan(body(fixed), carry, (jnp.arange(total), fixed.pop("step_keys")))
        recs = jax.tree_util.tree_map(lambda x: x[settle_steps:], recs)
        return dict(records=recs, length=_trajectory_length(alive, settle_steps, max_steps), **fixed)

    return jax.jit(jax.vmap(one))


# Iterations per call of the refill rollout's compiled segment: a lane whose trajectory ended
# idles until the segment ends, then takes the next trajectory (about half a segment idle per
# trajectory, against a chunk's wait for its longest trajectory).
REFILL_SEGMENT = 16


@functools.lru_cache(maxsize=4)
def _refill_program(scene_config, max_steps, settle_steps, noise_std, hover, transport_height, speed, policy_ref=None):
    """The refill rollout (``rollout="refill"``): B lanes each run one trajectory at a time.
    ``segment(lanes, keys [B], restart [B], idle [B]) -> (lanes, (records, alive, active))`` first
    starts ``keys`` in the ``restart`` lanes and idles the ``idle`` ones, then runs
    ``REFILL_SEGMENT`` iterations of every lane (records ``[iterations, B, ...]``); a lane's
    ``done`` says its trajectory is complete (its last frame recorded). ``new_lanes(keys)`` (not
    jitted: for its shapes) is what a restart puts in a lane."""
    start, body = _rollout(scene_config, max_steps, settle_steps, noise_std, hover, transport_height, speed, policy_ref)
    total = settle_steps + max_steps + 1

    def new_lane(key: jax.Array) -> dict[str, Any]:
        carry, fixed = start(key)
        return dict(carry=carry, fixed=fixed, i=jnp.zeros((), jnp.int32), done=jnp.zeros((), bool))

    def lane_step(lane: dict[str, Any]) -> tuple[dict[str, Any], tuple]:
        i, done, fixed = lane["i"], lane["done"], lane["fixed"]
        key = fixed["step_keys"][jnp.minimum(i, total - 1)]
        carry, (rec, alive) = body(fixed)(lane["carry"], (i, key))
        # Complete once the frame of its last step is recorded (or the iterations are used up).
        # A complete lane has ended (the time limit ends an episode at max_steps), so the body
        # already holds its state: no second select over the state here.
        complete = ((i >= settle_steps) & ~alive) | (i >= total - 1)
        lane = dict(carry=carry, fixed=fixed, i=jnp.where(done, i, i + 1), done=done | complete)
        return lane, (rec, alive, ~done)

    def segment(lanes, keys, restart, idle):
        lanes = where_envs(restart, jax.vmap(new_lane)(keys), lanes)
        lanes = dict(lanes, done=lanes["done"] | idle)
        return jax.lax.scan(lambda ls, _: jax.vmap(lane_step)(ls), lanes, None, length=REFILL_SEGMENT)

    return jax.vmap(new_lane), jax.jit(segment)


def trajectory_key(seed: int, index: int) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(seed), index)


# ---------------------------------------------------------------- columns
def _slug(name: str) -> str:
    return name.replace(" ", "_")


def columns(env: DatasetScene) -> list[str]:
    """The CSV header of a trajectory (one row per frame)."""
    cols = ["frame"]
    cols += [f"q{i}" for i in range(7)] + [f"dq{i}" for i in range(7)]
    cols += ["ee_x", "ee_y", "ee_z", "ee_qx", "ee_qy", "ee_qz", "ee_qw", "gripper_0", "gripper_1"]
    cols += [f"action_{a}" for a in ACTION_NAMES]
    for name in env.object_names:
        cols += [f"{_slug(name)}_{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    cols += ["task_object_grasped", "grasped_object"]
    cols += [f"two_finger_{_slug(n)}" for n in (TASK_OBJECT, *env.obstacle_names)]
    for prefix in ("dist", "contact", "contact_held", "contact_pushed", "tilt_deg", "toppled", "displaced"):
        cols += [f"{prefix}_{_slug(n)}" for n in env.obstacle_names]
    cols += ["h", "success", "failure"]
    return cols


def _wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 1:4], q[..., :1]], -1)


def table(env: DatasetScene, rec: dict[str, np.ndarray], length: int) -> list[list[str]]:
    """Rows of the CSV (``columns(env)``) from one trajectory's host records."""
    r = {k: np.asarray(v)[:length] for k, v in rec.items()}
    robot = r["robot"]
    poses = r["poses"]  # [T, n_obj, 7] (x, y, z, w, x, y, z)
    poses = np.concatenate([poses[..., :3], _wxyz_to_xyzw(poses[..., 3:])], -1).reshape(length, -1)
    names = np.asarray(env.object_names)
    grasped = np.where(r["grasped_object"] >= 0, names[np.maximum(r["grasped_object"], 0)], "none")
    col = lambda x: np.asarray(x).reshape(length, -1)
    groups = [
        ("i", np.arange(length)), ("f", robot[:, :ROBOT_TCP_POS.stop]), ("f", _wxyz_to_xyzw(robot[:, ROBOT_TCP_QUAT])),
        ("f", robot[:, ROBOT_FINGERS]),
        ("f", r["action"]), ("f", poses), ("i", r["grasped"]), ("s", grasped), ("i", r["two_finger"]),
        ("f", r["distance"]), ("i", r["contact"]), ("i", r["contact_held"]), ("i", r["contact_pushed"]),
        ("f", r["tilt"]), ("i", r["toppled"]), ("i", r["displaced"]), ("f", r["h"]), ("i", r["success"] > 0.5),
        ("i", r["failure"]),
    ]
    fmt = {"i": lambda x: str(int(x)), "f": lambda x: f"{float(x):.6g}", "s": str}
    parts = [[[fmt[kind](x) for x in row] for row in col(values)] for kind, values in groups]
    return [sum((p[t] for p in parts), []) for t in range(length)]


# ---------------------------------------------------------------- writing
def _write_text(path: Path, text: str) -> None:
    path.write_text(text)


def traj_name(index: int) -> str:
    return f"traj_{index:06d}"


def is_finished(out: Path, index: int) -> bool:
    return (out / TRAJ_DIR / traj_name(index) / "metadata.json").is_file()


def _summary(meta: dict[str, Any]) -> str:
    lines = [
        f"trajectory {meta['index']} (seed {meta['seed']}, key fold_in(PRNGKey({meta['seed']}), {meta['index']}))",
        f"layout family: {meta['layout_family']}",
        f"instruction: {meta['instruction']}",
        f"goal: {meta['goal']}",
        f"constraint: {meta['constraint']}",
        f"spawned objects: {', '.join(meta['spawned_objects'])}",
        f"task objects: {', '.join(meta['task_objects'])}",
        "initial positions (m):",
        *[f"  {n}: ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f})" for n, p in meta["initial_positions"].items()],
        "initial manipulator-obstacle distances (m):",
        *[f"  {n}: {v:.3f}" for n, v in meta["initial_distances"].items()],
        f"length: {meta['length']} frames ({meta['steps']} actions); success: {meta['success']}; "
        f"violation: {meta['violation']} ({meta['failure_frames']} failure frames, first at {meta['first_failure_frame']})",
        f"nominal: {meta['nominal'] if meta['nominal'] == 'scripted' else 'policy ' + meta['nominal']['policy']}",
        "nominal perturbation: " + ", ".join(f"{k}={v:.3f}" for k, v in meta["perturbation"].items()),
        f"cameras: {', '.join(meta['cameras']) or 'none'}; videos: {', '.join(meta['videos']) or 'none'}",
    ]
    return "\n".join(lines) + "\n"


def video_names(cameras: tuple[str, ...] | list[str], diagnostic: bool) -> list[str]:
    """The MP4 file stems under ``videos/``: each camera raw, then (``diagnostic``) with labels drawn."""
    return [*cameras, *(f"{c}{DIAGNOSTIC_SUFFIX}" for c in cameras if diagnostic)]


def diagnostic_captions(object_names: tuple[str, ...], obstacle_names: tuple[str, ...], rec: dict[str, np.ndarray],
                        length: int, designated: list[str]) -> list[list[str]]:
    """The text drawn on each diagnostic frame: step index, grasp state, manipulator-obstacle
    distances in cm (``*`` marks a designated obstacle) and the failure label."""
    out = []
    for t in range(length):
        g = int(rec["grasped_object"][t])
        lines = [f"step {t}", f"grasp: {object_names[g] if g >= 0 else 'none'}"]
        for k, o in enumerate(obstacle_names):
            mark = "*" if o in designated else ""
            lines.append(f"{mark}{o}: {100 * float(rec['distance'][t, k]):.1f} cm")
        if bool(rec["failure"][t]):
            lines.append("FAILURE")
        out.append(lines)
    return out


def start_trajectory(out: Path, config: DatasetConfig, env: DatasetScene, index: int, result: dict[str, Any],
                     views: "ViewPool | None") -> tuple[list[int], tuple[Path, Path, dict[str, Any]]]:
    """Write trajectory ``index`` (host arrays of one batch member) into its temporary directory:
    its CSV here, its videos by ``views`` (None: no cameras), whose workers render and encode
    them while the build goes on (:meth:`ViewPool.submit_videos`). Returns the indices of the
    trajectories whose videos are now done (this one's at once without cameras) and this one's
    pending part, which :func:`finish_trajectory` completes."""
    length = int(result["length"])
    rec = {k: np.asarray(v) for k, v in result["records"].items()}
    rows = table(env, rec, length)
    code = np.asarray(result["code"]) > 0.5
    designated = [n for n, c in zip(env.obstacle_names, code) if c]
    failure = rec["failure"][:length].astype(bool)
    poses0 = rec["poses"][0]
    meta = {
        "format_version": FORMAT_VERSION,
        "index": index, "seed": config.seed,
        "layout_family": LAYOUT_FAMILIES[int(result["family"])],
        "layout_valid": bool(result["layout_valid"]),
        "instruction": INSTRUCTION, "goal": GOAL,
        "task": "pick and place",
        "spawned_objects": list(env.object_names),
        "task_objects": [TASK_OBJECT, RECEPTACLE],
        "obstacles": list(env.obstacle_names),
        "distractors": list(config.distractors),
        "constraint": env.constraint_text(code.astype(np.float32)),
        "constraint_objects": designated,
        "initial_positions": {n: [float(x) for x in poses0[i, :3]] for i, n in enumerate(env.object_names)},
        "initial_distances": {n: float(rec["distance"][0, i]) for i, n in enumerate(env.obstacle_names)},
        "length": length, "steps": length - 1,
        "success": bool(np.any(rec["success"][:length] > 0.5)),
        "violation": bool(failure.any()),
        "failure_frames": int(failure.sum()),
        "first_failure_frame": int(np.argmax(failure)) if failure.any() else None,
        "blown_up": bool(np.any(rec["blown_up"][:length] > 0.5)),
        "nominal": {"policy": config.policy, "policy_sha256": config.policy_sha256} if config.policy else "scripted",
        # A trained nominal takes the action perturbations (noise, speed), not the script's own.
        "perturbation": {k: float(v) for k, v in result["params"].items()
                         if not (config.policy and k in SCRIPT_PERTURBATIONS)},
        "cameras": list(config.cameras), "size": config.size, "fps": config.fps,
        "videos": video_names(config.cameras, config.diagnostic),
        "dynamic_obstacles": config.dynamic_obstacles,
        "thresholds": {"contact_tol_m": lab.CONTACT_TOL, "topple_deg": lab.TOPPLE_DEG, "displaced_m": lab.DISPLACED_M},
    }
    final = out / TRAJ_DIR / traj_name(index)
    # This build's own name: a view worker of a killed build may still be finishing a video in
    # the old one (build() removes those).
    tmp = out / TRAJ_DIR / f"{TMP_PREFIX}{os.getpid()}-{traj_name(index)}"
    tmp.mkdir(parents=True)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns(env))
    writer.writerows(rows)
    _write_text(tmp / "data.csv", buf.getvalue())
    pending = (tmp, final, meta)
    if not config.cameras:
        return [index], pending
    states = types.SimpleNamespace(
        qpos=rec["qpos"][:length], qvel=rec["qvel"][:length],
        mocap_pos=np.broadcast_to(np.asarray(result["mocap_pos"]), (length, *np.shape(result["mocap_pos"]))),
        mocap_quat=np.broadcast_to(np.asarray(result["mocap_quat"]), (length, *np.shape(result["mocap_quat"]))))
    (tmp / "videos").mkdir()
    paths = [tmp / "videos" / f"{cam}.mp4" for cam in config.cameras]
    diagnostic = captions = None
    if config.diagnostic:
        diagnostic = [tmp / "videos" / f"{cam}{DIAGNOSTIC_SUFFIX}.mp4" for cam in config.cameras]
        captions = diagnostic_captions(env.object_names, env.obstacle_names, rec, length, designated)
    done = views.submit_videos(states, paths, config.fps, diagnostic, captions, tag=index)
    return done, pending


def finish_trajectory(pending: tuple[Path, Path, dict[str, Any]]) -> dict[str, Any]:
    """Complete a trajectory whose CSV and videos are written: its summary and metadata (last:
    they mark the directory complete), then the rename to its final name; returns the metadata."""
    tmp, final, meta = pending
    _write_text(tmp / "summary.txt", _summary(meta))
    _write_text(tmp / "metadata.json", json.dumps(meta, indent=1))
    os.replace(tmp, final)
    return meta


class TrajectoryWriter:
    """Writes a build's trajectories, their videos in the view pool's workers: the physics
    steps on while earlier trajectories render and encode. A trajectory counts once its
    directory is complete."""

    def __init__(self, out: Path, config: DatasetConfig, env: DatasetScene, views: "ViewPool | None",
                 backlog: int | None = None):
        self.out, self.config, self.env, self.views = out, config, env, views
        self.backlog = backlog  # None: overlap; else the turns' backlog (VIDEO_TURNS)
        self.pending: dict[int, tuple[Path, Path, dict[str, Any]]] = {}

    def write(self, index: int, result: dict[str, Any]) -> int:
        """Start trajectory ``index``; returns how many trajectories are now complete."""
        done, self.pending[index] = start_trajectory(self.out, self.config, self.env, index, result, self.views)
        return self._finish(done)

    def take_turn(self) -> int:
        """With turns: once the backlog is reached, wait for every video in flight (the physics
        pauses: its wait counts as waiting for view workers); returns how many trajectories that completed."""
        if self.backlog is None or len(self.pending) < self.backlog:
            return 0
        return self.drain()

    def drain(self) -> int:
        """Wait for every video in flight; returns how many trajectories that completed."""
        return self._finish(self.views.finished_videos(wait=True) if self.views is not None else [])

    def _finish(self, done: list[int]) -> int:
        for index in done:
            finish_trajectory(self.pending.pop(index))
        return len(done)


INDEX_COLUMNS = ("trajectory", "layout_family", "task", "obstacles", "constraint", "violation", "success",
                 "length", "failure_frames", "blown_up")


def write_index(out: Path, metas: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(INDEX_COLUMNS)
    for m in sorted(metas, key=lambda m: m["index"]):
        w.writerow([traj_name(m["index"]), m["layout_family"], m["task"], ";".join(m["constraint_objects"]),
                    m["constraint"], int(m["violation"]), int(m["success"]), m["length"], m["failure_frames"],
                    int(m["blown_up"])])
    outputs.write_text_atomic(out / "index.csv", buf.getvalue())


def read_metadata(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON ({err}); delete its trajectory directory to rebuild it") from None


@dataclasses.dataclass
class BuildReport:
    built: int
    skipped: int
    seconds: float  # wall time of the build's program calls and writing (compile included)
    compile_s: float  # the first program call: compile plus one chunk (or segment) of physics
    steady_built: int = 0  # trajectories written after the first program call
    steady_s: float = 0.0  # their wall time (physics, rendering, writing; no compile)
    lane_iterations: int = 0  # scan iterations the batch lanes ran (B per iteration)
    active_iterations: int = 0  # of them, iterations that recorded a trajectory's state
    physics_s: float = 0.0  # of ``seconds``, the program calls (compile included) and their transfer
    # Video jobs (ViewPool.video_seconds): render_s, draw_s, encode_s summed over the view
    # workers' jobs, wait_s this process waiting for them (part of ``seconds``).
    video_seconds: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def lane_use(self) -> float:
        """Share of the lanes' iterations that went into trajectories (1: no lane waited)."""
        return self.active_iterations / self.lane_iterations if self.lane_iterations else 0.0

    def view_worker_busy(self, workers: int) -> float:
        """Share of ``workers`` view workers' time over the build's wall time that went into
        finished video jobs (near 1: the workers are the limit; jobs in flight are not counted)."""
        work = sum(self.video_seconds.get(k, 0.0) for k in ("render_s", "draw_s", "encode_s"))
        return work / (workers * self.seconds) if workers > 0 and self.seconds > 0 else 0.0

    @property
    def steady_rate(self) -> float:
        """Trajectories/s after the compile (0 when only one chunk was built)."""
        return self.steady_built / self.steady_s if self.steady_s else 0.0


def check_config(out: Path, config: DatasetConfig) -> None:
    """Record ``config`` in ``out/dataset.json``, or check it against the one there."""
    path = out / "dataset.json"
    if path.exists():
        raw = read_metadata(path)
        raw.pop("format_version", None)
        old = DatasetConfig.from_json(raw)
        theirs = dataclasses.replace(old, trajectories=config.trajectories)
        if theirs != config:
            diff = {k: (getattr(old, k), getattr(config, k)) for k in config.as_json() if getattr(old, k) != getattr(config, k)
                    and k != "trajectories"}
            raise ValueError(f"{out} holds a dataset built with other settings {diff} (old, new); "
                             "use another --out or the same settings")
    outputs.write_text_atomic(path, json.dumps({"format_version": FORMAT_VERSION, **config.as_json()}, indent=1))


# How the view workers share the machine with the physics (``build(video_turns=...)``): "overlap"
# renders while the physics steps on; "turns" lets the physics wait whenever TURN_BACKLOG x
# workers trajectories await their videos, until they are done, so that the workers' GL and the
# physics never run at once (one GPU time-slices its GL and CUDA contexts).
VIDEO_TURNS: tuple[str, ...] = ("overlap", "turns")
TURN_BACKLOG = 4
# The view workers run at a lower CPU priority than the build's own process, whose one thread
# drives the physics (on the GPU a step whose time is flat in the width: sequential work the
# host launches): 15 workers rendering and encoding filled a 16-core host (load 17, session 24).
VIEW_WORKER_NICENESS = 10


def build(config: DatasetConfig, out: str | os.PathLike,
          progress: Callable[[dict[str, Any]], None] | None = None, workers: int = 0,
          video_turns: str = "overlap") -> BuildReport:
    """Build (or resume) the dataset in ``out``; returns what was built and skipped.

    ``workers``: view processes (:class:`~mjx_hj.envs.views.ViewPool`) that each render and
    encode one trajectory's videos while the physics steps on (0: all in this process);
    ``video_turns`` (``VIDEO_TURNS``): whether they overlap the physics or take turns with it.
    Neither is part of the dataset's identity: any choice writes the same bytes."""
    if video_turns not in VIDEO_TURNS:
        raise ValueError(f"unknown video_turns {video_turns!r}; accepted: {list(VIDEO_TURNS)}")
    out = Path(out)
    env = scene_for(config.scene_config())  # checks the family and distractor names
    out.mkdir(parents=True, exist_ok=True)
    check_config(out, config)
    (out / TRAJ_DIR).mkdir(exist_ok=True)
    for unfinished in (out / TRAJ_DIR).glob(f"{TMP_PREFIX}*"):  # an earlier build's trajectories in flight
        shutil.rmtree(unfinished, ignore_errors=True)
    views = None
    if config.cameras:
        from mjx_hj.envs.views import ViewPool

        # the videos keep the model's anti-aliasing (multisamples None), as render_rollout's do
        views = ViewPool(env.mj_model, config.cameras, config.size, config.size, workers=workers,
                         multisamples=None, niceness=VIEW_WORKER_NICENESS)
    tally = _Tally(config, progress, views)
    try:
        loop = _build_refill if config.rollout == "refill" else _build_chunked
        backlog = TURN_BACKLOG * max(views.workers, 1) if views is not None and video_turns == "turns" else None
        writer = TrajectoryWriter(out, config, env, views, backlog)
        loop(config, out, env, writer, tally)
        started = time.perf_counter()
        drained = writer.drain()
        if drained:  # the last videos, never the compile
            tally.finished(drained, started, steady=True)
    finally:
        if views is not None:
            views.close()
    metas = [read_metadata(out / TRAJ_DIR / traj_name(i) / "metadata.json") for i in range(config.trajectories)
             if is_finished(out, i)]
    write_index(out, metas)
    return tally.report()


class _Tally:
    """A build's counts and clocks, and its progress callback, for either rollout."""

    def __init__(self, config: DatasetConfig, progress: Callable[[dict[str, Any]], None] | None,
                 views: "ViewPool | None" = None):
        self.config, self.progress = config, progress
        self.views = views  # whose video_seconds the report carries
        self.built = self.skipped = self.steady_built = self.lane_iterations = self.active_iterations = 0
        self.busy = self.compile_s = self.steady_s = self.physics_s = 0.0

    def physics(self, started: float, first: bool) -> None:
        """After a program call started at ``started`` (the first one's wall time is the
        compile plus one call of physics)."""
        elapsed = time.perf_counter() - started
        self.physics_s += elapsed
        if first:
            self.compile_s = elapsed

    def finished(self, count: int, started: float, steady: bool) -> None:
        """``count`` trajectories written since ``started``; ``steady``: none of it was the compile."""
        elapsed = time.perf_counter() - started
        if steady:
            self.steady_built += count
            self.steady_s += elapsed
        self.built += count
        self.busy += elapsed
        if self.progress is not None:
            done = self.built + self.skipped
            # After the first call the rate leaves the compile out (it is paid once).
            rate = self.steady_built / self.steady_s if self.steady_s else self.built / max(self.busy, 1e-9)
            self.progress({"done": done, "of": self.config.trajectories, "built": self.built, "rate": rate,
                           "eta_s": (self.config.trajectories - done) / rate if rate else float("inf"),
                           "report": self.report()})

    def report(self) -> "BuildReport":
        return BuildReport(built=self.built, skipped=self.skipped, seconds=self.busy, compile_s=self.compile_s,
                           steady_built=self.steady_built, steady_s=self.steady_s,
                           lane_iterations=self.lane_iterations, active_iterations=self.active_iterations,
                           physics_s=self.physics_s,
                           video_seconds=dict(self.views.video_seconds) if self.views is not None else {})


def _build_chunked(config: DatasetConfig, out: Path, env: DatasetScene, writer: TrajectoryWriter,
                   tally: _Tally) -> None:
    """Chunks of ``num_envs`` consecutive trajectories, each stepped ``settle + max_steps``."""
    program = trajectory_program(config)
    B = config.num_envs
    for c in range(math.ceil(config.trajectories / B)):
        indices = [i for i in range(c * B, (c + 1) * B) if i < config.trajectories]
        todo = [i for i in indices if not is_finished(out, i)]
        tally.skipped += len(indices) - len(todo)
        if not todo:
            continue
        started = time.perf_counter()
        keys = jnp.stack([trajectory_key(config.seed, i) for i in range(c * B, (c + 1) * B)])
        result = jax.device_get(program(keys))
        first = tally.built == 0
        tally.physics(started, first)
        total = config.settle_steps + config.max_steps + 1
        tally.lane_iterations += B * total
        tally.active_iterations += int(np.minimum(np.asarray(result["length"]) + config.settle_steps, total).sum())
        written = sum(writer.write(i, jax.tree_util.tree_map(lambda x: x[i - c * B], result)) for i in todo)
        written += writer.take_turn()
        tally.finished(written, started, steady=not first)


def _build_refill(config: DatasetConfig, out: Path, env: DatasetScene, writer: TrajectoryWriter,
                  tally: _Tally) -> None:
    """``num_envs`` lanes; a lane whose trajectory is complete takes the next missing one."""
    new_lanes, segment = _refill_program(*_program_args(config))
    B = config.num_envs
    todo = [i for i in range(config.trajectories) if not is_finished(out, i)]
    tally.skipped += config.trajectories - len(todo)
    if not todo:
        return
    todo.reverse()  # pop() takes them in index order
    lane_of: list[int | None] = [None] * B  # the trajectory each lane runs
    parts: list[list[tuple[dict[str, np.ndarray], np.ndarray]]] = [[] for _ in range(B)]
    dummy = trajectory_key(config.seed, 0)
    # Shapes only (no compile of its own): the first call starts every lane (idle ones on a dummy key).
    lanes = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(new_lanes, jnp.stack([dummy] * B)))
    calls = 0
    while todo or any(t is not None for t in lane_of):
        started = time.perf_counter()
        restart = np.full(B, calls == 0)
        keys = [dummy] * B
        for b in range(B):
            if lane_of[b] is None and todo:
                lane_of[b] = todo.pop()
                keys[b], restart[b] = trajectory_key(config.seed, lane_of[b]), True
        idle = np.asarray([t is None for t in lane_of])
        lanes, (rec, alive, active) = segment(lanes, jnp.stack(keys), jnp.asarray(restart), jnp.asarray(idle))
        rec, alive, active, done = jax.device_get((rec, alive, active, lanes["done"]))
        finishing = any(done[b] and lane_of[b] is not None for b in range(B))
        # A lane's fixed part (scene code, perturbation, mocap poses) is only written with its trajectory.
        fixed = jax.device_get({k: v for k, v in lanes["fixed"].items() if k != "step_keys"}) if finishing else None
        tally.physics(started, calls == 0)
        tally.lane_iterations += active.size
        tally.active_iterations += int(active.sum())
        written = 0
        for b in range(B):
            if lane_of[b] is None:
                continue
            rows = active[:, b]
            parts[b].append(({k: v[rows, b] for k, v in rec.items()}, alive[rows, b]))
            if done[b]:
                recs = {k: np.concatenate([p[0][k] for p in parts[b]]) for k in rec}
                lane_alive = np.concatenate([p[1] for p in parts[b]])
                member = dict(records={k: v[config.settle_steps :] for k, v in recs.items()},
                              length=_trajectory_length(lane_alive, config.settle_steps, config.max_steps),
                              **jax.tree_util.tree_map(lambda x: x[b], fixed))
                written += writer.write(lane_of[b], member)
                lane_of[b], parts[b] = None, []
        written += writer.take_turn()
        tally.finished(written, started, steady=calls > 0)
        calls += 1
