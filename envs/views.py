"""Camera views of batches of MJX states over a pool of GL processes; the arm-in-frame check."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import multiprocessing.connection
import os
import pickle
import subprocess
import sys
import time
import traceback
import weakref
from collections.abc import Sequence
from multiprocessing import shared_memory
from typing import Any

import mujoco
import numpy as np

from mjx_hj import validation
from mjx_hj.envs import render
from mjx_hj.hardware import cpu_count

# GL contexts do not survive fork, so workers are fresh interpreters. They are started as
# subprocesses (not multiprocessing's spawn, which re-runs the caller's main script in each
# worker and so fails in scripts without an ``if __name__ == "__main__"`` guard) and talk to
# the pool over a socket pair, as multiprocessing's own Pipe does.
_WORKER_CODE = ("import json, sys; sys.path[:] = json.loads(sys.argv[2]); "
                "from mjx_hj.envs.views import _worker_main; _worker_main(int(sys.argv[1]))")
DEFAULT_SIZE = 224  # encoder input; videos use 256
MAX_IMAGE_SIZE = 8192
# States per message to a worker, at most: small enough to balance the load between workers
# on a shared machine, large enough that messages cost nothing next to drawing.
MAX_CHUNK = 64
# The shared image buffer takes at most this, and half of the free room in /dev/shm (a
# container's /dev/shm may be 64 MB; writing past it kills a worker with SIGBUS): a larger
# batch renders in rounds.
MAX_BUFFER_BYTES = 1 << 30
SHM_DIR = "/dev/shm"
START_TIMEOUT_S = 600.0  # a worker imports mjx_hj (jax) and makes its GL context
STOP_TIMEOUT_S = 10.0
# How the NVIDIA driver's GL waits for the GPU (each frame's read-back) in a worker, unless the
# environment says otherwise: its default sched_yield loop spins a core; usleep does not. 15
# workers rendering six views at 256 px on an H200 host: the same 2,700 frames/s, 26% less CPU
# (session 24), CPU that a dataset build's encoders and physics driver need. Mesa ignores it.
WORKER_ENVIRONMENT = {"__GL_YIELD": "USLEEP"}


# ---- the arm in a camera's frame ------------------------------------------------------------

ROBOT_ROOT_BODY = "link0"  # the Panda's base body: every robot geom hangs below it
# A geom is drawn by mujoco's default visual options when its group is below 3 (groups 0-2).
_DRAWN_GROUPS = 3
_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


def robot_geoms(model: mujoco.MjModel) -> np.ndarray:
    """Ids of the drawn geoms of the robot: every body below ``link0`` (hand attachments such as
    Safe Wipe's pad included; a block the gripper holds is its own body, not included)."""
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, ROBOT_ROOT_BODY)
    if root < 0:
        raise ValueError(f"the model has no body {ROBOT_ROOT_BODY!r}: not a Panda task scene")
    on_robot = model.body_rootid[model.geom_bodyid] == root
    drawn = (model.geom_group < _DRAWN_GROUPS) & (model.geom_rgba[:, 3] > 0)
    return np.flatnonzero(on_robot & drawn)


def arm_points(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """World positions ``[8 G, 3]`` of the corners of the robot geoms' bounding boxes
    (``model.geom_aabb``, in each geom's frame): if they are in frame, the whole arm is."""
    geoms = robot_geoms(model)
    aabb = model.geom_aabb[geoms]  # [G, 6]: centre, half-sizes
    local = aabb[:, None, :3] + _BOX_CORNERS[None] * aabb[:, None, 3:]
    rotation = data.geom_xmat[geoms].reshape(-1, 3, 3)
    world = np.einsum("gij,gkj->gki", rotation, local) + data.geom_xpos[geoms][:, None]
    return world.reshape(-1, 3)


def project_points(
    model: mujoco.MjModel, data: mujoco.MjData, camera: str | int, points: np.ndarray,
    height: int, width: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``[n, 2]`` (x right, y down, from the image's top-left corner) and
    depths ``[n]`` (metres along the view axis; <= 0 is behind the camera) of world ``points``
    in a ``height`` x ``width`` image of ``camera``, as mujoco draws it: the camera looks
    along its -z axis, ``fovy`` is the vertical field of view, pixels are square.
    ``data`` must be forwarded (``cam_xpos`` / ``cam_xmat`` current)."""
    cam = render.camera_id(model, camera)
    if cam < 0:
        raise ValueError("the free camera (-1) has no fixed pose to project through")
    relative = (np.asarray(points, float) - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(3, 3)
    depth = -relative[:, 2]
    focal = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = 0.5 * width + focal * relative[:, 0] / depth
        y = 0.5 * height - focal * relative[:, 1] / depth
    return np.stack([x, y], axis=1), depth


def arm_in_view(
    model: mujoco.MjModel, data: mujoco.MjData, camera: str | int = render.AGENT_VIEW,
    height: int = DEFAULT_SIZE, width: int = DEFAULT_SIZE,
) -> float:
    """Fraction of the arm's bounding points (:func:`arm_points`) inside ``camera``'s image:
    1.0 means the whole arm is in frame. ``data`` must be forwarded."""
    pixels, depth = project_points(model, data, camera, arm_points(model, data), height, width)
    inside = ((depth > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= width)
              & (pixels[:, 1] >= 0) & (pixels[:, 1] <= height))
    return float(np.mean(inside))


# ---- where each task's tool-centre point goes -----------------------------------------------

WORKSPACE_MARGIN = 0.10  # m around a task's sampled layout: a filter's detours around obstacles
WORKSPACE_FLOOR = 0.02  # m: the lowest TCP height (the fingertips at the table)
ABOVE_HOME = 0.05  # m: the highest TCP height is the home posture's (where episodes start) + this
MAX_YAW = np.pi / 2  # gripper yaw about the vertical: the parallel jaw is symmetric beyond it
MAX_TILT = 0.3  # rad away from pointing down, for tasks whose action rotates the gripper


@dataclasses.dataclass(frozen=True)
class Workspace:
    """An axis-aligned box of TCP positions (world, m) and how the gripper may be turned."""

    low: np.ndarray
    high: np.ndarray
    rotates: bool  # the action rotates the gripper (7-D); else it points straight down


def tcp_workspace(env: Any) -> Workspace:
    """The box the TCP of ``env`` (a Panda task) visits: the task's layout ranges (block,
    goal, patch or block region, from its config) plus :data:`WORKSPACE_MARGIN` in x and y,
    from the table (:data:`WORKSPACE_FLOOR`) to above the home posture (:data:`ABOVE_HOME`)."""
    from mjx_hj.envs.safe_grab import SafeGrab
    from mjx_hj.envs.safe_wipe import SafeWipe
    from mjx_hj.envs.stack_blocks import StackBlocks

    c = env.config
    if isinstance(env, SafeGrab):
        x = (min(c.block_x[0], c.goal_x[0]), max(c.block_x[1], c.goal_x[1]))
        y = (min(c.block_y[0], c.goal_y[0]), max(c.block_y[1], c.goal_y[1]))
    elif isinstance(env, SafeWipe):
        rim = (c.dirt_grid - 1) / 2 * c.dirt_spacing
        x = (c.patch_x[0] - rim, c.patch_x[1] + rim)
        y = (c.patch_y[0] - rim, c.patch_y[1] + rim)
    elif isinstance(env, StackBlocks):
        x, y = c.region_x, c.region_y
    else:
        raise ValueError(f"no TCP workspace for {env.name}: only the Panda tasks have one")
    from mjx_hj.envs.robot import HOME_QPOS

    model, scene = env.mj_model, env.scene
    home = mujoco.MjData(model)
    home.qpos[scene.arm_qpos_adr] = HOME_QPOS
    mujoco.mj_kinematics(model, home)
    top = float(home.site_xpos[scene.tcp_site][2]) + ABOVE_HOME
    m = WORKSPACE_MARGIN
    low = np.array([x[0] - m, y[0] - m, WORKSPACE_FLOOR])
    high = np.array([x[1] + m, y[1] + m, top])
    return Workspace(low, high, rotates=env.action_size == 7)


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


IK_ITERATIONS = 300
IK_POSITION_TOL = 2e-3  # m
IK_ROTATION_TOL = 2e-2  # rad


def solve_tcp_pose(
    env: Any, data: mujoco.MjData, position: np.ndarray, rotation: np.ndarray,
) -> bool:
    """Move the arm of ``data`` from home to the TCP pose (``position``, ``rotation``) by the
    tasks' own IK law (damped least squares with a pull to home in the null space, as
    ``PandaScene.ik_joint_targets``), iterated on the CPU so no jit is needed; True when it
    got within :data:`IK_POSITION_TOL` / :data:`IK_ROTATION_TOL`. Starting from home and
    pulling towards it keeps the postures the tasks' controller reaches."""
    from mjx_hj.envs.robot import HOME_QPOS

    model, scene = env.mj_model, env.scene
    home = np.asarray(HOME_QPOS, float)
    low, high = scene.arm_ranges[:, 0] + 0.01, scene.arm_ranges[:, 1] - 0.01
    damping = env.control.ik_damping
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    data.qpos[scene.arm_qpos_adr] = home
    for _ in range(IK_ITERATIONS):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        tcp = data.site_xpos[scene.tcp_site]
        current = data.site_xmat[scene.tcp_site].reshape(3, 3)
        position_error = position - tcp
        rotation_error = 0.5 * np.sum(np.cross(current.T, rotation.T), axis=0)
        if (np.linalg.norm(position_error) < IK_POSITION_TOL
                and np.linalg.norm(rotation_error) < IK_ROTATION_TOL):
            return True
        mujoco.mj_jacSite(model, data, jacp, jacr, scene.tcp_site)
        jac = np.concatenate([jacp, jacr])[:, scene.arm_dof_adr]
        # Steps no longer than the tasks' per-step limits (5 cm, 0.5 rad), as a rollout moves.
        error = np.concatenate([np.clip(position_error, -0.05, 0.05),
                                np.clip(rotation_error, -0.5, 0.5)])
        inverse = np.linalg.inv(jac @ jac.T + damping**2 * np.eye(6))
        q = data.qpos[scene.arm_qpos_adr]
        dq = jac.T @ inverse @ error + (np.eye(7) - jac.T @ inverse @ jac) @ (0.1 * (home - q))
        data.qpos[scene.arm_qpos_adr] = np.clip(q + dq, low, high)
    return False


@dataclasses.dataclass(frozen=True)
class ReachableStates:
    """Arm postures over a task's workspace: ``qpos [N, nq]`` of the reached TCP targets."""

    qpos: np.ndarray
    targets: np.ndarray  # [N, 3] the TCP positions reached
    tried: int  # targets drawn; the others were out of the arm's reach (or IK's)


def reachable_states(env: Any, count: int, seed: int = 0) -> ReachableStates:
    """``count`` arm postures whose TCP lies in :func:`tcp_workspace`: uniform TCP targets with
    the gripper pointing down, turned by a uniform yaw in +-:data:`MAX_YAW` and, for tasks
    whose action rotates the gripper, tilted up to :data:`MAX_TILT`; fingers uniformly open.
    Targets the IK does not reach are redrawn (up to ``10 count`` draws)."""
    from mjx_hj.envs.manipulation import DOWN
    from mjx_hj.envs.robot import FINGER_OPEN

    validation.integer("count", count, 1)
    workspace = tcp_workspace(env)
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(env.mj_model)
    qpos, targets, tried = [], [], 0
    while len(qpos) < count and tried < 10 * count:
        tried += 1
        position = rng.uniform(workspace.low, workspace.high)
        rotation = _rotation_z(rng.uniform(-MAX_YAW, MAX_YAW)) @ np.asarray(DOWN, float)
        if workspace.rotates:
            axis = np.append(rng.normal(size=2), 0.0)
            rotation = _rotation_about(axis, rng.uniform(0.0, MAX_TILT)) @ rotation
        data.qpos[env.scene.finger_qpos_adr] = rng.uniform(0.0, FINGER_OPEN, 2)
        if solve_tcp_pose(env, data, position, rotation):
            qpos.append(data.qpos.copy())
            targets.append(position)
    if len(qpos) < count:
        raise ValueError(f"the IK reached only {len(qpos)} of {tried} TCP targets in the "
                         f"workspace of {env.name}; is the box out of reach?")
    return ReachableStates(np.stack(qpos), np.stack(targets), tried)


# ---- many views of many states ---------------------------------------------------------------

def model_of(model_or_env: Any) -> mujoco.MjModel:
    """The MjModel itself, or an env's ``mj_model``."""
    if isinstance(model_or_env, mujoco.MjModel):
        return model_or_env
    model = model_or_env.mj_model
    if model is None:
        raise ValueError(f"{model_or_env.name} has no MuJoCo model to render")
    return model


def physics_states(states: Any) -> Any:
    """The mjx.Data of env States (MJX tasks keep it under ``data["physics"]``); mjx.Data,
    MjData or sequences of them pass through."""
    from mjx_hj.envs.base import State

    if isinstance(states, (list, tuple)):
        return [physics_states(s) for s in states]
    if isinstance(states, State):
        data = states.data
        return data["physics"] if isinstance(data, dict) else data
    return states


def camera_ids(model: mujoco.MjModel, cameras: Sequence[str | int]) -> tuple[int, ...]:
    """Ids of ``cameras``; an unknown name raises ValueError listing the model's cameras."""
    if isinstance(cameras, str):
        cameras = (cameras,)
    if not cameras:
        raise ValueError(f"no cameras given; the model's cameras are {render.camera_names(model)}")
    return tuple(render.camera_id(model, c) for c in cameras)


def _check_size(height: int, width: int) -> tuple[int, int]:
    return (validation.integer("height", height, 1, MAX_IMAGE_SIZE),
            validation.integer("width", width, 1, MAX_IMAGE_SIZE))


def _check_workers(workers: int | None) -> int:
    """Worker processes: None means one per core; 0 draws in this process."""
    return cpu_count() if workers is None else validation.integer("workers", workers, 0)


def _worker_main(fd: int) -> None:
    """One worker: its own MjModel and GL context (made by drawing one frame at once), kept
    for every chunk of states it is sent over the connection ``fd``."""
    conn = multiprocessing.connection.Connection(fd)
    renderer, buffers = None, {}
    try:
        try:
            _, model_bytes, cameras, height, width, multisamples, niceness = conn.recv()
            if niceness:
                os.nice(niceness)
            model = pickle.loads(model_bytes)
            renderer = render.StateRenderer(multisamples=multisamples)
            render.require_renderer()
            home = mujoco.MjData(model)
            fields = {k: np.asarray(getattr(home, k))[None] for k in render.STATE_FIELDS}
            renderer.render_fields(model, fields, cameras, height, width)
        except EOFError:  # the pool went away
            return
        except Exception as err:  # noqa: BLE001  reported to the pool, which raises it
            conn.send(("error", _describe(err)))
            return
        conn.send(("ready", os.getpid()))
        while True:
            try:
                message = conn.recv()
            except EOFError:
                return
            if message[0] == "stop":
                return
            if message[0] == "videos":
                _, fields, paths, fps, diagnostic_paths, captions = message
                try:
                    seconds = _write_videos(renderer, model, fields, cameras, height, width, paths, fps,
                                            diagnostic_paths, captions)
                except Exception as err:  # noqa: BLE001
                    conn.send(("error", _describe(err)))
                    return
                conn.send(("done", seconds))
                continue
            _, name, capacity, start, fields = message
            try:
                if name not in buffers:
                    for old in buffers.values():
                        old.close()
                    buffers = {name: _attach(name)}
                _render_chunk(renderer, model, buffers[name], capacity, start, fields, cameras,
                              height, width)
            except Exception as err:  # noqa: BLE001
                conn.send(("error", _describe(err)))
                return
            conn.send(("done", start))
    finally:
        if renderer is not None:
            renderer.close()
        for buffer in buffers.values():
            buffer.close()
        conn.close()


def _write_videos(renderer: render.StateRenderer, model: mujoco.MjModel, fields: dict[str, np.ndarray],
                  cameras: tuple[int, ...], height: int, width: int, paths: list[str], fps: float,
                  diagnostic_paths: list[str] | None, captions: Any) -> dict[str, float]:
    """One video job, in a worker or in the pool's own process: render the states' views, then
    ``video.write_camera_videos``; returns its seconds (render_s, draw_s, encode_s)."""
    from mjx_hj.envs.video import write_camera_videos

    start = time.perf_counter()
    frames = renderer.render_fields(model, fields, cameras, height, width)
    return {"render_s": time.perf_counter() - start,
            **write_camera_videos(frames, paths, fps, diagnostic_paths, captions)}


def buffer_states(frame_bytes: int) -> int:
    """States whose views (``frame_bytes`` each) one round of a pool puts in shared memory:
    within :data:`MAX_BUFFER_BYTES` and half of the free room in :data:`SHM_DIR`, at least 1."""
    limit = MAX_BUFFER_BYTES
    try:
        room = os.statvfs(SHM_DIR)
        limit = min(limit, room.f_bavail * room.f_frsize // 2)
    except OSError:  # no /dev/shm (not Linux): the limit alone
        pass
    return max(1, limit // frame_bytes)


def _attach(name: str) -> shared_memory.SharedMemory:
    """The pool's image buffer, attached without this process's resource tracker claiming it:
    before Python 3.13 attaching registers the buffer, and the worker's own tracker would then
    unlink it when the worker exits (the pool owns and unlinks it)."""
    if sys.version_info >= (3, 13):
        return shared_memory.SharedMemory(name=name, track=False)
    from multiprocessing import resource_tracker

    buffer = shared_memory.SharedMemory(name=name)
    resource_tracker.unregister(buffer._name, "shared_memory")  # noqa: SLF001
    return buffer


def _render_chunk(renderer: render.StateRenderer, model: mujoco.MjModel,
                  buffer: shared_memory.SharedMemory, capacity: int, start: int,
                  fields: dict[str, np.ndarray], cameras: tuple[int, ...], height: int,
                  width: int) -> None:
    """Draw a chunk of states into rows ``start:`` of the shared image buffer."""
    images = np.ndarray((capacity, len(cameras), height, width, 3), np.uint8, buffer=buffer.buf)
    count = len(fields["qpos"])
    renderer.render_fields(model, fields, cameras, height, width, out=images[start:start + count])


def _describe(err: BaseException) -> tuple[str, str, str]:
    return type(err).__name__, str(err), traceback.format_exc()


class ViewWorkerError(RuntimeError):
    """A view worker failed or died; the message carries its error and traceback."""


def _raise_worker_error(index: int, report: tuple[str, str, str]) -> None:
    kind, message, trace = report
    if kind == render.RendererUnavailableError.__name__:
        raise render.RendererUnavailableError(message)  # one line from mjx-hj, as in-process
    raise ViewWorkerError(f"view worker {index} failed: {kind}: {message}\n{trace}")


@dataclasses.dataclass
class _Workers:
    """What closing a pool must release; kept apart from the pool so a finalizer can run
    without it."""

    processes: list = dataclasses.field(default_factory=list)
    connections: list = dataclasses.field(default_factory=list)
    buffer: shared_memory.SharedMemory | None = None

    def close(self) -> None:
        for conn in self.connections:
            try:
                conn.send(("stop",))
            except (OSError, ValueError):  # a worker that died already
                pass
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for process in self.processes:
            try:
                process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.terminate()
                try:
                    process.wait(STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
        for conn in self.connections:
            conn.close()
        self.processes.clear()
        self.connections.clear()
        if self.buffer is not None:
            self.buffer.close()
            self.buffer.unlink()
            self.buffer = None


class ViewPool:
    """Renders V cameras of B states into uint8 ``[B, V, H, W, 3]``, over ``workers`` processes
    (default: one per core; 0 draws in this process). Each worker loads the model from its
    bytes, makes one GL context and keeps both for every call; states go out in chunks (at
    most :data:`MAX_CHUNK`) to whichever worker is free, and images come back through one
    shared-memory buffer. The same state gives the same bytes whatever the worker count.
    ``multisamples`` is the anti-aliasing (default :data:`render.VIEW_MULTISAMPLES`, off: it
    made CPU frames 2-2.5x dearer; ``None`` keeps the model's 4x, as videos have). ``niceness``
    lowers the workers' CPU priority (``os.nice``), for callers whose own process is the
    critical path (a dataset build's physics driver).

    A context manager: :meth:`close` (or leaving the ``with`` block, or a failed call) stops
    the workers and frees the buffer; a pool dropped without closing is closed when it is
    garbage-collected or at exit.
    """

    def __init__(
        self,
        model_or_env: Any,
        cameras: Sequence[str | int] = render.FILTER_VIEWS,
        height: int = DEFAULT_SIZE,
        width: int = DEFAULT_SIZE,
        workers: int | None = None,
        multisamples: int | None = render.VIEW_MULTISAMPLES,
        niceness: int = 0,
    ) -> None:
        self.model = model_of(model_or_env)
        self.cameras = camera_ids(self.model, cameras)
        self.camera_names = tuple(render.camera_names(self.model)[c] for c in self.cameras)
        self.height, self.width = _check_size(height, width)
        self.workers = _check_workers(workers)
        self.multisamples = multisamples
        self.niceness = validation.integer("niceness", niceness, 0, 19)
        self.start_s = 0.0  # seconds the workers took to start (import, GL context, first frame)
        self._local: render.StateRenderer | None = None
        self._workers = _Workers()
        self._video_jobs: dict[int, Any] = {}  # worker index -> tag of the video job it runs
        self._videos_done: list[Any] = []  # tags finished but not yet reported
        # Video jobs' seconds: render_s, draw_s, encode_s summed over the workers' jobs, and
        # wait_s, this process waiting for a free worker or for the last jobs.
        self.video_seconds = dict.fromkeys(("render_s", "draw_s", "encode_s", "wait_s"), 0.0)
        self._finalizer = weakref.finalize(self, self._workers.close)
        render.require_renderer()  # fail in this process first, with what to install
        if self.workers == 0:
            self._local = render.StateRenderer(multisamples=multisamples)
        else:
            self._start()

    def _start(self) -> None:
        start = time.perf_counter()
        init = ("init", pickle.dumps(self.model), self.cameras, self.height, self.width,
                self.multisamples, self.niceness)
        try:
            for _ in range(self.workers):
                self._spawn(init)
            waiting = dict(enumerate(self._workers.connections))
            deadline = time.monotonic() + START_TIMEOUT_S
            while waiting:
                ready = multiprocessing.connection.wait(
                    list(waiting.values()), max(0.0, deadline - time.monotonic()))
                if not ready:
                    raise ViewWorkerError(f"{len(waiting)} view worker(s) did not start within "
                                          f"{START_TIMEOUT_S:.0f} s")
                for index in [i for i, c in waiting.items() if c in ready]:
                    kind, payload = self._receive(index)
                    if kind == "error":
                        _raise_worker_error(index, payload)
                    del waiting[index]
        except BaseException:
            self.close()  # no worker outlives a failed start
            raise
        self.start_s = time.perf_counter() - start

    def _spawn(self, init: tuple) -> None:
        """Start one worker on its end of a socket pair and send it the model and settings."""
        parent_end, child_end = multiprocessing.Pipe()  # a socket pair
        try:
            process = subprocess.Popen(
                [sys.executable, "-c", _WORKER_CODE, str(child_end.fileno()),
                 json.dumps(sys.path)],
                env={**WORKER_ENVIRONMENT, **os.environ},
                pass_fds=(child_end.fileno(),), stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL)  # stdout stays clean for --json; stderr shows
        except BaseException:
            parent_end.close()
            raise
        finally:
            child_end.close()
        self._workers.processes.append(process)
        self._workers.connections.append(parent_end)
        self._send(len(self._workers.connections) - 1, init)

    def _send(self, index: int, message: tuple) -> None:
        try:
            self._workers.connections[index].send(message)
        except OSError:  # a broken pipe: the worker is gone
            raise self._exited(index) from None

    def _exited(self, index: int) -> ViewWorkerError:
        process = self._workers.processes[index]
        try:
            code = process.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            code = None
        return ViewWorkerError(f"view worker {index} (pid {process.pid}) exited "
                               f"(exit code {code})")

    def _receive(self, index: int) -> tuple[str, Any]:
        try:
            return self._workers.connections[index].recv()
        except (EOFError, OSError):
            raise self._exited(index) from None

    def _buffer(self, count: int) -> shared_memory.SharedMemory:
        """The shared image buffer, grown to hold ``count`` states' views if it is smaller."""
        frame_bytes = len(self.cameras) * self.height * self.width * 3
        buffer = self._workers.buffer
        if buffer is None or buffer.size < count * frame_bytes:
            if buffer is not None:
                buffer.close()
                buffer.unlink()
                self._workers.buffer = None
            buffer = shared_memory.SharedMemory(create=True, size=count * frame_bytes)
            self._workers.buffer = buffer
        return buffer

    @property
    def closed(self) -> bool:
        return self._local is None and not self._workers.processes

    def render(self, states: Any) -> np.ndarray:
        """Images uint8 ``[B, V, H, W, 3]`` of a batch of B states: an env State or mjx.Data
        with a leading batch axis, or a list of single states. The state fields
        (``render.STATE_FIELDS``) move to the host once. Raises ValueError for states whose
        shapes do not fit the model, :class:`ViewWorkerError` (after closing the pool) when a
        worker fails."""
        if self.closed:
            raise ValueError("this ViewPool is closed")
        if self._video_jobs:
            raise RuntimeError(f"{len(self._video_jobs)} video job(s) are in flight in this pool; "
                               "collect them (finished_videos(wait=True)) before render()")
        fields = render.host_state_fields(self.model, physics_states(states))
        if self._local is not None:
            return self._local.render_fields(self.model, fields, self.cameras, self.height,
                                             self.width)
        try:
            return self._render_in_workers(fields)
        except BaseException:
            self.close()
            raise

    def _render_in_workers(self, fields: dict[str, np.ndarray]) -> np.ndarray:
        """Render in rounds of as many states as the shared buffer may hold (see
        :func:`buffer_states`), each round's chunks going to whichever worker is free."""
        count = len(fields["qpos"])
        frame_shape = (len(self.cameras), self.height, self.width, 3)
        rows = min(count, buffer_states(int(np.prod(frame_shape))))
        buffer = self._buffer(rows)
        out = np.empty((count, *frame_shape), np.uint8)
        for first in range(0, count, rows):
            last = min(count, first + rows)
            self._render_round(fields, first, last, buffer, rows)
            images = np.ndarray((rows, *frame_shape), np.uint8, buffer=buffer.buf)
            out[first:last] = images[:last - first]
            del images  # the buffer cannot close while a view of it lives
        return out

    def _render_round(self, fields: dict[str, np.ndarray], first: int, last: int,
                      buffer: shared_memory.SharedMemory, rows: int) -> None:
        """States ``first:last`` into rows ``0:last - first`` of ``buffer``."""
        chunk = max(1, min(MAX_CHUNK, -(-(last - first) // (4 * self.workers))))
        starts = list(range(first, last, chunk))[::-1]  # popped from the end: in order
        connections = self._workers.connections
        busy: set[int] = set()

        def send(index: int) -> None:
            start = starts.pop()
            stop = min(last, start + chunk)
            part = {k: v[start:stop] for k, v in fields.items()}
            self._send(index, ("render", buffer.name, rows, start - first, part))
            busy.add(index)

        for index in range(min(self.workers, len(starts))):
            send(index)
        while busy:
            ready = multiprocessing.connection.wait([connections[i] for i in busy])
            for index in [i for i in busy if connections[i] in ready]:
                kind, payload = self._receive(index)
                if kind == "error":
                    _raise_worker_error(index, payload)
                busy.discard(index)
                if starts:
                    send(index)

    def submit_videos(self, states: Any, paths: Sequence[str | os.PathLike], fps: float,
                      diagnostic_paths: Sequence[str | os.PathLike] | None = None,
                      captions: Any = None, tag: Any = None) -> list[Any]:
        """Render the views of T states (one video's frames) and write camera k's video to
        ``paths[k]`` (and, with one caption per frame, the captioned video to
        ``diagnostic_paths[k]``: ``video.write_camera_videos``) in one free worker, which
        renders, draws and encodes while this process goes on. Waits for a free worker when
        all are busy; returns the ``tag`` of every job finished since the last report (this
        one's at once with 0 workers, which do it here). Byte for byte the same videos as in
        this process. A failed job closes the pool and raises :class:`ViewWorkerError`."""
        if self.closed:
            raise ValueError("this ViewPool is closed")
        fields = render.host_state_fields(self.model, physics_states(states))
        paths = [os.fspath(path) for path in paths]
        if len(paths) != len(self.cameras):
            raise ValueError(f"got {len(paths)} video paths for this pool's {len(self.cameras)} "
                             f"cameras {list(self.camera_names)}")
        diagnostic = None if diagnostic_paths is None else [os.fspath(p) for p in diagnostic_paths]
        if self._local is not None:
            self._add_seconds(_write_videos(self._local, self.model, fields, self.cameras, self.height,
                                            self.width, paths, fps, diagnostic, captions))
            self._videos_done.append(tag)
            return self.finished_videos()
        try:
            if len(self._video_jobs) == self.workers:
                self._collect_videos(wait_for=1)
            index = next(i for i in range(self.workers) if i not in self._video_jobs)
            self._send(index, ("videos", fields, paths, float(fps), diagnostic, captions))
            self._video_jobs[index] = tag
        except BaseException:
            self.close()
            raise
        return self.finished_videos()

    def finished_videos(self, wait: bool = False) -> list[Any]:
        """Tags of the video jobs finished since the last report; ``wait``: all in flight."""
        try:
            self._collect_videos(wait_for=len(self._video_jobs) if wait else 0)
        except BaseException:
            self.close()
            raise
        done, self._videos_done = self._videos_done, []
        return done

    def _collect_videos(self, wait_for: int) -> None:
        """Take the reports of finished video jobs, waiting until ``wait_for`` have come."""
        connections = self._workers.connections
        got = 0
        while self._video_jobs:
            busy = list(self._video_jobs)
            start = time.perf_counter()
            ready = multiprocessing.connection.wait([connections[i] for i in busy],
                                                    None if got < wait_for else 0)
            self.video_seconds["wait_s"] += time.perf_counter() - start
            if not ready:
                return
            for index in [i for i in busy if connections[i] in ready]:
                kind, payload = self._receive(index)
                tag = self._video_jobs.pop(index)
                if kind == "error":
                    kind_name, message, trace = payload
                    raise ViewWorkerError(f"view worker {index} failed on video job {tag!r}: "
                                          f"{kind_name}: {message}\n{trace}")
                self._add_seconds(payload)
                self._videos_done.append(tag)
                got += 1

    def _add_seconds(self, seconds: dict[str, float]) -> None:
        for key, value in seconds.items():
            self.video_seconds[key] += value

    def close(self) -> None:
        """Stop the workers (or free this process's GL context) and the shared buffer."""
        if self._local is not None:
            self._local.close()
            self._local = None
        self._video_jobs.clear()  # abandoned: a worker told to stop finishes or is terminated
        self._finalizer()

    def __enter__(self) -> ViewPool:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def render_views(
    model_or_env: Any,
    states: Any,
    cameras: Sequence[str | int] = render.FILTER_VIEWS,
    height: int = DEFAULT_SIZE,
    width: int = DEFAULT_SIZE,
    workers: int | None = None,
    multisamples: int | None = render.VIEW_MULTISAMPLES,
) -> np.ndarray:
    """Images uint8 ``[B, V, H, W, 3]`` of B states from V cameras, with a pool of ``workers``
    processes started and stopped for this call (default: one per core; 0: in this
    process). For repeated calls keep a :class:`ViewPool` instead: its workers stay up."""
    with ViewPool(model_or_env, cameras, height, width, workers, multisamples) as pool:
        return pool.render(states)
