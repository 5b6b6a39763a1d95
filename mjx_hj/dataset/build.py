"""Builds the safety-critical trajectory dataset: batched MJX rollouts of the perturbed scripted nominal, written per trajectory (resumable).

One trajectory: reset (a layout family, one or two designated obstacles: by default those in the
nominal's way, ``DatasetScene.designate``), ``settle_steps``
steps with the gripper open and no motion, then at most ``max_steps`` control steps of Safe
Grab's scripted pick-and-place with per-trajectory perturbations (Gaussian action noise,
approach hover height, transport height, speed), which ignores the constraint; the episode ends
early on task completion (or a physics blow-up). Physics, nominal and labels run in one jitted,
vmapped program per chunk of ``num_envs`` trajectories.

Layout of ``DIR``::

    dataset.json                 the build config (a rerun must match it; ``trajectories`` may grow)
    index.csv                    one row per trajectory (task, obstacles, violation, success, length)
    trajectories/traj_000000/    data.csv, metadata.json, summary.txt, videos/<camera>.mp4
                                 (and videos/<camera>_diagnostic.mp4: step, grasp, distances drawn)

Trajectory i depends only on ``(config, i)``: its key is ``fold_in(PRNGKey(seed), i)`` and its
chunk is always ``[i // num_envs * num_envs, ... + num_envs)`` (padded past the end), so a
rerun rebuilds exactly what is missing, bit for bit. Each trajectory directory is written under
a temporary name and renamed when complete: a crash loses at most the chunk in flight.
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
from mjx_hj.dataset.reader import DIAGNOSTIC_SUFFIX
from mjx_hj.dataset.scene import DEFAULT_DISTRACTORS, LAYOUT_FAMILIES, RECEPTACLE, TASK_OBJECT, DatasetScene, DatasetSceneConfig
from mjx_hj.envs import render
from mjx_hj.envs.manipulation import PickPlaceGains, pick_place_action, quat_yaw
from mjx_hj.envs.objects import BLOCK_HALF
from mjx_hj.envs.robot import SceneOptions

if TYPE_CHECKING:
    from mjx_hj.envs.views import ViewPool

FORMAT_VERSION = 1
INSTRUCTION = "put the red block in the goal region"
GOAL = "(In red_block goal_region)"
TRAJ_DIR = "trajectories"
ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "grip")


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

    def __post_init__(self):
        validation.integer("trajectories", self.trajectories, 1)
        validation.seed("seed", self.seed)
        validation.integer("max_steps", self.max_steps, 1)
        validation.integer("settle_steps", self.settle_steps, 0)
        validation.integer("num_envs", self.num_envs, 1)
        validation.integer("solver_iterations", self.solver_iterations, 1)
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


def trajectory_program(config: DatasetConfig) -> Callable[[jax.Array], dict[str, Any]]:
    """The jitted, vmapped rollout: keys [B] -> per-trajectory records (time axis T+1)."""
    return _program(config.scene_config(), config.max_steps, config.settle_steps, config.noise_std,
                    config.hover, config.transport_height, config.speed)


@functools.lru_cache(maxsize=4)
def _program(scene_config, max_steps, settle_steps, noise_std, hover, transport_height, speed):
    env = scene_for(scene_config)
    sets = env._sets
    families = env._family_ids
    scale = jnp.asarray(env.control.max_translation)

    def one(key: jax.Array) -> dict[str, Any]:
        k_code, k_fam, k_scene, k_p, k_noise = jax.random.split(key, 5)
        code = sets[jax.random.randint(k_code, (), 0, sets.shape[0])]
        family = families[jax.random.randint(k_fam, (), 0, families.shape[0])]
        kp = jax.random.split(k_p, 4)
        params = dict(noise_std=_uniform(kp[0], noise_std), hover=_uniform(kp[1], hover),
                      transport_height=_uniform(kp[2], transport_height), speed=_uniform(kp[3], speed))
        gains = PickPlaceGains(hover=params["hover"], transport_height=params["transport_height"])
        code = env.designate(k_scene, family, code)
        state = env.reset_with_layout(k_scene, code, family)
        settle = jnp.zeros(7).at[6].set(-1.0)  # no motion, gripper open
        n = len(env.specs)

        def nominal(s, k):
            d = s.data["physics"]
            sc = env.scene
            block = env.block_pose(d)
            place = jnp.append(env.goal_pos(d)[:2], BLOCK_HALF)
            a = pick_place_action(sc.tcp_pos(d), sc.tcp_rot(d), s.data["latched"] >= 0, block[:3],
                                  quat_yaw(block[3:]), place, BLOCK_HALF, scale, gains)
            noise = params["noise_std"] * jax.random.normal(k, (3,))
            return jnp.clip(a.at[:3].set(a[:3] * params["speed"] + noise), -1.0, 1.0)

        # One scan over settling and control, so the step and the labels are traced (compiled)
        # once: iteration i records state i (with the action that produced it) and then steps.
        # Frame 0 is state ``settle_steps``; the episode clock restarts there.
        def body(carry, xs):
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

        total = settle_steps + max_steps + 1
        carry = (state, jnp.zeros(7), jnp.zeros((n, 2)), jnp.zeros(1 + n, bool), jnp.zeros((), bool))
        xs = (jnp.arange(total), jax.random.split(k_noise, total))
        _, (recs, alive) = jax.lax.scan(body, carry, xs)
        recs = jax.tree_util.tree_map(lambda x: x[settle_steps:], recs)
        # Frame 0 always exists; frame j > 0 exists if the step that made it (iteration
        # settle_steps + j - 1) ran before the episode ended.
        length = 1 + jnp.sum(alive[settle_steps : settle_steps + max_steps])
        d0 = state.data["physics"]
        return dict(records=recs, length=length, code=code, family=family, params=params,
                    layout_valid=state.data["layout_valid"], mocap_pos=d0.mocap_pos, mocap_quat=d0.mocap_quat)

    return jax.jit(jax.vmap(one))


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
        ("i", np.arange(length)), ("f", robot[:, :17]), ("f", _wxyz_to_xyzw(robot[:, 17:21])), ("f", robot[:, 21:23]),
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
        f"nominal perturbation: " + ", ".join(f"{k}={v:.3f}" for k, v in meta["perturbation"].items()),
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


def diagnostic_frames(frames: np.ndarray, captions: list[list[str]]) -> np.ndarray:
    """``frames`` [T, H, W, 3] with ``captions[t]`` drawn on frame t (the diagnostic video)."""
    from mjx_hj.envs.video import overlay_text

    return overlay_text(frames, captions)


def write_trajectory(out: Path, config: DatasetConfig, env: DatasetScene, index: int, result: dict[str, Any],
                     views: "ViewPool | None") -> dict[str, Any]:
    """Write trajectory ``index`` (host arrays of one batch member) atomically; returns its metadata.
    ``views`` renders the config's cameras (None: no cameras)."""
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
        "perturbation": {k: float(v) for k, v in result["params"].items()},
        "cameras": list(config.cameras), "size": config.size, "fps": config.fps,
        "videos": video_names(config.cameras, config.diagnostic),
        "dynamic_obstacles": config.dynamic_obstacles,
        "thresholds": {"contact_tol_m": lab.CONTACT_TOL, "topple_deg": lab.TOPPLE_DEG, "displaced_m": lab.DISPLACED_M},
    }
    final = out / TRAJ_DIR / traj_name(index)
    tmp = out / TRAJ_DIR / f".tmp-{traj_name(index)}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns(env))
    writer.writerows(rows)
    _write_text(tmp / "data.csv", buf.getvalue())
    if config.cameras:
        from mjx_hj.envs.video import write_mp4

        states = types.SimpleNamespace(
            qpos=rec["qpos"][:length], qvel=rec["qvel"][:length],
            mocap_pos=np.broadcast_to(np.asarray(result["mocap_pos"]), (length, *np.shape(result["mocap_pos"]))),
            mocap_quat=np.broadcast_to(np.asarray(result["mocap_quat"]), (length, *np.shape(result["mocap_quat"]))))
        (tmp / "videos").mkdir()
        captions = (diagnostic_captions(env.object_names, env.obstacle_names, rec, length, designated)
                    if config.diagnostic else None)
        every_view = views.render(states)  # [T, cameras, H, W, 3], all cameras in one pass
        for k, cam in enumerate(config.cameras):
            frames = every_view[:, k]
            write_mp4(frames, tmp / "videos" / f"{cam}.mp4", fps=config.fps)
            if captions is not None:
                write_mp4(diagnostic_frames(frames, captions), tmp / "videos" / f"{cam}{DIAGNOSTIC_SUFFIX}.mp4", fps=config.fps)
    _write_text(tmp / "summary.txt", _summary(meta))
    _write_text(tmp / "metadata.json", json.dumps(meta, indent=1))  # last: marks the directory complete
    os.replace(tmp, final)
    return meta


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
    seconds: float  # wall time of the built chunks (compile included)
    compile_s: float  # the first built chunk's program call: compile plus one chunk of physics
    steady_built: int = 0  # trajectories of the chunks after the first built one
    steady_s: float = 0.0  # their wall time (physics, rendering, writing; no compile)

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


def build(config: DatasetConfig, out: str | os.PathLike,
          progress: Callable[[dict[str, Any]], None] | None = None, workers: int = 0) -> BuildReport:
    """Build (or resume) the dataset in ``out``; returns what was built and skipped.

    ``workers``: render processes for the videos (:class:`~mjx_hj.envs.views.ViewPool`; 0 draws
    in this process). Not part of the dataset's identity: any count writes the same bytes."""
    out = Path(out)
    env = scene_for(config.scene_config())  # checks the family and distractor names
    out.mkdir(parents=True, exist_ok=True)
    check_config(out, config)
    (out / TRAJ_DIR).mkdir(exist_ok=True)
    views = None
    if config.cameras:
        from mjx_hj.envs.views import ViewPool

        # the videos keep the model's anti-aliasing (multisamples None), as render_rollout's do
        views = ViewPool(env.mj_model, config.cameras, config.size, config.size, workers=workers, multisamples=None)
    program = trajectory_program(config)
    B = config.num_envs
    chunks = math.ceil(config.trajectories / B)
    built = skipped = steady_built = 0
    busy = compile_s = steady_s = 0.0
    try:
        for c in range(chunks):
            indices = [i for i in range(c * B, (c + 1) * B) if i < config.trajectories]
            todo = [i for i in indices if not is_finished(out, i)]
            skipped += len(indices) - len(todo)
            if not todo:
                continue
            start = time.perf_counter()
            keys = jnp.stack([trajectory_key(config.seed, i) for i in range(c * B, (c + 1) * B)])
            result = jax.device_get(program(keys))
            if built == 0:
                compile_s = time.perf_counter() - start
            for i in todo:
                member = jax.tree_util.tree_map(lambda x: x[i - c * B], result)
                write_trajectory(out, config, env, i, member, views)
            if built:
                steady_built += len(todo)
                steady_s += time.perf_counter() - start
            built += len(todo)
            busy += time.perf_counter() - start
            if progress is not None:
                done = built + skipped
                # After the first chunk the rate leaves the compile out (it is paid once).
                rate = steady_built / steady_s if steady_s else built / busy
                progress({"done": done, "of": config.trajectories, "built": built, "rate": rate,
                          "eta_s": (config.trajectories - done) / rate if rate else float("inf")})
    finally:
        if views is not None:
            views.close()
    metas = [read_metadata(out / TRAJ_DIR / traj_name(i) / "metadata.json") for i in range(config.trajectories)
             if is_finished(out, i)]
    write_index(out, metas)
    return BuildReport(built=built, skipped=skipped, seconds=busy, compile_s=compile_s,
                       steady_built=steady_built, steady_s=steady_s)
