"""Pick MuJoCo's OpenGL backend before mujoco is imported.

mujoco reads ``MUJOCO_GL`` once, when it is first imported, to choose how
``mujoco.Renderer`` makes its headless OpenGL context. Left unset, it tries GLFW, which
needs a display and fails on servers. So, unless the user set ``MUJOCO_GL``, mjx-hj sets:

- ``egl`` when an NVIDIA GPU is visible (``/dev/nvidia0`` exists or ``nvidia-smi -L`` runs)
  and ``libEGL`` can be found: hardware rendering, ~0.3 ms per 256x256 frame;
- ``osmesa`` otherwise (Debian package ``libosmesa6``): software rendering on the CPU,
  ~45 ms per 128x128 frame on the project's 2-core machines.

A ``PYOPENGL_PLATFORM`` of ``egl`` or ``osmesa`` set by the user wins over the detection, as
mujoco refuses a ``MUJOCO_GL`` that disagrees with it. Nothing is set off Linux (``egl`` and
``osmesa`` are Linux-only values there). Override with e.g. ``export MUJOCO_GL=glfw``.
"""

from __future__ import annotations

import ctypes.util
import os
import platform
import shutil
import subprocess
import sys
import warnings
from collections.abc import MutableMapping

HEADLESS_BACKENDS = ("egl", "osmesa")


def nvidia_gpu_visible() -> bool:
    """True when an NVIDIA GPU device node exists or ``nvidia-smi -L`` lists a GPU."""
    if os.path.exists("/dev/nvidia0"):
        return True
    smi = shutil.which("nvidia-smi")
    if smi is None:
        return False
    try:
        listing = subprocess.run([smi, "-L"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return False
    return listing.returncode == 0 and "GPU" in listing.stdout


def pick_gl_backend(gpu_visible: bool, egl_found: bool, pyopengl_platform: str = "") -> str:
    """The headless backend for this host: ``egl`` on an NVIDIA GPU with libEGL, else ``osmesa``."""
    platform_choice = pyopengl_platform.lower().strip()
    if platform_choice in HEADLESS_BACKENDS:
        return platform_choice
    return "egl" if gpu_visible and egl_found else "osmesa"


def choose_gl_backend(environ: MutableMapping[str, str] | None = None) -> str | None:
    """Set ``MUJOCO_GL`` in ``environ`` (default ``os.environ``) unless the user set it.

    Returns the value in effect afterwards (``None`` when left unset, i.e. off Linux). Warns
    when mujoco was imported before this ran, since mujoco then no longer reads the variable.
    """
    environ = os.environ if environ is None else environ
    if environ.get("MUJOCO_GL"):
        return environ["MUJOCO_GL"]  # the user's choice: never override it
    if platform.system() != "Linux":
        return None
    if "mujoco" in sys.modules:
        warnings.warn(
            "mujoco was imported before mjx_hj with MUJOCO_GL unset, so mjx_hj can no "
            "longer choose a headless OpenGL backend and mujoco.Renderer may fail without a "
            "display. Import mjx_hj first or export MUJOCO_GL=egl (NVIDIA GPU) or "
            "MUJOCO_GL=osmesa (CPU).",
            stacklevel=3,
        )
        return None
    gpu_visible = nvidia_gpu_visible()
    backend = pick_gl_backend(
        gpu_visible=gpu_visible,
        egl_found=gpu_visible and ctypes.util.find_library("EGL") is not None,
        pyopengl_platform=environ.get("PYOPENGL_PLATFORM", ""),
    )
    environ["MUJOCO_GL"] = backend
    return backend
