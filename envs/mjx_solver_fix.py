"""A fix to MJX's Newton/CG line search for elliptic cones, applied at import (before any trace).

The bug (mujoco 4.0.1 MJX, ``mujoco/mjx/_src/solver.py``, ``_LSPoint.create``): the squared
tangential force of a contact at step ``alpha`` is evaluated expanded,
``tsqr = uu + alpha * (2 * uv + alpha * vv)``, which is ``|u_t + alpha v_t|^2 >= 0`` in exact
arithmetic but rounds to a tiny negative number in float32 when the step takes the tangential
force to ~0 (a block at rest on the table: the full Newton step, alpha = 1, zeroes its
friction). ``jnp.sqrt`` then gives NaN, and ``dm * nmt**2`` is NaN even for contacts outside the
cone's middle zone (0 * NaN), so the line-search point's cost is NaN. The step selection
``jnp.where(lo.cost < hi.cost, lo.alpha, hi.alpha)`` picks the NaN point whenever it is ``hi``,
the solver moves to a step whose true cost is higher than where it started (measured: 123.3 ->
486.8 against 22.1 for the right step), and its stopping test (improvement < tolerance) takes the
negative improvement as convergence, so it exits after one iteration with that bad acceleration.

Whether the rounding goes negative depends on the last bits of the inputs, so it depends on how
XLA fused the program: Stack Blocks-3 scene 4 (seed 7) launched its two yawed non-base blocks
0.161 m up on the first control step only inside ``jit(vmap(reset + step))`` (the eval rollouts
and training's auto-reset), at the third physics substep; the same state stepped by a
differently compiled program, or by MuJoCo C, stays at rest (scripts/repro_stack_blocks_launch.py).

The fix clamps ``tsqr`` at zero (its true range), so such a contact is classified exactly like one
with zero tangential force, which the code already handles. It edits the one line in the
installed source and re-defines the method from it; if that line is not found (MJX changed), it
leaves MJX alone and warns.
"""

from __future__ import annotations

import inspect
import textwrap
import warnings

_OLD = "tsqr = uu + alpha * (2 * uv + alpha * vv)"
_NEW = "tsqr = jp.maximum(uu + alpha * (2 * uv + alpha * vv), 0.0)  # mjx_hj: rounding made it < 0"


def apply() -> bool:
    """Patch ``_LSPoint.create`` once; True when the fix is in place."""
    from mujoco.mjx._src import solver

    point = solver._LSPoint
    if getattr(point.create.__func__, "mjx_hj_patched", False):
        return True
    func = inspect.unwrap(point.__dict__["create"].__func__)
    src = textwrap.dedent(inspect.getsource(func))
    if src.count(_OLD) != 1:
        warnings.warn(
            "mjx_hj: MJX's line-search source changed; the elliptic-cone NaN fix is not applied "
            "(see mjx_hj.envs.mjx_solver_fix)", stacklevel=2,
        )
        return False
    namespace = dict(vars(solver))
    exec(compile(src.replace(_OLD, _NEW), f"{solver.__file__} (patched by mjx_hj)", "exec"), namespace)  # noqa: S102
    patched = namespace["create"]  # the decorated classmethod
    patched.__func__.mjx_hj_patched = True
    point.create = patched
    return True
