"""Exact, vectorised signed distances between primitive shapes (pure JAX).

The failure margins of Safe Grab and Safe Wipe are
``h = d_min(whole manipulator + grasped object, designated obstacles) - d_thresh`` with
``d_thresh = 0.02 m``; Stack Blocks uses ``h = r - d(end-effector, target block)``. This module
gives those distances for spheres, capsules, boxes and cylinders in MuJoCo's conventions:

- a :class:`Shape` holds ``pos [..., 3]``, ``rot [..., 3, 3]`` (world-from-local, MuJoCo's
  ``xmat`` reshaped) and ``size [..., 3]`` (sphere: radius; capsule: radius, half-length along
  local z; box: half-sizes; cylinder: radius, half-height along local z), with ``kind`` static;
- point signed distance functions ``sdf_*`` (exact, negative inside);
- :func:`signed_distance` for every pair of kinds, both orders, broadcasting leading axes;
- :func:`pairwise_distance`, :func:`min_distance` and :func:`min_distance_to_each` over sets
  of shape batches, with a mask over the second set (designated obstacles only).

Method per pair (``d`` = separation distance when apart, ``PD`` = penetration depth, the
shortest translation that separates the shapes):

- sphere-X: ``sdf_X(centre) - r`` (exact, also when overlapping: ``-PD``);
- capsule-capsule: closed-form segment-segment distance minus both radii;
- capsule-box, capsule-cylinder: ``min_t sdf_X(segment(t)) - r``; the point SDF of a convex
  set is convex, so a golden-section search along the core segment finds it
  (``GOLDEN_ITERATIONS`` steps: bracket ``0.618^28 = 1.4e-6`` of the segment length). For both
  capsule kinds the value is exact when the core segment lies outside the other shape; if the
  segment itself enters it the value is ``-(deepest segment point depth) - r``, which lies
  between ``-PD`` and 0;
- box-box: exact in both regimes. Apart, the closest pair is vertex-face or edge-edge, so
  ``d = min(vertices of A vs box B, vertices of B vs box A, 12 x 12 edge-edge)``; overlapping,
  the separating-axis test over the 15 axes gives ``-PD`` exactly (convex polytopes);
- box-cylinder, cylinder-cylinder: GJK on the Minkowski difference with exact support
  functions (``GJK_ITERATIONS`` fixed steps; closest point of the simplex by enumerating its
  15 faces, triangles through cross products so that float32 thin triangles stay accurate)
  gives ``d``; overlapping, ``-PD = max_{|u|=1} sep(u)`` with ``sep(u) = min_b u.b - max_a u.a``
  is estimated from below (never above ``-PD``) by the best of ~80 candidate directions (shape
  axes, their cross products, centre offsets, GJK's last direction, a Fibonacci sphere), then
  a Nelder-Mead search on the sphere from the best ``_NM_STARTS``.

Same-kind pairs are evaluated in a canonical argument order, so ``d(a, b) == d(b, a)``
bit for bit; cross-kind pairs run one kernel for both orders.

Measured accuracy (float32; ``python tests/test_distances.py --accuracy 1000``: per pair kind
1,000 random separated poses, gaps 1 mm - 10 cm, sizes 1-15 cm, random rotations, against
float64 SLSQP on ``min |x - y|^2`` over both shapes; 250 overlapping poses, 2-30 mm deep,
against ``-PD`` from 60,000 directions plus Nelder-Mead):

=====================  ================  ==========================================
pair                   apart: max error  overlapping: ours - (-PD)
=====================  ================  ==========================================
sphere-*               4e-8 m            within 3e-6 m (exact)
capsule-capsule        4e-8 m            within 2e-8 m on these poses (segments apart)
capsule-box / -cyl.    4e-8 m            0 to +3e-3 m (segment-depth value, by design)
box-box                4e-8 m            within 3e-8 m (exact SAT)
box-cylinder           1e-6 m            -4.7e-5 to 0 m (lower bound)
cylinder-cylinder      5e-7 m            -2.1e-5 to 0 m (lower bound)
=====================  ================  ==========================================

Within 0.1 mm of contact (either side) the GJK pairs stay within 2.5e-5 m and never get the
sign wrong (480 poses per pair kind).

No Python branching on traced values, static iteration counts, and every division is guarded,
so degenerate input (zero rotation matrices, zero-length segments, coincident shapes, zero
sizes) gives finite values.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

KINDS: tuple[str, ...] = ("sphere", "capsule", "box", "cylinder")

GOLDEN_ITERATIONS = 28
GJK_ITERATIONS = 24
NELDER_MEAD_ITERATIONS = 24
# Unroll factor of every fixed-iteration loop (lax.fori_loop). 1 keeps CPU compiles short
# (full unrolling made a capsule-box compile 9x slower on the CPU); on a GPU a larger factor
# trades compile time for fewer kernel launches per call.
LOOP_UNROLL: int = 1
# Distance returned for pairs masked out of a minimum (finite so that h stays finite).
MASKED_DISTANCE = 1e3

_TINY = 1e-20
_OVERLAP_TOLERANCE = 1e-6  # GJK distance below this is treated as contact / overlap


@struct.dataclass
class Shape:
    """A primitive shape (or a batch of same-kind shapes along leading axes).

    ``pos [..., 3]`` world position, ``rot [..., 3, 3]`` world-from-local rotation (MuJoCo
    ``xmat`` reshaped), ``size [..., 3]`` MuJoCo geom size. ``kind`` is static.
    """

    kind: str = struct.field(pytree_node=False)
    pos: jax.Array
    rot: jax.Array
    size: jax.Array

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading axes (``pos.shape[:-1]``)."""
        return tuple(self.pos.shape[:-1])


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown shape kind {kind!r}; accepted kinds: {', '.join(KINDS)}")


def from_geom(kind: str, xpos: jax.Array, xmat: jax.Array, size: jax.Array) -> Shape:
    """A :class:`Shape` from MuJoCo geom arrays (``geom_xpos``, ``geom_xmat``, ``geom_size``).

    ``xmat`` may be ``[..., 9]`` (MuJoCo's flat row-major layout) or ``[..., 3, 3]``; leading
    axes (bodies, environments) are kept, so one call makes a batch.
    """
    _check_kind(kind)
    xpos = jnp.asarray(xpos, jnp.float32)
    xmat = jnp.asarray(xmat, jnp.float32)
    size = jnp.asarray(size, jnp.float32)
    if xpos.shape[-1:] != (3,):
        raise ValueError(f"xpos must end with 3 coordinates, got shape {xpos.shape}")
    if xmat.shape[-1:] == (9,):
        xmat = xmat.reshape(xmat.shape[:-1] + (3, 3))
    if xmat.shape[-2:] != (3, 3):
        raise ValueError(f"xmat must end with [9] or [3, 3], got shape {xmat.shape}")
    if size.shape[-1:] != (3,):
        raise ValueError(f"size must end with 3 entries (MuJoCo geom_size), got shape {size.shape}")
    lead = jnp.broadcast_shapes(xpos.shape[:-1], xmat.shape[:-2], size.shape[:-1])
    return Shape(
        kind=kind,
        pos=jnp.broadcast_to(xpos, lead + (3,)),
        rot=jnp.broadcast_to(xmat, lead + (3, 3)),
        size=jnp.broadcast_to(size, lead + (3,)),
    )


def make_shape(
    kind: str, pos: jax.Array, size: Sequence[float] | jax.Array, rot: jax.Array | None = None
) -> Shape:
    """Convenience constructor: ``size`` may be shorter than 3 (padded with zeros), ``rot``
    defaults to the identity. Example: ``make_shape("capsule", p, (0.04, 0.1), R)``."""
    size = jnp.asarray(size, jnp.float32)
    if size.shape[-1] < 3:
        size = jnp.concatenate(
            [size, jnp.zeros(size.shape[:-1] + (3 - size.shape[-1],), jnp.float32)], -1
        )
    pos = jnp.asarray(pos, jnp.float32)
    if rot is None:
        rot = jnp.eye(3, dtype=jnp.float32)
    return from_geom(kind, pos, rot, size)


def stack_shapes(shapes: Sequence[Shape], axis: int = 0) -> Shape:
    """Stack same-kind shapes along a new leading axis (e.g. all capsules of an arm)."""
    if not shapes:
        raise ValueError("stack_shapes needs at least one shape")
    kinds = {s.kind for s in shapes}
    if len(kinds) != 1:
        raise ValueError(f"stack_shapes needs shapes of one kind, got kinds {sorted(kinds)}")
    if axis < 0:
        raise ValueError(f"axis must be a non-negative leading axis, got {axis}")
    return Shape(
        kind=shapes[0].kind,
        pos=jnp.stack([s.pos for s in shapes], axis),
        rot=jnp.stack([s.rot for s in shapes], axis),
        size=jnp.stack([s.size for s in shapes], axis),
    )


# ----------------------------------------------------------------------------- helpers


def _dot(x: jax.Array, y: jax.Array) -> jax.Array:
    return jnp.sum(x * y, axis=-1)


def _norm(x: jax.Array) -> jax.Array:
    """Euclidean norm over the last axis; 0 at 0 with finite gradients."""
    s = jnp.sum(x * x, axis=-1)
    positive = s > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, s, 1.0)), 0.0)


def _normalize(x: jax.Array, fallback: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Unit vector along ``x`` and whether ``x`` was long enough to define one."""
    n = _norm(x)
    ok = n > 1e-12
    unit = x / jnp.where(ok, n, 1.0)[..., None]
    if fallback is None:
        fallback = jnp.array([1.0, 0.0, 0.0], x.dtype)
    return jnp.where(ok[..., None], unit, fallback), ok


def _to_local(point: jax.Array, shape: Shape) -> jax.Array:
    """``rot^T (point - pos)`` with broadcasting over leading axes."""
    return jnp.einsum("...ji,...j->...i", shape.rot, point - shape.pos)


def _safe_div(num: jax.Array, den: jax.Array, eps: float = _TINY) -> jax.Array:
    ok = jnp.abs(den) > eps
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


# ----------------------------------------------------------------------------- point SDFs


def sdf_sphere(point: jax.Array, shape: Shape) -> jax.Array:
    """Signed distance of ``point [..., 3]`` to a sphere: ``|p - c| - r``."""
    return _norm(point - shape.pos) - shape.size[..., 0]


def sdf_capsule(point: jax.Array, shape: Shape) -> jax.Array:
    """Signed distance to a capsule: distance to its core segment (local z) minus the radius."""
    q = _to_local(point, shape)
    half = shape.size[..., 1]
    z = jnp.clip(q[..., 2], -half, half)
    radial = q - jnp.stack([jnp.zeros_like(z), jnp.zeros_like(z), z], -1)
    return _norm(radial) - shape.size[..., 0]


def sdf_box(point: jax.Array, shape: Shape) -> jax.Array:
    """Exact signed distance to a box with half-sizes ``size``:
    ``|max(q, 0)| + min(max_i q_i, 0)`` with ``q = |p_local| - size``."""
    q = jnp.abs(_to_local(point, shape)) - shape.size
    outside = _norm(jnp.maximum(q, 0.0))
    inside = jnp.minimum(jnp.max(q, axis=-1), 0.0)
    return outside + inside


def sdf_cylinder(point: jax.Array, shape: Shape) -> jax.Array:
    """Exact signed distance to a cylinder (radius ``size[0]``, half-height ``size[1]`` on z)."""
    q = _to_local(point, shape)
    dr = _norm(q[..., :2]) - shape.size[..., 0]
    dz = jnp.abs(q[..., 2]) - shape.size[..., 1]
    outside = _norm(jnp.stack([jnp.maximum(dr, 0.0), jnp.maximum(dz, 0.0)], -1))
    inside = jnp.minimum(jnp.maximum(dr, dz), 0.0)
    return outside + inside


_SDF: dict[str, Callable[[jax.Array, Shape], jax.Array]] = {
    "sphere": sdf_sphere,
    "capsule": sdf_capsule,
    "box": sdf_box,
    "cylinder": sdf_cylinder,
}


def point_signed_distance(point: jax.Array, shape: Shape) -> jax.Array:
    """Signed distance of ``point [..., 3]`` to ``shape`` of any kind (negative inside)."""
    _check_kind(shape.kind)
    return _SDF[shape.kind](point, shape)


# ----------------------------------------------------------------------------- segments


def segment_segment_distance(
    p1: jax.Array, q1: jax.Array, p2: jax.Array, q2: jax.Array
) -> jax.Array:
    """Distance between segments ``[p1, q1]`` and ``[p2, q2]`` (closed form, Ericson 2005,
    Sec. 5.1.9); zero-length and parallel segments included. Broadcasts leading axes."""
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    f = _dot(d2, r)
    c = _dot(d1, r)
    b = _dot(d1, d2)
    eps = 1e-14
    a_ok = a > eps
    e_ok = e > eps
    denom = a * e - b * b
    s_general = jnp.clip(_safe_div(b * f - c * e, denom, eps * eps), 0.0, 1.0)
    t_general = _safe_div(b * s_general + f, e, eps)
    s_low = jnp.clip(_safe_div(-c, a, eps), 0.0, 1.0)
    s_high = jnp.clip(_safe_div(b - c, a, eps), 0.0, 1.0)
    s_general = jnp.where(t_general < 0.0, s_low, jnp.where(t_general > 1.0, s_high, s_general))
    t_general = jnp.clip(t_general, 0.0, 1.0)
    # First segment a point: s = 0; second a point: t = 0.
    t_point1 = jnp.clip(_safe_div(f, e, eps), 0.0, 1.0)
    s = jnp.where(a_ok, jnp.where(e_ok, s_general, s_low), 0.0)
    t = jnp.where(a_ok, jnp.where(e_ok, t_general, 0.0), jnp.where(e_ok, t_point1, 0.0))
    closest1 = p1 + s[..., None] * d1
    closest2 = p2 + t[..., None] * d2
    return _norm(closest1 - closest2)


def _capsule_segment(capsule: Shape) -> tuple[jax.Array, jax.Array]:
    axis = capsule.rot[..., :, 2]
    offset = capsule.size[..., 1:2] * axis
    return capsule.pos - offset, capsule.pos + offset


def _golden_min_on_segment(
    f: Callable[[jax.Array], jax.Array], p0: jax.Array, p1: jax.Array, iterations: int
) -> jax.Array:
    """Minimum of a convex function ``f(point)`` along the segment ``[p0, p1]``."""
    inv_phi = (np.sqrt(5.0) - 1.0) / 2.0
    point = lambda t: p0 + t[..., None] * (p1 - p0)
    lo = jnp.zeros(p0.shape[:-1], p0.dtype)
    hi = jnp.ones(p0.shape[:-1], p0.dtype)
    c = hi - inv_phi
    d = lo + inv_phi
    fc = f(point(c))
    fd = f(point(d))
    best = jnp.minimum(jnp.minimum(f(p0), f(p1)), jnp.minimum(fc, fd))

    def body(_, carry):
        lo, hi, c, d, fc, fd, best = carry
        left = fc < fd  # minimum lies in [lo, d]
        new_lo = jnp.where(left, lo, c)
        new_hi = jnp.where(left, d, hi)
        new_c = jnp.where(left, new_hi - inv_phi * (new_hi - new_lo), d)
        new_d = jnp.where(left, c, new_lo + inv_phi * (new_hi - new_lo))
        probe = jnp.where(left, new_c, new_d)
        fp = f(point(probe))
        new_fc = jnp.where(left, fp, fd)
        new_fd = jnp.where(left, fc, fp)
        return new_lo, new_hi, new_c, new_d, new_fc, new_fd, jnp.minimum(best, fp)

    carry = jax.lax.fori_loop(0, iterations, body, (lo, hi, c, d, fc, fd, best), unroll=LOOP_UNROLL)
    return carry[-1]


# ----------------------------------------------------------------------------- pair kernels
# Each kernel takes two single shapes (no leading axes) and returns a scalar; batching is
# added by jnp.vectorize in signed_distance.


def _sd_sphere_any(sphere: Shape, other: Shape) -> jax.Array:
    return point_signed_distance(sphere.pos, other) - sphere.size[0]


def _sd_capsule_capsule(a: Shape, b: Shape) -> jax.Array:
    pa, qa = _capsule_segment(a)
    pb, qb = _capsule_segment(b)
    return segment_segment_distance(pa, qa, pb, qb) - a.size[0] - b.size[0]


def _sd_capsule_convex(capsule: Shape, other: Shape) -> jax.Array:
    p0, p1 = _capsule_segment(capsule)
    f = lambda x: point_signed_distance(x, other)
    return _golden_min_on_segment(f, p0, p1, GOLDEN_ITERATIONS) - capsule.size[0]


_BOX_SIGNS = np.array(
    [[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0) for sz in (-1.0, 1.0)], np.float32
)
# Box edges as pairs of vertex sign vectors that differ in one coordinate.
_BOX_EDGES = np.array(
    [
        (i, j)
        for i in range(8)
        for j in range(i + 1, 8)
        if np.sum(_BOX_SIGNS[i] != _BOX_SIGNS[j]) == 1
    ],
    np.int32,
)
assert _BOX_EDGES.shape == (12, 2)


def _box_vertices(box: Shape) -> jax.Array:
    local = jnp.asarray(_BOX_SIGNS) * box.size
    return box.pos + local @ box.rot.T


def _box_box_separation(a: Shape, b: Shape) -> jax.Array:
    """Largest gap over the 15 separating axes (``-PD`` when they overlap)."""
    axes_a = a.rot.T  # rows: local axes in world
    axes_b = b.rot.T
    cross = jnp.cross(axes_a[:, None, :], axes_b[None, :, :]).reshape(9, 3)
    cross_unit, cross_ok = _normalize(cross)
    axes = jnp.concatenate([axes_a, axes_b, cross_unit], 0)
    valid = jnp.concatenate([jnp.ones(6, bool), cross_ok & (_norm(cross) > 1e-5)])
    centre_gap = jnp.abs(axes @ (b.pos - a.pos))
    extent_a = jnp.sum(jnp.abs(axes @ axes_a.T) * a.size, -1)
    extent_b = jnp.sum(jnp.abs(axes @ axes_b.T) * b.size, -1)
    gaps = centre_gap - extent_a - extent_b
    return jnp.max(jnp.where(valid, gaps, -jnp.inf))


def _sd_box_box(a: Shape, b: Shape) -> jax.Array:
    va = _box_vertices(a)
    vb = _box_vertices(b)
    vertex_face = jnp.minimum(jnp.min(sdf_box(va, b)), jnp.min(sdf_box(vb, a)))
    ea0, ea1 = va[_BOX_EDGES[:, 0]], va[_BOX_EDGES[:, 1]]
    eb0, eb1 = vb[_BOX_EDGES[:, 0]], vb[_BOX_EDGES[:, 1]]
    edge_edge = segment_segment_distance(ea0[:, None], ea1[:, None], eb0[None, :], eb1[None, :])
    apart = jnp.minimum(vertex_face, jnp.min(edge_edge))
    separation = _box_box_separation(a, b)
    return jnp.where(separation > 0.0, apart, separation)


# --- support functions and GJK ------------------------------------------------------------


def support(shape: Shape, direction: jax.Array) -> jax.Array:
    """Support point of a single shape: ``argmax_{x in shape} direction . x`` (world).

    Computed in the shape's frame so that a cylinder's rim point stays exactly on the rim
    when ``direction`` is nearly parallel to its axis.
    """
    _check_kind(shape.kind)
    c, rot, size = shape.pos, shape.rot, shape.size
    sign = lambda x: jnp.where(x >= 0.0, 1.0, -1.0)
    zero = jnp.zeros((), direction.dtype)
    if shape.kind == "sphere":
        unit, _ = _normalize(direction, jnp.zeros(3, direction.dtype))
        return c + size[0] * unit
    local_dir = rot.T @ direction
    if shape.kind == "box":
        return c + rot @ (sign(local_dir) * size)
    cap = jnp.stack([zero, zero, sign(local_dir[2]) * size[1]])
    if shape.kind == "capsule":
        unit, _ = _normalize(direction, jnp.zeros(3, direction.dtype))
        return c + rot @ cap + size[0] * unit
    planar = jnp.stack([local_dir[0], local_dir[1], zero])
    radial, _ = _normalize(planar, jnp.zeros(3, direction.dtype))
    return c + rot @ (cap + size[0] * radial)


def separation_along(a: Shape, b: Shape, u: jax.Array) -> jax.Array:
    """``sep(u) = min_{y in b} u.y - max_{x in a} u.x`` for a unit ``u``: a lower bound of the
    signed distance for every ``u``, equal to it at the best ``u``."""
    return _dot(u, support(b, -u)) - _dot(u, support(a, u))


_EDGES4 = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)], np.int32)
_TRIS4 = np.array([(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)], np.int32)
_KEEP = np.concatenate(
    [
        np.repeat(np.arange(4, dtype=np.int32)[:, None], 3, 1),
        np.stack([_EDGES4[:, 0], _EDGES4[:, 1], _EDGES4[:, 1]], 1),
        _TRIS4,
        np.array([[0, 1, 2]], np.int32),
    ]
)


def _closest_on_simplex(points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Point of ``conv(points [4, 3])`` nearest the origin, and the (<= 3) points it needs.

    Enumerates the 15 faces (4 vertices, 6 edges, 4 triangles, the tetrahedron); a face
    counts when the origin's projection onto its affine hull has positive barycentric
    coordinates (and the face is not degenerate); the nearest counting face wins.
    """
    vert_d2 = _dot(points, points)
    # Edges.
    e0 = points[_EDGES4[:, 0]]
    ed = points[_EDGES4[:, 1]] - e0
    edd = _dot(ed, ed)
    t = _safe_div(-_dot(e0, ed), edd)
    edge_ok = (edd > 1e-14) & (t > 0.0) & (t < 1.0)
    edge_pt = e0 + t[:, None] * ed
    # Triangles: project the origin on the plane (cross products are better conditioned in
    # float32 than the Gram system), then barycentric coordinates from sub-triangle areas.
    ta, tb, tc = points[_TRIS4[:, 0]], points[_TRIS4[:, 1]], points[_TRIS4[:, 2]]
    normal = jnp.cross(tb - ta, tc - ta)
    nn = _dot(normal, normal)
    scale = _dot(tb - ta, tb - ta) * _dot(tc - ta, tc - ta)
    plane_ok = nn > 1e-10 * scale + 1e-30
    tri_pt = _safe_div(_dot(ta, normal), nn, 0.0)[:, None] * normal
    la = _safe_div(_dot(jnp.cross(tb - tri_pt, tc - tri_pt), normal), nn, 0.0)
    lb = _safe_div(_dot(jnp.cross(tc - tri_pt, ta - tri_pt), normal), nn, 0.0)
    lc = _safe_div(_dot(jnp.cross(ta - tri_pt, tb - tri_pt), normal), nn, 0.0)
    tri_ok = plane_ok & (la > 0.0) & (lb > 0.0) & (lc > 0.0)
    # The point itself as a convex combination, so that it lies in the hull (an upper bound).
    total = la + lb + lc
    total = jnp.where(jnp.abs(total) > 1e-30, total, 1.0)
    tri_pt = (la[:, None] * ta + lb[:, None] * tb + lc[:, None] * tc) / total[:, None]
    # Tetrahedron: does it contain the origin?
    m = (points[1:] - points[0]).T  # columns are edge vectors
    cof = jnp.stack(
        [jnp.cross(m[:, 1], m[:, 2]), jnp.cross(m[:, 2], m[:, 0]), jnp.cross(m[:, 0], m[:, 1])]
    )
    det_m = _dot(m[:, 0], cof[0])  # triple product
    scale = jnp.prod(_norm(m.T)) + 1e-30
    lam = _safe_div(cof @ (-points[0]), det_m, 0.0)
    tet_ok = (jnp.abs(det_m) > 1e-6 * scale) & jnp.all(lam > 0.0) & (jnp.sum(lam) < 1.0)
    candidates = jnp.concatenate([points, edge_pt, tri_pt, jnp.zeros((1, 3), points.dtype)], 0)
    d2 = jnp.concatenate(
        [
            vert_d2,
            jnp.where(edge_ok, _dot(edge_pt, edge_pt), jnp.inf),
            jnp.where(tri_ok, _dot(tri_pt, tri_pt), jnp.inf),
            jnp.where(tet_ok, 0.0, jnp.inf)[None],
        ]
    )
    best = jnp.argmin(d2)
    return candidates[best], points[jnp.asarray(_KEEP)[best]]


def _gjk(a: Shape, b: Shape, iterations: int) -> tuple[jax.Array, jax.Array]:
    """GJK on ``A - B``: (upper bound on the distance, last non-zero search direction)."""
    minkowski = lambda u: support(a, u) - support(b, -u)
    start, _ = _normalize(a.pos - b.pos)
    w0 = minkowski(-start)
    simplex = jnp.stack([w0, w0, w0])
    init = (simplex, w0, _norm(w0), w0)

    def body(_, carry):
        simplex, v, best, last_dir = carry
        w = minkowski(-v)
        v_new, simplex_new = _closest_on_simplex(jnp.concatenate([simplex, w[None]], 0))
        dist_new = _norm(v_new)
        touching = best <= _OVERLAP_TOLERANCE  # freeze once the origin is reached
        simplex = jnp.where(touching, simplex, simplex_new)
        v = jnp.where(touching, v, v_new)
        last_dir = jnp.where(dist_new > _OVERLAP_TOLERANCE, v_new, last_dir)
        return simplex, v, jnp.minimum(best, dist_new), last_dir

    _, _, best, last_dir = jax.lax.fori_loop(0, iterations, body, init, unroll=LOOP_UNROLL)
    return best, last_dir


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + np.sqrt(5.0)) * i
    rho = np.sqrt(1.0 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1).astype(np.float32)


_SPHERE_DIRECTIONS = _fibonacci_sphere(32)
_NM_STARTS = 2
_NM_SIMPLEX = np.array([[0.0, 0.0], [0.15, 0.0], [0.0, 0.15]], np.float32)


def _shape_axes(shape: Shape) -> jax.Array:
    if shape.kind == "box":
        return shape.rot.T
    return shape.rot.T[2:3]  # capsule / cylinder axis (sphere: harmless extra direction)


def _tangent_basis(u: jax.Array) -> tuple[jax.Array, jax.Array]:
    helper = jnp.where(jnp.abs(u[0]) < 0.9, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    t1, _ = _normalize(jnp.cross(u, helper))
    return t1, jnp.cross(u, t1)


def _sort3(x: jax.Array, f: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Order three simplex vertices by value (a 3-element sorting network; cheaper to
    compile than argsort)."""

    def swap(x, f, i, j):
        flip = f[j] < f[i]
        fi, fj = jnp.where(flip, f[j], f[i]), jnp.where(flip, f[i], f[j])
        xi, xj = jnp.where(flip, x[j], x[i]), jnp.where(flip, x[i], x[j])
        return x.at[i].set(xi).at[j].set(xj), f.at[i].set(fi).at[j].set(fj)

    x, f = swap(x, f, 0, 1)
    x, f = swap(x, f, 1, 2)
    return swap(x, f, 0, 1)


def _nelder_mead_max(g: Callable[[jax.Array], jax.Array], iterations: int) -> jax.Array:
    """Maximum found by a 2-D Nelder-Mead search (fixed iterations, branch-free) of ``g``,
    starting from the simplex ``_NM_SIMPLEX`` around the origin."""
    x = jnp.asarray(_NM_SIMPLEX)
    f = -jax.vmap(g)(x)  # minimise -g

    def body(_, carry):
        x, f = carry
        x, f = _sort3(x, f)
        centre = 0.5 * (x[0] + x[1])
        worst = x[2]
        xr = 2.0 * centre - worst
        fr = -g(xr)
        expand = fr < f[0]
        outside = (fr >= f[1]) & (fr < f[2])
        # Second probe: expansion, outside or inside contraction (only one is ever needed).
        coef = jnp.where(expand, 2.0, jnp.where(outside, 0.5, -0.5))
        x2 = centre + coef * (centre - worst)
        f2 = -g(x2)
        accept_second = jnp.where(expand, f2 < fr, jnp.where(outside, f2 <= fr, f2 < f[2]))
        reflect_only = (fr >= f[0]) & (fr < f[1])
        new_point = jnp.where(expand & ~accept_second, xr, x2)
        new_value = jnp.where(expand & ~accept_second, fr, f2)
        new_point = jnp.where(reflect_only, xr, new_point)
        new_value = jnp.where(reflect_only, fr, new_value)
        shrink = ~reflect_only & ~expand & ~accept_second
        shrunk = 0.5 * (x[0] + x[1:])
        f_shrunk = -jax.vmap(g)(shrunk)
        x_new = jnp.where(
            shrink, jnp.concatenate([x[:1], shrunk]), jnp.stack([x[0], x[1], new_point])
        )
        f_new = jnp.where(
            shrink, jnp.concatenate([f[:1], f_shrunk]), jnp.stack([f[0], f[1], new_value])
        )
        return x_new, f_new

    _, f = jax.lax.fori_loop(0, iterations, body, (x, f), unroll=LOOP_UNROLL)
    return -jnp.min(f)


def _max_separation(a: Shape, b: Shape, hint: jax.Array, iterations: int) -> jax.Array:
    """Lower bound of ``max_{|u|=1} sep(u)`` (= ``-PD`` when overlapping): the best of
    candidate directions (axes, their cross products, centre offsets, a Fibonacci sphere),
    then a Nelder-Mead search on the sphere from each of the best ``_NM_STARTS``."""
    axes_a, axes_b = _shape_axes(a), _shape_axes(b)
    cross = jnp.cross(axes_a[:, None, :], axes_b[None, :, :]).reshape(-1, 3)
    offset = b.pos - a.pos
    perp = [offset - _dot(offset, ax)[..., None] * ax for ax in (axes_a[-1], axes_b[-1])]
    raw = jnp.concatenate(
        [axes_a, axes_b, cross, jnp.stack([offset, perp[0], perp[1], -hint]), _SPHERE_DIRECTIONS]
    )
    dirs, _ = _normalize(raw)
    dirs = jnp.concatenate([dirs, -dirs])
    values = jax.vmap(lambda u: separation_along(a, b, u))(dirs)
    top, remaining = [], values
    for _ in range(_NM_STARTS):  # the best few directions (argmax passes; no sort)
        k = jnp.argmax(remaining)
        top.append(k)
        remaining = remaining.at[k].set(-jnp.inf)
    top = jnp.stack(top)

    def refine(u0):
        t1, t2 = _tangent_basis(u0)

        def g(x):
            u, _ = _normalize(u0 + x[0] * t1 + x[1] * t2)
            return separation_along(a, b, u)

        return _nelder_mead_max(g, iterations)

    return jnp.maximum(jnp.max(values), jnp.max(jax.vmap(refine)(dirs[top])))


def _sd_convex(a: Shape, b: Shape) -> jax.Array:
    """Any convex pair: GJK distance apart, support-direction search for ``-PD`` otherwise."""
    distance, last_dir = _gjk(a, b, GJK_ITERATIONS)
    hint, _ = _normalize(last_dir)
    penetration = jnp.minimum(_max_separation(a, b, hint, NELDER_MEAD_ITERATIONS), 0.0)
    return jnp.where(distance > _OVERLAP_TOLERANCE, distance, penetration)


def _kernel(kind_a: str, kind_b: str) -> tuple[Callable[[Shape, Shape], jax.Array], bool]:
    """The kernel for a pair and whether its arguments must be swapped."""
    order = {k: i for i, k in enumerate(KINDS)}
    swap = order[kind_a] > order[kind_b]
    lo, hi = (kind_b, kind_a) if swap else (kind_a, kind_b)
    if lo == "sphere":
        return _sd_sphere_any, swap
    if lo == "capsule":
        return (_sd_capsule_capsule if hi == "capsule" else _sd_capsule_convex), swap
    if lo == "box" and hi == "box":
        return _sd_box_box, swap
    return _sd_convex, swap  # box-cylinder, cylinder-cylinder


_SIGNATURE = "(3),(3,3),(3),(3),(3,3),(3)->()"


def _canonical_order(a: tuple[jax.Array, ...], b: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
    """``(*a, *b)`` or ``(*b, *a)``, whichever puts the lexicographically smaller of the
    flattened ``(pos, rot, size)`` first: the same kernel inputs for either argument order."""
    flat_a = jnp.concatenate([x.ravel() for x in a])
    flat_b = jnp.concatenate([x.ravel() for x in b])
    differ = flat_a != flat_b
    first = jnp.argmax(differ)
    swap = jnp.any(differ) & (flat_a[first] > flat_b[first])
    return tuple(jnp.where(swap, y, x) for x, y in zip(a + b, b + a))


def signed_distance(a: Shape, b: Shape) -> jax.Array:
    """Signed distance between two shapes (any kinds, either order), ``[...]``.

    Positive: the separation ``min |x - y|`` over ``x in a, y in b``; negative when they
    overlap (``-PD`` or the estimate described in the module docstring). Leading axes of
    ``a`` and ``b`` broadcast against each other.
    """
    _check_kind(a.kind)
    _check_kind(b.kind)
    kernel, swap = _kernel(a.kind, b.kind)
    first, second = (b, a) if swap else (a, b)

    def single(pa, ra, sa, pb, rb, sb):
        if first.kind == second.kind:  # same kind: a canonical order makes d(a, b) == d(b, a)
            pa, ra, sa, pb, rb, sb = _canonical_order((pa, ra, sa), (pb, rb, sb))
        return kernel(Shape(first.kind, pa, ra, sa), Shape(second.kind, pb, rb, sb))

    fn = jnp.vectorize(single, signature=_SIGNATURE)
    return fn(first.pos, first.rot, first.size, second.pos, second.rot, second.size)


def _insert_member_axis(shape: Shape, axis: int) -> Shape:
    """Insert a size-1 axis into the leading axes (``axis`` counted from the end, -1 or -2)."""
    return Shape(
        kind=shape.kind,
        pos=jnp.expand_dims(shape.pos, axis - 1),
        rot=jnp.expand_dims(shape.rot, axis - 2),
        size=jnp.expand_dims(shape.size, axis - 1),
    )


def pairwise_distance(a: Shape, b: Shape) -> jax.Array:
    """All pairs between members: ``a`` with leading axes ``[..., Na]`` and ``b`` with
    ``[..., Nb]`` give ``[..., Na, Nb]`` (the ``...`` broadcast, e.g. environments)."""
    return signed_distance(_insert_member_axis(a, -1), _insert_member_axis(b, -2))


def _as_list(shapes: Shape | Sequence[Shape]) -> list[Shape]:
    return [shapes] if isinstance(shapes, Shape) else list(shapes)


def min_distance_to_each(set_a: Shape | Sequence[Shape], b: Shape) -> jax.Array:
    """For each member of ``b`` (``[..., Nb]``), the minimum signed distance to any member of
    any batch in ``set_a`` (each ``[..., Na_i]``): ``[..., Nb]``."""
    per_batch = [jnp.min(pairwise_distance(a, b), axis=-2) for a in _as_list(set_a)]
    if not per_batch:
        raise ValueError("set_a needs at least one shape batch")
    return jnp.min(jnp.stack(per_batch), axis=0)


def min_distance(
    set_a: Shape | Sequence[Shape],
    set_b: Shape | Sequence[Shape],
    mask_b: jax.Array | Sequence[jax.Array] | None = None,
    masked_value: float = MASKED_DISTANCE,
) -> jax.Array:
    """``d_min(A, B) = min_{a in A, b in B, mask(b)} d(a, b)`` over sets of shape batches.

    ``set_a`` / ``set_b``: a :class:`Shape` batch or a list of them (one per kind), each with
    its members on the last leading axis (``[..., N]``; the ``...`` axes, e.g. environments,
    broadcast). ``mask_b``: one ``[..., Nb_j]`` array per batch of ``set_b`` (bool, or float
    > 0.5 is on); members masked out contribute ``masked_value`` (finite, so
    ``h = d_min - d_thresh`` stays finite when nothing is designated). Returns ``[...]``.
    Safe Grab / Safe Wipe: ``h = min_distance(manipulator, obstacles, designated) - 0.02``.
    """
    list_a, list_b = _as_list(set_a), _as_list(set_b)
    if not list_a or not list_b:
        raise ValueError("min_distance needs at least one shape batch in each set")
    if mask_b is None:
        masks: list[jax.Array | None] = [None] * len(list_b)
    elif isinstance(mask_b, (list, tuple)):
        masks = list(mask_b)
    else:
        masks = [mask_b]
    if len(masks) != len(list_b):
        raise ValueError(
            f"mask_b needs one mask per batch of set_b ({len(list_b)}), got {len(masks)}"
        )
    results = []
    for b, mask in zip(list_b, masks):
        d = min_distance_to_each(list_a, b)
        if mask is not None:
            mask = jnp.asarray(mask)
            on = mask if mask.dtype == jnp.bool_ else mask > 0.5
            d = jnp.where(on, d, masked_value)
        results.append(jnp.min(d, axis=-1))
    return jnp.min(jnp.stack(results), axis=0)
