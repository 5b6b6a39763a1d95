"""Pick MuJoCo's headless OpenGL backend by trying it, before mujoco is imported.

mujoco (and PyOpenGL under it) read ``MUJOCO_GL`` / ``PYOPENGL_PLATFORM`` once, when they are
first imported, to choose how ``mujoco.Renderer`` makes its OpenGL context. Left unset, mujoco
tries GLFW, which needs a display and fails on servers. Guessing from the hardware is not
enough: a host with Mesa's libEGL but no libOSMesa (a fresh Debian image) crashes at the
first frame under ``osmesa`` (``NullFunctionError: OSMesaCreateContextExt``), after all the
work that came before the video. So, unless the user chose, mjx-hj tries, in this order:

- ``egl``: load ``libEGL``, enumerate its devices and initialise a display on one the way
  ``mujoco.egl`` does (``eglGetPlatformDisplayEXT(EGL_PLATFORM_DEVICE_EXT, ...)``), find a
  pbuffer/OpenGL framebuffer config, terminate the display. It works on NVIDIA GPUs (~0.3 ms
  per 256x256 frame) and on CPU-only hosts through Mesa's software device (Debian packages
  ``libegl1 libgl1-mesa-dri``; ~7-10 ms per 128-224 px frame on 2 cores, 4-6x OSMesa);
- ``osmesa``: load ``libOSMesa`` and create and destroy one context (``libosmesa6``).

The first that works is set as ``MUJOCO_GL``; if none does, ``MUJOCO_GL`` stays unset (GLFW,
for hosts with a display) and the reasons are kept. The probe runs in-process with ctypes
(a few ms; a subprocess per import would cost ~0.5 s) and its outcome, with what was tried and
why it failed, is :func:`current_choice` (``mjx_hj.envs.render.require_renderer`` quotes it
when no frame can be drawn).

A ``MUJOCO_GL`` set in the environment is never overridden (``export MUJOCO_GL=glfw``), and a
``PYOPENGL_PLATFORM`` of ``egl`` or ``osmesa`` wins over the probe, as mujoco refuses a
``MUJOCO_GL`` that disagrees with it. Nothing is probed off Linux (``egl`` and ``osmesa`` are
Linux-only values there).
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
import warnings
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass

HEADLESS_BACKENDS = ("egl", "osmesa")  # tried in this order
# What to install when a backend is missing (Debian / Ubuntu package names).
DEBIAN_PACKAGES = {"egl": "libegl1 libgl1-mesa-dri", "osmesa": "libosmesa6"}

# A probe returns None when the backend works, else why it does not (one line).
Probe = Callable[[str], "str | None"]


@dataclass(frozen=True)
class Attempt:
    """One backend tried by the probe: ``error`` is None when it worked."""

    backend: str
    error: str | None = None

    def describe(self) -> str:
        if self.error is None:
            return f"{self.backend} ok"
        return f"{self.backend} failed ({self.error})"


@dataclass(frozen=True)
class GLChoice:
    """The ``MUJOCO_GL`` in effect after the choice, why, and what was tried to get it.

    ``backend`` is None when ``MUJOCO_GL`` was left unset (mujoco then uses GLFW).
    """

    backend: str | None
    reason: str
    attempts: tuple[Attempt, ...] = ()

    def describe(self) -> str:
        """One line, e.g. ``MUJOCO_GL=egl (probed: egl ok)``."""
        setting = f"MUJOCO_GL={self.backend}" if self.backend else "MUJOCO_GL unset"
        tried = "; ".join(a.describe() for a in self.attempts)
        return f"{setting} ({self.reason}{': ' + tried if tried else ''})"


def decide_gl_backend(mujoco_gl: str, pyopengl_platform: str, probe: Probe) -> GLChoice:
    """The backend to use, given the user's variables and a probe of each headless backend.

    Pure decision logic: the user's ``MUJOCO_GL`` wins, then a ``PYOPENGL_PLATFORM`` that
    fixes the backend, then the first of :data:`HEADLESS_BACKENDS` whose probe succeeds
    (later ones are not probed).
    """
    if mujoco_gl.strip():
        return GLChoice(mujoco_gl.strip(), "set in the environment")
    platform_choice = pyopengl_platform.lower().strip()
    if platform_choice in HEADLESS_BACKENDS:
        return GLChoice(platform_choice,
                        f"from PYOPENGL_PLATFORM={platform_choice} in the environment")
    if platform_choice:  # mujoco.egl and mujoco.osmesa both refuse another PyOpenGL platform
        return GLChoice(None, f"PYOPENGL_PLATFORM={pyopengl_platform.strip()} in the environment "
                              "rules out egl and osmesa")
    attempts = []
    for backend in HEADLESS_BACKENDS:
        attempts.append(Attempt(backend, probe(backend)))
        if attempts[-1].error is None:
            return GLChoice(backend, "probed", tuple(attempts))
    return GLChoice(None, "probed, no headless backend works", tuple(attempts))


# ---- in-process probes (ctypes; nothing of PyOpenGL or mujoco is imported) ------------------

def _load_library(name: str) -> ctypes.CDLL:
    """``lib<name>.so`` or a versioned ``lib<name>.so.N``, in the order PyOpenGL tries them."""
    for filename in [f"lib{name}.so"] + [f"lib{name}.so.{i}" for i in range(9, -1, -1)]:
        try:
            return ctypes.CDLL(filename)
        except OSError:
            continue
    raise OSError(f"lib{name}.so not found")


_EGL_SUCCESS = 0x3000
_EGL_TRUE = 1
_EGL_NONE = 0x3038
_EGL_PLATFORM_DEVICE_EXT = 0x313F
# mujoco.egl's framebuffer attributes: RGBA8, depth 24, stencil 8, pbuffer, desktop OpenGL.
_EGL_CONFIG_ATTRIBUTES = (
    0x3024, 8, 0x3023, 8, 0x3022, 8, 0x3021, 8,  # RED, GREEN, BLUE, ALPHA sizes
    0x3025, 24, 0x3026, 8,  # DEPTH, STENCIL sizes
    0x303F, 0x308E,  # COLOR_BUFFER_TYPE = RGB_BUFFER
    0x3033, 0x0001,  # SURFACE_TYPE = PBUFFER_BIT
    0x3040, 0x0008,  # RENDERABLE_TYPE = OPENGL_BIT
    _EGL_NONE,
)
_MAX_EGL_DEVICES = 16


def probe_egl() -> str | None:
    """None when an EGL device display initialises and offers mujoco's framebuffer config."""
    egl = _load_library("EGL")
    get_proc = egl.eglGetProcAddress
    get_proc.restype, get_proc.argtypes = ctypes.c_void_p, [ctypes.c_char_p]
    query_devices_ptr = get_proc(b"eglQueryDevicesEXT")
    platform_display_ptr = get_proc(b"eglGetPlatformDisplayEXT")
    if not query_devices_ptr or not platform_display_ptr:
        return "libEGL lacks eglQueryDevicesEXT / eglGetPlatformDisplayEXT (no device platform)"
    query_devices = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p),
        ctypes.POINTER(ctypes.c_int))(query_devices_ptr)
    platform_display = ctypes.CFUNCTYPE(
        ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p)(platform_display_ptr)
    egl.eglGetError.restype = ctypes.c_int
    egl.eglInitialize.restype = ctypes.c_uint
    egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    egl.eglChooseConfig.restype = ctypes.c_uint
    egl.eglChooseConfig.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int),
                                    ctypes.POINTER(ctypes.c_void_p), ctypes.c_int,
                                    ctypes.POINTER(ctypes.c_int)]
    egl.eglTerminate.restype = ctypes.c_uint
    egl.eglTerminate.argtypes = [ctypes.c_void_p]

    devices = (ctypes.c_void_p * _MAX_EGL_DEVICES)()
    count = ctypes.c_int(0)
    if query_devices(_MAX_EGL_DEVICES, devices, ctypes.byref(count)) != _EGL_TRUE:
        return f"eglQueryDevicesEXT failed (EGL error 0x{egl.eglGetError():x})"
    if count.value == 0:
        return "libEGL lists no devices"
    attributes = (ctypes.c_int * len(_EGL_CONFIG_ATTRIBUTES))(*_EGL_CONFIG_ATTRIBUTES)
    problems = []
    for i in range(count.value):
        display = platform_display(_EGL_PLATFORM_DEVICE_EXT, devices[i], None)
        if not display or egl.eglGetError() != _EGL_SUCCESS:
            problems.append(f"device {i}: no display")
            continue
        if egl.eglInitialize(display, None, None) != _EGL_TRUE:
            problems.append(f"device {i}: eglInitialize failed (0x{egl.eglGetError():x})")
            continue
        try:
            config = ctypes.c_void_p()
            configs = ctypes.c_int(0)
            chosen = egl.eglChooseConfig(display, attributes, ctypes.byref(config), 1,
                                         ctypes.byref(configs))
            if chosen == _EGL_TRUE and configs.value >= 1:
                return None
            problems.append(f"device {i}: no RGBA8/depth24 OpenGL pbuffer config")
        finally:
            egl.eglTerminate(display)
    return f"no EGL device display works: {', '.join(problems)}"


_OSMESA_RGBA = 0x1908  # GL_RGBA


def probe_osmesa() -> str | None:
    """None when libOSMesa loads and creates (and destroys) an RGBA context like mujoco's."""
    osmesa = _load_library("OSMesa")
    if not hasattr(osmesa, "OSMesaCreateContextExt"):
        return "libOSMesa lacks OSMesaCreateContextExt"
    create = osmesa.OSMesaCreateContextExt
    create.restype = ctypes.c_void_p
    create.argtypes = [ctypes.c_uint, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_void_p]
    context = create(_OSMESA_RGBA, 24, 8, 0, None)
    if not context:
        return "OSMesaCreateContextExt returned no context"
    osmesa.OSMesaDestroyContext.argtypes = [ctypes.c_void_p]
    osmesa.OSMesaDestroyContext(context)
    return None


PROBES: dict[str, Callable[[], str | None]] = {"egl": probe_egl, "osmesa": probe_osmesa}


def probe_backend(backend: str) -> str | None:
    """Run the probe of ``backend``: None when it works, else the reason (a missing library
    or symbol included)."""
    try:
        return PROBES[backend]()
    except (OSError, AttributeError) as err:
        return str(err)


# ---- the choice made when mjx_hj is imported ------------------------------------------------

_current: GLChoice | None = None


def current_choice() -> GLChoice | None:
    """What :func:`apply_at_import` chose in this process (None before it ran)."""
    return _current


def choose_gl_backend(environ: MutableMapping[str, str] | None = None,
                      probe: Probe = probe_backend) -> GLChoice:
    """Decide the backend and set ``MUJOCO_GL`` in ``environ`` (default ``os.environ``) when
    the probe or ``PYOPENGL_PLATFORM`` chose it; a ``MUJOCO_GL`` already there is kept.

    Warns, and probes nothing, when mujoco was imported before this ran with ``MUJOCO_GL``
    unset, since mujoco no longer reads the variable then.
    """
    environ = os.environ if environ is None else environ
    mujoco_gl = environ.get("MUJOCO_GL", "")
    if not mujoco_gl.strip() and platform.system() != "Linux":
        return GLChoice(None, f"left to mujoco on {platform.system()}")
    if not mujoco_gl.strip() and "mujoco" in sys.modules:
        warnings.warn(
            "mujoco was imported before mjx_hj with MUJOCO_GL unset, so mjx_hj can no "
            "longer choose a headless OpenGL backend and mujoco.Renderer may fail without a "
            "display. Import mjx_hj first or export MUJOCO_GL=egl (or MUJOCO_GL=osmesa).",
            stacklevel=3,
        )
        return GLChoice(None, "mujoco was imported before mjx_hj")
    choice = decide_gl_backend(mujoco_gl, environ.get("PYOPENGL_PLATFORM", ""), probe)
    if choice.backend is not None:
        environ["MUJOCO_GL"] = choice.backend
    return choice


def apply_at_import() -> GLChoice:
    """:func:`choose_gl_backend` on this process's environment, remembered for error messages."""
    global _current
    _current = choose_gl_backend()
    return _current
