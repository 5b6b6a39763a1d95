"""mjx-hj: language-conditioned Hamilton-Jacobi safety filters on MuJoCo MJX.

Importing the package appends the CPU fusion-emitter flag to ``XLA_FLAGS`` (see
``mjx_hj._xla``) before jax is imported anywhere below it, and picks MuJoCo's headless OpenGL
backend by trying EGL, then OSMesa (see ``mjx_hj._gl``) before mujoco is imported.
"""

from mjx_hj._gl import apply_at_import as _choose_gl_backend
from mjx_hj._xla import apply_cpu_flags as _apply_cpu_flags

_apply_cpu_flags()
_choose_gl_backend()

__version__ = "0.1.0"


def _import_mjx_quietly() -> None:
    """mujoco.mjx prints 'Failed to import warp' to stdout when MJX-Warp is absent (we run
    MJX-JAX); keep stdout clean for ``--json`` output."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        import mujoco.mjx  # noqa: F401


_import_mjx_quietly()
