"""RGB images of MJX states: the agent view and the wrist view, with ``mujoco.Renderer``.

MJX keeps the state in jax arrays; MuJoCo renders from a CPU ``mujoco.MjData``. Rendering
copies the state that defines the pose of the scene (``qpos``, ``qvel``, ``act``,
``mocap_pos``, ``mocap_quat``, ``time``) into one reused ``MjData``, runs ``mj_forward``
and draws with a ``mujoco.Renderer`` cached per model and image size. The whole batch
moves to the host in one transfer per field before the frames are drawn.

The OpenGL backend is picked when ``mjx_hj`` is imported (``mjx_hj._gl`` tries EGL, NVIDIA or
Mesa's CPU device, then OSMesa; ``MUJOCO_GL`` overrides). :func:`require_renderer` draws one
tiny frame to prove it works; call it before long work that ends in a video, so a host that
cannot render fails in seconds with what to install, not after the work. Task scenes carry the
cameras of :data:`CAMERAS`: the two the filters see (:data:`FILTER_VIEWS`: ``agentview``, third
person, and ``wristview``, eye-in-hand on the hand body) and four for datasets and videos
(``frontview``, ``birdview``, ``sideview``, ``galleryview``). Many views of many states at once,
over a pool of worker processes, are :mod:`mjx_hj.envs.views`.

    renderer = StateRenderer()
    image = renderer.render(env.mj_model, state.data, "agentview", 96, 128)  # uint8 [96,128,3]
    frames = render_rollout(env.mj_model, states.data, "wristview")          # uint8 [T,H,W,3]
"""

from __future__ import annotations

import atexit
import os
import weakref
from typing import Any, NoReturn

import mujoco
import numpy as np

from mjx_hj import _gl
from mjx_hj.errors import UserError, one_line

AGENT_VIEW = "agentview"  # third person, in front of the robot; keeps the whole arm in frame
WRIST_VIEW = "wristview"  # eye-in-hand, on the hand body (envs/assets/panda.xml)
FRONT_VIEW = "frontview"  # farther and lower than the agent view, facing the robot
BIRD_VIEW = "birdview"  # straight down over the table
SIDE_VIEW = "sideview"  # from the robot's left (+y)
GALLERY_VIEW = "galleryview"  # three-quarter view from the front left, for videos
# The views the filters see, in the order their encoders take them.
FILTER_VIEWS: tuple[str, ...] = (AGENT_VIEW, WRIST_VIEW)
# Every camera of a task scene (envs/robot.py, envs/assets/panda.xml).
CAMERAS: tuple[str, ...] = (AGENT_VIEW, WRIST_VIEW, FRONT_VIEW, BIRD_VIEW, SIDE_VIEW, GALLERY_VIEW)

# Fields of (mjx.)Data copied to the CPU MjData: together they fix every rendered pose.
STATE_FIELDS = ("qpos", "qvel", "act", "mocap_pos", "mocap_quat", "time")
# The per-step leaf whose rank tells one state from a batch: qpos is [nq] or [N, nq].
_RANK_FIELD = "qpos"
# Shadow-map texture size. Under OSMesa (2-core CPU) the shadow pass dominates: a primitive
# Panda scene took ~100-185 ms a frame with MuJoCo's default 4096, ~30-50 ms with 1024 (which
# looks the same at <= 256 px) and ~5 ms with shadows off, at 128 and 224 px.
SHADOW_SIZE = 1024
# Anti-aliasing samples per pixel of batched views (envs/views.py). MuJoCo's default 4x
# multisampling made a 128x128 Safe Grab frame cost 2-2.5x as much under Mesa's llvmpipe on
# the 2-core CPU (agent view 14.0 -> 5.6 ms, wrist view 6.8 -> 4.0 ms; 224x224: 19.4 -> 7.2
# and 12.2 -> 6.0 ms), and an encoder needs no smoothed edges. Videos keep the model's 4x.
VIEW_MULTISAMPLES = 0
MAX_MULTISAMPLES = 16


class RendererUnavailableError(UserError):
    """No OpenGL backend can draw a frame here; the message says what was tried and what to
    install."""


# One box filling the view of a camera above it: the frame is orange where the box is.
_PROBE_XML = """
<mujoco model="render_probe">
  <visual><global offwidth="8" offheight="8"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom type="box" size="1 1 0.1" rgba="1 0.5 0.2 1"/>
    <camera name="probe" pos="0 0 2" xyaxes="1 0 0 0 1 0"/>
  </worldbody>
</mujoco>
"""
PROBE_SIZE = 8
_INSTALL_HINT = (
    f"install the OpenGL libraries (Debian/Ubuntu: apt-get install {_gl.DEBIAN_PACKAGES['egl']} "
    f"for EGL, or {_gl.DEBIAN_PACKAGES['osmesa']} for OSMesa) or set MUJOCO_GL to a backend "
    "that works here"
)
_working_backend: str | None = None
_renderer_failure: str | None = None


def require_renderer() -> str:
    """The OpenGL backend mujoco renders with here (``MUJOCO_GL``'s value, ``glfw`` if unset),
    after drawing one 8x8 frame with it; cached for the process.

    Raises :class:`RendererUnavailableError` (a ``UserError``: one line from ``mjx-hj``) naming
    the backend, why it failed, what ``mjx_hj._gl`` tried at import and the packages to
    install. It fails as fast as making a GL context does (well under a second), so call it
    before work whose results end in a video.
    """
    global _working_backend, _renderer_failure
    if _working_backend is not None:
        return _working_backend
    if _renderer_failure is not None:
        raise RendererUnavailableError(_renderer_failure)
    backend = os.environ.get("MUJOCO_GL", "").strip() or "glfw"
    choice = _gl.current_choice()
    if choice is not None and (choice.backend or "glfw") == backend:
        setting = choice.describe()  # with what was tried at import, and why
    else:
        setting = f"MUJOCO_GL={backend}"
    model = mujoco.MjModel.from_xml_string(_PROBE_XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    renderer = None
    try:
        renderer = mujoco.Renderer(model, height=PROBE_SIZE, width=PROBE_SIZE)
        renderer.update_scene(data, camera="probe")
        frame = renderer.render()
        problem = None if frame.any() else "it drew an all-black frame"
    except Exception as err:  # noqa: BLE001  any failure to draw means no renderer
        problem = f"{type(err).__name__}: {one_line(err).rstrip('.')}"
    finally:
        if renderer is not None:
            renderer.close()
    if problem is not None:
        _renderer_failure = f"mujoco cannot render with {setting}: {problem}; {_INSTALL_HINT}"
        raise RendererUnavailableError(_renderer_failure)
    _working_backend = backend
    return backend


def camera_names(model: mujoco.MjModel) -> list[str]:
    """Names of the model's cameras, in id order."""
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) or f"<camera {i}>"
            for i in range(model.ncam)]


def camera_id(model: mujoco.MjModel, camera: str | int) -> int:
    """The id of ``camera`` (a name, or an id with -1 meaning MuJoCo's free camera)."""
    if isinstance(camera, (int, np.integer)):
        if not -1 <= int(camera) < model.ncam:
            raise ValueError(
                f"camera id {int(camera)} is out of range [-1, {model.ncam}); the model's "
                f"cameras are {camera_names(model)}"
            )
        return int(camera)
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam < 0:
        raise ValueError(
            f"unknown camera {camera!r}; the model's cameras are {camera_names(model)}"
        )
    return cam


def _host_state(data: Any, env_index: int | None = None) -> tuple[dict[str, np.ndarray], bool]:
    """The rendering fields of ``data`` as numpy arrays, and whether they carry a leading axis.

    ``data`` is an ``mjx.Data`` (single, or with a leading batch/time axis), a
    ``mujoco.MjData``, or a sequence of single states. ``env_index`` picks one env out of
    batched states: ``[T, N, ...]`` data, or a sequence of ``[N, ...]`` states. Only these
    few fields move to the host (indexing every leaf of an mjx.Data eagerly is slow).
    """
    if isinstance(data, (list, tuple)):
        if not data:
            raise ValueError("got an empty sequence of states to render")
        parts = [_host_state(d) for d in data]
        if env_index is not None:
            if not all(batched for _, batched in parts):
                _raise_unbatched(env_index)
            parts = [({k: v[env_index] for k, v in p.items()}, False) for p, _ in parts]
        if any(batched for _, batched in parts):
            raise ValueError("a sequence of states to render must hold single states, not "
                             "batches (pass env_index to pick one env)")
        return {k: np.stack([p[k] for p, _ in parts]) for k in parts[0][0]}, True
    if not hasattr(data, _RANK_FIELD):
        raise ValueError(
            f"cannot render a {type(data).__name__}: expected mjx.Data, mujoco.MjData or a "
            f"sequence of them (for an env State pass state.data)"
        )
    fields = {k: np.asarray(getattr(data, k)) for k in STATE_FIELDS if hasattr(data, k)}
    if env_index is not None:
        if fields[_RANK_FIELD].ndim != 3:
            _raise_unbatched(env_index)
        fields = {k: v[:, env_index] for k, v in fields.items()}
    qpos = fields[_RANK_FIELD]
    if qpos.ndim not in (1, 2):
        raise ValueError(
            f"qpos has shape {qpos.shape}: expected [nq] (one state) or [N, nq] (a batch or a "
            "rollout); for a [T, N, nq] batched rollout pass env_index"
        )
    return fields, qpos.ndim == 2


def host_state_fields(model: mujoco.MjModel, states: Any) -> dict[str, np.ndarray]:
    """The rendering fields of a batch of N states as numpy arrays ``[N, ...]``, checked
    against ``model``: one host transfer per field.

    ``states`` is an mjx.Data with a leading batch axis, or a sequence of single states
    (mjx.Data or mujoco.MjData). Raises ValueError naming the field, its shape and the shape
    the model needs.
    """
    fields, batched = _host_state(states)
    if not batched:
        raise ValueError(
            f"got one state (qpos has shape {fields['qpos'].shape}); expected a batch "
            f"[N, {model.nq}] (add a leading axis, or pass a list of states)")
    count = fields["qpos"].shape[0]
    need = {"qpos": (model.nq,), "qvel": (model.nv,), "act": (model.na,),
            "mocap_pos": (model.nmocap, 3), "mocap_quat": (model.nmocap, 4), "time": ()}
    for name, value in fields.items():
        if value.shape != (count, *need[name]):
            raise ValueError(
                f"state field {name} has shape {value.shape}; the model needs "
                f"{[count, *need[name]]} for a batch of {count} (wrong model?)")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"state field {name} holds non-finite values: cannot render them")
    return fields


def _raise_unbatched(env_index: int) -> NoReturn:
    raise ValueError(f"env_index={env_index} given, but the states carry no batch axis")


# Closed at exit: a mujoco.Renderer left to the interpreter's shutdown fails in its __del__.
_live_renderers: weakref.WeakSet[StateRenderer] = weakref.WeakSet()


@atexit.register
def _close_live_renderers() -> None:
    for renderer in list(_live_renderers):
        renderer.close()


class StateRenderer:
    """Renders MJX (or MuJoCo) states to RGB arrays, caching renderers and scratch data.

    One ``mujoco.Renderer`` (an OpenGL context) per (model, height, width) and one
    ``MjData`` per model are kept for reuse; :meth:`close` frees them. A model's options
    (``model.vis``, geom colours) are read when its renderer is made and on every frame.
    """

    def __init__(self, shadow_size: int | None = SHADOW_SIZE, shadows: bool = True,
                 multisamples: int | None = None) -> None:
        """``shadow_size`` caps the model's shadow-map size (``None`` keeps the model's);
        ``shadows=False`` skips the shadow pass (several times faster under OSMesa);
        ``multisamples`` sets the anti-aliasing samples per pixel (``None`` keeps the model's,
        MuJoCo's default 4; 0 turns it off: see :data:`VIEW_MULTISAMPLES`)."""
        if shadow_size is not None and shadow_size <= 0:
            raise ValueError(f"shadow_size must be positive or None, got {shadow_size}")
        if multisamples is not None and not 0 <= multisamples <= MAX_MULTISAMPLES:
            raise ValueError(f"multisamples={multisamples!r} is outside the accepted range "
                             f"[0, {MAX_MULTISAMPLES}] (or None: the model's)")
        self.shadow_size = shadow_size
        self.shadows = shadows
        self.multisamples = multisamples
        # Keyed by id(model); the model is kept beside its renderer so the id stays unique.
        self._renderers: dict[tuple[int, int, int], tuple[mujoco.MjModel, mujoco.Renderer]] = {}
        self._scratch: dict[int, tuple[mujoco.MjModel, mujoco.MjData]] = {}
        _live_renderers.add(self)

    def _renderer(self, model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
        key = (id(model), height, width)
        if key not in self._renderers:
            if height <= 0 or width <= 0:
                raise ValueError(f"image size must be positive, got height={height} width={width}")
            require_renderer()  # once per process: a host that cannot render says why
            # The GL context reads the shadow-map size and the offscreen buffer's size when it
            # is made: cap the one and grow the other to the image (any resolution) just then.
            quality, buffer = model.vis.quality, model.vis.global_
            saved = quality.shadowsize, quality.offsamples, buffer.offwidth, buffer.offheight
            if self.shadow_size is not None:
                quality.shadowsize = min(quality.shadowsize, self.shadow_size)
            if self.multisamples is not None:
                quality.offsamples = self.multisamples
            buffer.offwidth, buffer.offheight = max(width, saved[2]), max(height, saved[3])
            try:
                renderer = mujoco.Renderer(model, height=height, width=width)
            finally:
                quality.shadowsize, quality.offsamples, buffer.offwidth, buffer.offheight = saved
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.shadows)
            self._renderers[key] = (model, renderer)
        return self._renderers[key][1]

    def _mj_data(self, model: mujoco.MjModel) -> mujoco.MjData:
        if id(model) not in self._scratch:
            self._scratch[id(model)] = (model, mujoco.MjData(model))
        return self._scratch[id(model)][1]

    def render(
        self,
        model: mujoco.MjModel,
        data_or_batch: Any,
        camera: str | int = AGENT_VIEW,
        height: int = 128,
        width: int = 128,
        env_index: int | None = None,
    ) -> np.ndarray:
        """RGB image(s) of ``data_or_batch`` seen from ``camera``.

        Returns uint8 ``[height, width, 3]`` for one state, ``[N, height, width, 3]`` for an
        mjx.Data with a leading axis of N states (a batch or a rollout) or a sequence of N.
        ``env_index`` picks one env of batched states (``[T, N, ...]`` -> T images).
        Raises ``ValueError`` for an unknown camera, listing the model's cameras.
        """
        cam = camera_id(model, camera)
        fields, batched = _host_state(data_or_batch, env_index)
        if not batched:
            fields = {k: v[None] for k, v in fields.items()}
        frames = self.render_fields(model, fields, (cam,), height, width)[:, 0]
        return frames if batched else frames[0]

    def render_fields(
        self,
        model: mujoco.MjModel,
        fields: dict[str, np.ndarray],
        cameras: tuple[int, ...],
        height: int,
        width: int,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """Images uint8 ``[N, V, height, width, 3]`` of N host states from V camera ids.

        ``fields`` maps names of :data:`STATE_FIELDS` to arrays with a leading axis of N
        states (as :func:`host_state_fields` makes them). Each state is loaded and forwarded
        once, then drawn from every camera; ``out`` (that shape, uint8) receives the images.
        The one drawing loop behind :meth:`render` and the view pools of ``envs/views.py``.
        """
        nq = fields["qpos"].shape[-1]
        if nq != model.nq:
            raise ValueError(f"state has nq={nq} but the model has nq={model.nq}: wrong model?")
        height, width = int(height), int(width)
        renderer = self._renderer(model, height, width)
        mj_data = self._mj_data(model)
        count = fields["qpos"].shape[0]
        shape = (count, len(cameras), height, width, 3)
        if out is None:
            out = np.empty(shape, np.uint8)
        elif out.shape != shape or out.dtype != np.uint8:
            raise ValueError(f"out has shape {out.shape} and dtype {out.dtype}; expected "
                             f"{shape} uint8")
        for i in range(count):
            for name, value in fields.items():
                if name == "time":
                    mj_data.time = float(value[i])
                elif value[i].size:
                    getattr(mj_data, name)[...] = value[i]
            mujoco.mj_forward(model, mj_data)
            for v, cam in enumerate(cameras):
                renderer.update_scene(mj_data, camera=cam)
                renderer.render(out=out[i, v])
        return out

    def close(self) -> None:
        """Free the OpenGL contexts and scratch data."""
        for _, renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        self._scratch.clear()

    def __enter__(self) -> StateRenderer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


_default_renderer: StateRenderer | None = None


def default_renderer() -> StateRenderer:
    """The process-wide renderer used by :func:`render` and :func:`render_rollout`."""
    global _default_renderer
    if _default_renderer is None:
        _default_renderer = StateRenderer()
    return _default_renderer


def render(
    model: mujoco.MjModel,
    data_or_batch: Any,
    camera: str | int = AGENT_VIEW,
    height: int = 128,
    width: int = 128,
    env_index: int | None = None,
) -> np.ndarray:
    """:meth:`StateRenderer.render` with the process-wide renderer."""
    return default_renderer().render(model, data_or_batch, camera, height, width, env_index)


def render_rollout(
    model: mujoco.MjModel,
    datas_over_time: Any,
    camera: str | int = AGENT_VIEW,
    height: int = 128,
    width: int = 128,
    env_index: int | None = None,
    renderer: StateRenderer | None = None,
) -> np.ndarray:
    """Frames ``uint8 [T, height, width, 3]`` of a rollout.

    ``datas_over_time`` is an mjx.Data with a leading time axis (``[T, ...]``), or a
    sequence of T single states; for a batched rollout (``[T, N, ...]``) pass ``env_index``.
    """
    if not isinstance(datas_over_time, (list, tuple)) and env_index is None:
        if np.ndim(getattr(datas_over_time, _RANK_FIELD, np.zeros(0))) == 1:
            raise ValueError("render_rollout needs a time axis: got one state (qpos is [nq])")
    return (renderer or default_renderer()).render(
        model, datas_over_time, camera, height, width, env_index=env_index)
