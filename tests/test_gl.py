"""MuJoCo's OpenGL backend: chosen by trying (``mjx_hj._gl``), proven by one frame
(``mjx_hj.envs.render.require_renderer``).

The decision logic is tested on a table of probe outcomes; the probes and the renderer are
tested for real on this host (Mesa's EGL, no libOSMesa), in fresh subprocesses where the
backend must be chosen before mujoco is imported.
"""

import mjx_hj  # noqa: F401  (XLA flags and MUJOCO_GL before jax/mujoco)

import json
import os
import subprocess
import sys

import pytest

from mjx_hj import _gl
from mjx_hj.envs import render
from mjx_hj.errors import UserError

OSMESA_MISSING = _gl.probe_backend("osmesa") is not None
needs_no_osmesa = pytest.mark.skipif(not OSMESA_MISSING,
                                     reason="libOSMesa works here, so osmesa cannot fail")

# ---- the decision, table-driven -------------------------------------------------------------

OK = None
CASES = [
    # (MUJOCO_GL, PYOPENGL_PLATFORM, probe outcomes, backend, probed in order)
    ("glfw", "", {"egl": OK, "osmesa": OK}, "glfw", []),  # the user's value wins
    ("osmesa", "", {"egl": OK, "osmesa": "missing"}, "osmesa", []),  # even a broken one
    ("", "EGL", {"egl": "broken", "osmesa": OK}, "egl", []),  # PyOpenGL's platform fixes it
    ("", "osmesa", {"egl": OK, "osmesa": OK}, "osmesa", []),
    ("", "x11", {"egl": OK, "osmesa": OK}, None, []),  # mujoco's egl/osmesa would refuse it
    ("", "", {"egl": OK, "osmesa": OK}, "egl", ["egl"]),  # EGL first, OSMesa not probed
    ("", "", {"egl": "no devices", "osmesa": OK}, "osmesa", ["egl", "osmesa"]),
    ("", "", {"egl": "no devices", "osmesa": "libOSMesa.so not found"}, None,
     ["egl", "osmesa"]),
]


@pytest.mark.parametrize("mujoco_gl, pyopengl_platform, outcomes, backend, probed", CASES)
def test_decision_table(mujoco_gl, pyopengl_platform, outcomes, backend, probed):
    calls = []

    def probe(name):
        calls.append(name)
        return outcomes[name]

    choice = _gl.decide_gl_backend(mujoco_gl, pyopengl_platform, probe)
    assert choice.backend == backend
    assert calls == probed
    assert [(a.backend, a.error) for a in choice.attempts] == [(n, outcomes[n]) for n in probed]
    text = choice.describe()
    assert text.startswith(f"MUJOCO_GL={backend}" if backend else "MUJOCO_GL unset")
    for name in probed:  # every failure's reason is quoted
        assert outcomes[name] is None or outcomes[name] in text


def test_choose_keeps_the_users_value_without_probing():
    environ = {"MUJOCO_GL": "glfw"}
    choice = _gl.choose_gl_backend(environ, probe=lambda name: pytest.fail("probed"))
    assert choice.backend == "glfw" and environ == {"MUJOCO_GL": "glfw"}


def test_warns_when_mujoco_was_imported_first():
    environ = {}
    with pytest.warns(UserWarning, match="mujoco was imported before mjx_hj"):
        choice = _gl.choose_gl_backend(environ)  # mujoco is imported in this process
    assert choice.backend is None and environ == {}
    assert os.environ.get("MUJOCO_GL")  # importing mjx_hj set it (or the user did)


# ---- the real probes and renderer, on this host ---------------------------------------------

def _run(code: str, **env_changes: str | None) -> subprocess.CompletedProcess:
    """``python -c code`` in a fresh process with MUJOCO_GL / PYOPENGL_PLATFORM unset, then
    ``env_changes`` applied (None removes a variable)."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    for key, value in env_changes.items():
        env.pop(key, None) if value is None else env.__setitem__(key, value)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=120)


PROBE_AND_RENDER = """
import json, time
import mjx_hj
import mujoco
from mjx_hj import _gl
from mjx_hj.envs import render
start = time.perf_counter()
try:
    backend, error = render.require_renderer(), None
except render.RendererUnavailableError as err:
    backend, error = None, str(err)
seconds = time.perf_counter() - start
frame_max = None
if backend:
    model = mujoco.MjModel.from_xml_string(render._PROBE_XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 8, 8) as renderer:
        renderer.update_scene(data, camera="probe")
        frame_max = int(renderer.render().max())
choice = _gl.current_choice()
print(json.dumps({"chosen": choice.backend, "described": choice.describe(), "backend": backend,
                  "error": error, "seconds": seconds, "frame_max": frame_max}))
"""


def _probe_and_render(**env_changes: str | None) -> dict:
    done = _run(PROBE_AND_RENDER, **env_changes)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_this_host_probes_egl_and_renders_a_frame():
    result = _probe_and_render()
    assert result["chosen"] == "egl" and result["described"] == "MUJOCO_GL=egl (probed: egl ok)"
    assert result["backend"] == "egl" and result["error"] is None
    assert result["frame_max"] > 100  # the orange box, not a black frame


@needs_no_osmesa
def test_require_renderer_names_libosmesa6_when_osmesa_cannot_work():
    result = _probe_and_render(MUJOCO_GL="osmesa")
    assert result["chosen"] == "osmesa" and result["backend"] is None
    message = result["error"]
    assert "\n" not in message and message.startswith(
        "mujoco cannot render with MUJOCO_GL=osmesa (set in the environment): ")
    assert "OSMesaCreateContextExt" in message and "libosmesa6" in message
    assert "libegl1 libgl1-mesa-dri" in message
    assert result["seconds"] < 5.0


@needs_no_osmesa
def test_require_renderer_lists_every_failed_probe_when_nothing_works():
    # glvnd finds no EGL vendor library: EGL fails for real, as on a host without Mesa's EGL.
    result = _probe_and_render(__EGL_VENDOR_LIBRARY_FILENAMES="/nonexistent/egl_vendor.json")
    assert result["chosen"] is None and result["backend"] is None
    message = result["error"]
    assert "\n" not in message
    assert "MUJOCO_GL unset (probed, no headless backend works: egl failed (" in message
    assert "osmesa failed (libOSMesa.so not found)" in message
    assert "libosmesa6" in message and result["seconds"] < 5.0


def test_require_renderer_is_cached_and_is_a_user_error():
    assert issubclass(render.RendererUnavailableError, UserError)
    backend = render.require_renderer()
    assert backend == os.environ["MUJOCO_GL"]
    assert render.require_renderer() is backend
