"""Signed distances between primitive shapes agree with brute force (``mjx_hj.envs.distances``).

References, all float64 numpy/scipy:

- surface sampling: points on the surface of each shape (spacing ``SPACING``) against the exact
  point SDF of the other shape, and surface cloud against surface cloud (k-d tree); both are
  upper bounds of the separation that converge to it, so ``ours <= brute`` and
  ``brute - ours <= 1 mm``;
- SLSQP on ``min |x - y|^2`` over the two shapes' cores (point, segment, box, cylinder), minus
  the radii: the separation to ~1e-8 m, checked to ``1e-4`` m;
- penetration: ``-PD = max_{|u|=1} sep(u)`` from a dense Fibonacci sphere of directions plus
  local refinement; box-box and sphere-X must match it, GJK pairs must not exceed it.

``python tests/test_distances.py --accuracy 2000`` prints the worst errors per pair kind over
many random poses (the figures quoted in ``envs/distances.py``).
"""

import mjx_hj  # noqa: F401

import argparse
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mjx_hj.envs import distances as D

KINDS = D.KINDS
PAIRS = list(itertools.combinations_with_replacement(KINDS, 2))  # 10 unordered kinds
BATCH = 48  # every jitted call in this file uses this batch: one compile per pair kind
SPACING = 0.003  # surface sampling step (m)


# ----------------------------------------------------------------------------- numpy reference


def np_local(point, pos, rot):
    return (point - pos) @ rot


def np_sdf(kind, point, pos, rot, size):
    """Exact point signed distance in float64 (independent re-implementation)."""
    q = np_local(np.asarray(point, np.float64), pos, rot)
    if kind == "sphere":
        return np.linalg.norm(q, axis=-1) - size[0]
    if kind == "capsule":
        z = np.clip(q[..., 2], -size[1], size[1])
        q = q.copy()
        q[..., 2] -= z
        return np.linalg.norm(q, axis=-1) - size[0]
    if kind == "box":
        d = np.abs(q) - size
        return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(d.max(-1), 0.0)
    if kind == "cylinder":
        dr = np.linalg.norm(q[..., :2], axis=-1) - size[0]
        dz = np.abs(q[..., 2]) - size[1]
        out = np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
        return out + np.minimum(np.maximum(dr, dz), 0.0)
    raise ValueError(kind)


def _grid(lo, hi, step):
    return np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / step)) + 1))


def _disk(radius, z, step):
    pts = [np.array([[0.0, 0.0, z]])]
    for rho in _grid(0.0, radius, step)[1:]:
        n = max(3, int(np.ceil(2 * np.pi * rho / step)))
        th = np.linspace(0, 2 * np.pi, n, endpoint=False)
        pts.append(np.stack([rho * np.cos(th), rho * np.sin(th), np.full(n, z)], 1))
    return np.concatenate(pts)


def _tube(radius, half, step):
    n = max(3, int(np.ceil(2 * np.pi * radius / step)))
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    zs = _grid(-half, half, step) if half > 0 else np.zeros(1)
    t, z = np.meshgrid(th, zs)
    return np.stack([radius * np.cos(t), radius * np.sin(t), z], -1).reshape(-1, 3)


def _sphere_points(radius, step):
    n = max(8, int(np.ceil(4 * np.pi * radius**2 / step**2 * 1.2)))
    return radius * D._fibonacci_sphere(n).astype(np.float64)


def surface_points(kind, pos, rot, size, step=SPACING):
    """Points on the surface of a shape, roughly ``step`` apart, world frame."""
    if kind == "sphere":
        local = _sphere_points(size[0], step)
    elif kind == "capsule":
        ball = _sphere_points(size[0], step)
        ball[:, 2] += np.where(ball[:, 2] >= 0, size[1], -size[1])
        local = np.concatenate([_tube(size[0], size[1], step), ball])
    elif kind == "box":
        faces = []
        for axis in range(3):
            u, v = [k for k in range(3) if k != axis]
            gu, gv = np.meshgrid(_grid(-size[u], size[u], step), _grid(-size[v], size[v], step))
            for sign in (-1.0, 1.0):
                p = np.zeros(gu.shape + (3,))
                p[..., u], p[..., v], p[..., axis] = gu, gv, sign * size[axis]
                faces.append(p.reshape(-1, 3))
        local = np.concatenate(faces)
    elif kind == "cylinder":
        local = np.concatenate(
            [
                _tube(size[0], size[1], step),
                _disk(size[0], size[1], step),
                _disk(size[0], -size[1], step),
            ]
        )
    else:
        raise ValueError(kind)
    return pos + local @ rot.T


def np_support(kind, pos, rot, size, u):
    """Support points for unit directions ``u [n, 3]`` (float64)."""
    ul = u @ rot
    sgn = np.where(ul >= 0, 1.0, -1.0)
    if kind == "sphere":
        return pos + size[0] * u
    if kind == "box":
        return pos + (sgn * size) @ rot.T
    cap = pos + (sgn[:, 2:3] * size[1]) * rot[:, 2]
    if kind == "capsule":
        return cap + size[0] * u
    radial = ul.copy()
    radial[:, 2] = 0.0
    n = np.linalg.norm(radial, axis=1, keepdims=True)
    radial = np.where(n > 1e-15, radial / np.maximum(n, 1e-300), 0.0)
    return cap + size[0] * (radial @ rot.T)


def np_separation(a, b, u):
    sa = np_support(*a, u)
    sb = np_support(*b, -u)
    return np.sum(u * sb, 1) - np.sum(u * sa, 1)


_DENSE_DIRECTIONS = D._fibonacci_sphere(60000).astype(np.float64)


def reference_max_separation(a, b):
    """``max_{|u|=1} sep(u)`` (= signed distance; ``-PD`` when overlapping): dense sphere,
    then Nelder-Mead refinement from the best few directions."""
    vals = np_separation(a, b, _DENSE_DIRECTIONS)
    best = vals.max()
    for k in np.argsort(vals)[-4:]:
        u0 = _DENSE_DIRECTIONS[k]
        th0, ph0 = np.arccos(np.clip(u0[2], -1, 1)), np.arctan2(u0[1], u0[0])

        def neg(x):
            u = np.array([[np.sin(x[0]) * np.cos(x[1]), np.sin(x[0]) * np.sin(x[1]), np.cos(x[0])]])
            return -np_separation(a, b, u)[0]

        res = minimize(
            neg, [th0, ph0], method="Nelder-Mead", options={"xatol": 1e-9, "fatol": 1e-12}
        )
        best = max(best, -res.fun)
    return best


_RADIUS_KINDS = {"sphere", "capsule"}


def _core_dim(kind):
    return {"sphere": 0, "capsule": 1, "box": 3, "cylinder": 3}[kind]


def _core_point(kind, pos, rot, size, x):
    if kind == "sphere":
        return pos
    if kind == "capsule":
        return pos + x[0] * rot[:, 2]
    return pos + rot @ x


def _core_jac(kind, rot):
    if kind == "sphere":
        return np.zeros((3, 0))
    if kind == "capsule":
        return rot[:, 2:3]
    return rot


def _core_bounds(kind, size):
    if kind == "sphere":
        return []
    if kind == "capsule":
        return [(-size[1], size[1])]
    if kind == "box":
        return [(-s, s) for s in size]
    return [(-size[0], size[0]), (-size[0], size[0]), (-size[1], size[1])]


def reference_separation(a, b):
    """Separation of two shapes by SLSQP over their cores (float64), minus the radii."""
    ka, kb = a[0], b[0]
    na, nb = _core_dim(ka), _core_dim(kb)
    ja, jb = _core_jac(ka, a[2]), _core_jac(kb, b[2])

    def gap(z):
        return _core_point(*a, z[:na]) - _core_point(*b, z[na:])

    def obj(z):
        g = gap(z)
        return g @ g, np.concatenate([2 * ja.T @ g, -2 * jb.T @ g])

    cons = []
    for kind, size, off in ((ka, a[3], 0), (kb, b[3], na)):
        if kind == "cylinder":
            cons.append(
                {
                    "type": "ineq",
                    "fun": lambda z, s=size, o=off: s[0] ** 2 - z[o] ** 2 - z[o + 1] ** 2,
                    "jac": lambda z, o=off, n=na + nb: (
                        np.eye(n)[o] * (-2 * z[o]) + np.eye(n)[o + 1] * (-2 * z[o + 1])
                    ),
                }
            )
    bounds = _core_bounds(ka, a[3]) + _core_bounds(kb, b[3])
    radii = (a[3][0] if ka in _RADIUS_KINDS else 0.0) + (b[3][0] if kb in _RADIUS_KINDS else 0.0)
    if na + nb == 0:
        return np.linalg.norm(a[1] - b[1]) - radii
    best = np.inf
    rng = np.random.default_rng(0)
    for start in range(3):
        z0 = (
            np.zeros(na + nb)
            if start == 0
            else np.array([rng.uniform(lo, hi) * 0.5 for lo, hi in bounds])
        )
        res = minimize(
            obj,
            z0,
            jac=True,
            bounds=bounds,
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-16, "maxiter": 500},
        )
        z = np.array([np.clip(v, lo, hi) for v, (lo, hi) in zip(res.x, bounds)])
        for kind, size, off in ((ka, a[3], 0), (kb, b[3], na)):
            if kind == "cylinder":  # project back into the disk (SLSQP may sit 1e-12 outside)
                rho = np.hypot(z[off], z[off + 1])
                if rho > size[0]:
                    z[off : off + 2] *= size[0] / rho
        best = min(best, np.linalg.norm(gap(z)))
    return best - radii


def brute_surface(a, b, step=SPACING):
    """``min(min_{x in dA} sdf_B(x), min_{y in dB} sdf_A(y))`` and the cloud-to-cloud distance."""
    pa, pb = surface_points(*a, step=step), surface_points(*b, step=step)
    via_sdf = min(np_sdf(*b[:1], pa, *b[1:]).min(), np_sdf(*a[:1], pb, *a[1:]).min())
    cloud, _ = cKDTree(pb).query(pa, k=1)
    return via_sdf, cloud.min()


# ----------------------------------------------------------------------------- random scenes


def random_shape(kind, rng, centre=(0.0, 0.0, 0.0)):
    rot = Rotation.random(random_state=rng).as_matrix()
    if kind == "sphere":
        size = np.array([rng.uniform(0.01, 0.08), 0.0, 0.0])
    elif kind in ("capsule", "cylinder"):
        size = np.array(
            [rng.uniform(0.01, 0.07), rng.uniform(0.0 if kind == "capsule" else 0.01, 0.15), 0.0]
        )
    else:
        size = rng.uniform(0.01, 0.12, 3)
    return (kind, np.asarray(centre, np.float64), rot, size)


def random_pair(kind_a, kind_b, rng, overlap):
    """Two shapes with B moved along a random direction until the wanted gap (or overlap)."""
    a = random_shape(kind_a, rng)
    b = random_shape(kind_b, rng)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    # Bisection on the centre distance for a target reference separation.
    target = -rng.uniform(0.002, 0.03) if overlap else rng.uniform(0.001, 0.1)
    lo, hi = 0.0, 1.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        bb = (b[0], a[1] + mid * u, b[2], b[3])
        if reference_max_separation_fast(a, bb) < target:
            lo = mid
        else:
            hi = mid
    return a, (b[0], a[1] + hi * u, b[2], b[3])


_COARSE_DIRECTIONS = D._fibonacci_sphere(3000).astype(np.float64)


def reference_max_separation_fast(a, b):
    return np_separation(a, b, _COARSE_DIRECTIONS).max()


def to_batch(shapes):
    """Stack numpy shape tuples (one kind) into a float32 :class:`Shape` of ``BATCH`` rows."""
    kind = shapes[0][0]
    reps = int(np.ceil(BATCH / len(shapes)))
    rows = (list(shapes) * reps)[:BATCH]
    return D.Shape(
        kind=kind,
        pos=jnp.asarray(np.stack([s[1] for s in rows]), jnp.float32),
        rot=jnp.asarray(np.stack([s[2] for s in rows]), jnp.float32),
        size=jnp.asarray(np.stack([s[3] for s in rows]), jnp.float32),
    )


@pytest.fixture(scope="module")
def pair_fn():
    """``(d(a, b), d(b, a))`` for lists of numpy shapes, through one jitted ``vmap`` per pair
    kind at batch ``BATCH`` (longer lists go in chunks)."""
    fn = jax.jit(jax.vmap(lambda a, b: (D.signed_distance(a, b), D.signed_distance(b, a))))

    def call(a_shapes, b_shapes):
        d_ab, d_ba = [], []
        for start in range(0, len(a_shapes), BATCH):
            part_a, part_b = a_shapes[start : start + BATCH], b_shapes[start : start + BATCH]
            ab, ba = fn(to_batch(part_a), to_batch(part_b))
            d_ab.append(np.asarray(ab, np.float64)[: len(part_a)])
            d_ba.append(np.asarray(ba, np.float64)[: len(part_a)])
        return np.concatenate(d_ab), np.concatenate(d_ba)

    return call


@pytest.fixture(scope="module")
def random_cases():
    """Per unordered pair kind: separated and overlapping random poses (fixed seed)."""
    rng = np.random.default_rng(1234)
    cases = {}
    for ka, kb in PAIRS:
        apart = [random_pair(ka, kb, rng, overlap=False) for _ in range(8)]
        inside = [random_pair(ka, kb, rng, overlap=True) for _ in range(6)]
        cases[(ka, kb)] = (apart, inside)
    return cases


# ----------------------------------------------------------------------------- tests


@pytest.mark.parametrize("kind_a,kind_b", PAIRS, ids=[f"{a}-{b}" for a, b in PAIRS])
def test_random_poses_match_brute_force(kind_a, kind_b, pair_fn, random_cases):
    apart, inside = random_cases[(kind_a, kind_b)]
    cases = apart + inside
    d_ab, d_ba = pair_fn([c[0] for c in cases], [c[1] for c in cases])
    assert np.all(np.isfinite(d_ab)) and np.all(np.isfinite(d_ba))
    np.testing.assert_array_equal(d_ab, d_ba)  # symmetric, both orders
    for (a, b), ours in zip(apart, d_ab[: len(apart)]):
        via_sdf, cloud = brute_surface(a, b)
        exact = reference_separation(a, b)
        assert ours <= via_sdf + 1e-5 and ours <= cloud + 1e-5, (ours, via_sdf, cloud)
        assert via_sdf - ours <= 1e-3 and cloud - ours <= 1e-3, (ours, via_sdf, cloud)
        assert abs(ours - exact) <= 1e-4, (ours, exact)
    for (a, b), ours in zip(inside, d_ab[len(apart) :]):
        assert ours < 0.0
        minus_pd = reference_max_separation(a, b)  # exact signed distance (-PD)
        if "sphere" in (kind_a, kind_b) or (kind_a, kind_b) == ("box", "box"):
            assert abs(ours - minus_pd) <= 1e-4, (ours, minus_pd)
        elif "capsule" in (kind_a, kind_b):
            # Segment-based value: between -PD and 0, equal to -PD while the core is outside.
            assert minus_pd - 1e-4 <= ours < 0.0, (ours, minus_pd)
        else:  # GJK pairs: a lower bound of -PD, within 1 mm of it
            assert minus_pd - 1e-3 <= ours <= minus_pd + 1e-5, (ours, minus_pd)


def _aligned(kind, pos, size, rot=None):
    rot = np.eye(3) if rot is None else rot
    size = np.concatenate([np.asarray(size, np.float64), np.zeros(3 - len(size))])
    return (kind, np.asarray(pos, np.float64), np.asarray(rot, np.float64), size)


def _rz(angle):
    return Rotation.from_euler("z", angle).as_matrix()


def _rx(angle):
    return Rotation.from_euler("x", angle).as_matrix()


def test_closed_form_cases(pair_fn):
    box = _aligned("box", [0, 0, 0], [0.1, 0.05, 0.02])
    # Axis-aligned boxes at a known gap along x, and rotated about x (the gap is unchanged).
    gaps = [0.0005, 0.01, 0.0731]
    boxes = [_aligned("box", [0.1 + 0.03 + g, 0.01, 0.0], [0.03, 0.03, 0.03]) for g in gaps]
    boxes += [
        _aligned("box", [0.1 + 0.03 + g, 0.0, 0.0], [0.03, 0.03, 0.03], _rx(0.7)) for g in gaps
    ]
    d, _ = pair_fn([box] * len(boxes), boxes)
    np.testing.assert_allclose(d, gaps + gaps, atol=2e-6)
    # Cube turned 45 degrees about z: its vertical edge faces the box: gap - (sqrt2 - 1) * 0.03.
    turned = _aligned("box", [0.2, 0.0, 0.0], [0.03, 0.03, 0.03], _rz(np.pi / 4))
    d, _ = pair_fn([box], [turned])
    np.testing.assert_allclose(d, [0.2 - 0.1 - np.sqrt(2) * 0.03], atol=2e-6)
    # Edge-edge: two boxes with crossed top/bottom edges (cube rotated 45 deg about x above
    # a cube rotated 45 deg about y): gap between the edges.
    lower = _aligned(
        "box", [0, 0, 0], [0.02, 0.02, 0.02], Rotation.from_euler("y", np.pi / 4).as_matrix()
    )
    upper = _aligned("box", [0, 0, 0.08], [0.02, 0.02, 0.02], _rx(np.pi / 4))
    d, _ = pair_fn([lower], [upper])
    np.testing.assert_allclose(d, [0.08 - 2 * 0.02 * np.sqrt(2)], atol=2e-6)
    # Capsule lying parallel to the top face of the box: gap = z - r - half-height.
    caps = [
        _aligned(
            "capsule",
            [0.02, 0.0, 0.02 + 0.01 + g],
            [0.01, 0.08],
            _rz(0.3) @ Rotation.from_euler("y", np.pi / 2).as_matrix(),
        )
        for g in gaps
    ]
    d, _ = pair_fn(caps, [box] * 3)
    np.testing.assert_allclose(d, gaps, atol=2e-6)
    # Capsule end-on towards a cylinder's side, and cylinder caps stacked coaxially.
    cyl = _aligned("cylinder", [0, 0, 0], [0.04, 0.1])
    end_on = _aligned(
        "capsule",
        [0.04 + 0.05 + 0.01 + 0.02, 0, 0.03],
        [0.01, 0.05],
        Rotation.from_euler("y", np.pi / 2).as_matrix(),
    )
    d, _ = pair_fn([end_on], [cyl])
    np.testing.assert_allclose(d, [0.02], atol=2e-6)
    stacked = _aligned("cylinder", [0.01, 0.0, 0.1 + 0.05 + 0.013], [0.03, 0.05], _rz(1.0))
    d, _ = pair_fn([cyl], [stacked])
    np.testing.assert_allclose(d, [0.013], atol=2e-6)
    # Parallel cylinders side by side: centre distance - radii.
    side = _aligned("cylinder", [0.0, 0.04 + 0.03 + 0.021, 0.05], [0.03, 0.05])
    d, _ = pair_fn([cyl], [side])
    np.testing.assert_allclose(d, [0.021], atol=5e-6)
    # Box face against the cylinder side; a box edge (box turned 45 deg about y) above the
    # cap; an axis-aligned box whose lower edge passes the rim at (dx, dz) = (6, 8) mm.
    face = _aligned("box", [0.04 + 0.02 + 0.017, 0.0, 0.0], [0.02, 0.05, 0.05])
    above = _aligned(
        "box",
        [0.01, 0.0, 0.15],
        [0.02, 0.02, 0.02],
        Rotation.from_euler("y", np.pi / 4).as_matrix(),
    )
    rim = _aligned("box", [0.04 + 0.02 + 0.006, 0.0, 0.1 + 0.02 + 0.008], [0.02, 0.02, 0.02])
    d, _ = pair_fn([face, above, rim], [cyl] * 3)
    np.testing.assert_allclose(d, [0.017, 0.05 - 0.02 * np.sqrt(2), 0.01], atol=5e-6)
    # Overlap: axis-aligned boxes pushed together by 1 cm report -0.01 (exact PD).
    pushed = _aligned("box", [0.1 + 0.03 - 0.01, 0.0, 0.0], [0.03, 0.03, 0.03])
    d, _ = pair_fn([box], [pushed])
    np.testing.assert_allclose(d, [-0.01], atol=2e-6)


def test_point_sdfs_match_numpy():
    rng = np.random.default_rng(7)
    points = rng.uniform(-0.2, 0.2, (500, 3))
    for kind in KINDS:
        shape = random_shape(kind, rng, centre=rng.uniform(-0.05, 0.05, 3))
        jshape = D.make_shape(kind, shape[1], shape[3], shape[2])
        ours = np.asarray(D.point_signed_distance(jnp.asarray(points, jnp.float32), jshape))
        np.testing.assert_allclose(ours, np_sdf(kind, points, *shape[1:]), atol=2e-6)
    with pytest.raises(ValueError, match="accepted kinds: sphere, capsule, box, cylinder"):
        D.make_shape("cone", np.zeros(3), [0.1])


def test_overlap_monotone(pair_fn):
    """Pushing B deeper into A along a line lowers the value (for every pair kind)."""
    rng = np.random.default_rng(5)
    depths = np.linspace(-0.01, 0.04, 6)  # how far past first contact
    for ka, kb in PAIRS:
        a, b = random_pair(ka, kb, rng, overlap=False)
        u = (b[1] - a[1]) / np.linalg.norm(b[1] - a[1])
        gap = reference_max_separation_fast(a, b)
        bs = [(b[0], b[1] - (gap + s) * u, b[2], b[3]) for s in depths]
        d, _ = pair_fn([a] * len(bs), bs)
        assert np.all(np.diff(d) < 0), (ka, kb, d)
        assert d[0] > 0 and d[-1] < 0, (ka, kb, d)


def test_no_nan_on_degenerate_input(pair_fn):
    zero_rot = np.zeros((3, 3))
    eye = np.eye(3)
    degenerate = {
        "sphere": [
            _aligned("sphere", [0, 0, 0], [0.0, 0, 0]),
            _aligned("sphere", [0, 0, 0], [0.05, 0, 0], zero_rot),
        ],
        "capsule": [
            _aligned("capsule", [0, 0, 0], [0.0, 0.0, 0]),
            _aligned("capsule", [0, 0, 0], [0.02, 0.0, 0], zero_rot),
        ],
        "box": [
            _aligned("box", [0, 0, 0], [0.0, 0.0, 0.0]),
            _aligned("box", [0, 0, 0], [0.05, 0.05, 0.05], zero_rot),
        ],
        "cylinder": [
            _aligned("cylinder", [0, 0, 0], [0.0, 0.0, 0]),
            _aligned("cylinder", [0, 0, 0], [0.03, 0.05, 0], zero_rot),
        ],
    }
    for ka, kb in PAIRS:
        # coincident centres, zero sizes, zero rotations, and a normal shape at the same place
        a_list = degenerate[ka] + [_aligned(ka, [0, 0, 0], [0.03, 0.04, 0.05], eye)]
        b_list = degenerate[kb] + [_aligned(kb, [0, 0, 0], [0.03, 0.04, 0.05], eye)]
        pairs = list(itertools.product(a_list, b_list))
        d_ab, d_ba = pair_fn([p[0] for p in pairs], [p[1] for p in pairs])
        assert np.all(np.isfinite(d_ab)) and np.all(np.isfinite(d_ba)), (ka, kb, d_ab, d_ba)
        # Two points at the same place are at distance 0.
        assert abs(d_ab[0]) < 1e-6, (ka, kb, d_ab[0])


def _manipulator_and_obstacles(rng, envs):
    """A random 'arm' (6 capsules + 3 boxes) and obstacles (2 boxes + 1 cylinder) per env."""

    def batch(kind, n, lo, hi, size_lo, size_hi):
        pos = rng.uniform(lo, hi, (envs, n, 3))
        rot = Rotation.random(envs * n, random_state=rng).as_matrix().reshape(envs, n, 3, 3)
        size = rng.uniform(size_lo, size_hi, (envs, n, 3))
        return D.from_geom(kind, pos, rot.reshape(envs, n, 9), size)

    arm = [batch("capsule", 6, -0.2, 0.2, 0.02, 0.08), batch("box", 3, -0.2, 0.2, 0.01, 0.05)]
    obstacles = [
        batch("box", 2, -0.3, 0.3, 0.02, 0.08),
        batch("cylinder", 1, -0.3, 0.3, 0.02, 0.08),
    ]
    return arm, obstacles


def _member(shape, e, i):
    return (
        shape.kind,
        np.asarray(shape.pos[e, i], np.float64),
        np.asarray(shape.rot[e, i], np.float64),
        np.asarray(shape.size[e, i], np.float64),
    )


def test_min_distance_batches_and_masks(pair_fn):
    rng = np.random.default_rng(3)
    envs = 4
    arm, obstacles = _manipulator_and_obstacles(rng, envs)
    masks = [jnp.asarray(rng.uniform(size=(envs, 2)) > 0.5), jnp.asarray(np.ones((envs, 1)) > 0)]
    masks[0] = masks[0].at[0].set(False)  # env 0: boxes masked out
    fn = jax.jit(D.min_distance)
    got = np.asarray(fn(arm, obstacles, masks))
    assert got.shape == (envs,)
    # The same minimum from every single pair (the vmapped pair kernels), masked in numpy.
    best = np.full(envs, np.inf)
    per_obstacle = [np.full((envs, b.batch_shape[1]), np.inf) for b in obstacles]
    for a in arm:
        for k, (b, m) in enumerate(zip(obstacles, masks)):
            index = list(
                itertools.product(range(envs), range(a.batch_shape[1]), range(b.batch_shape[1]))
            )
            d, _ = pair_fn(
                [_member(a, e, i) for e, i, _ in index], [_member(b, e, j) for e, _, j in index]
            )
            for (e, i, j), dij in zip(index, d):
                per_obstacle[k][e, j] = min(per_obstacle[k][e, j], dij)
                if bool(m[e, j]):
                    best[e] = min(best[e], dij)
    np.testing.assert_allclose(got, best, atol=1e-6)
    # Everything masked out: the finite masked value; only the cylinder: its own minimum.
    none = [jnp.zeros((envs, 2), bool), jnp.zeros((envs, 1), bool)]
    np.testing.assert_allclose(np.asarray(fn(arm, obstacles, none)), D.MASKED_DISTANCE)
    only_cylinder = np.asarray(fn(arm, obstacles, [none[0], masks[1]]))
    np.testing.assert_allclose(only_cylinder, per_obstacle[1][:, 0], atol=1e-6)
    # Per-obstacle minima (one entry per member) and float masks behave the same.
    each = np.asarray(jax.jit(D.min_distance_to_each)(arm, obstacles[0]))
    assert each.shape == (envs, 2)
    np.testing.assert_allclose(each, per_obstacle[0], atol=1e-6)
    # Float masks (> 0.5 is on) and single batches instead of lists (spheres: closed form).
    balls = D.make_shape(
        "sphere", np.array([[0.0, 0, 0], [0.5, 0, 0], [1.0, 0, 0]]), np.full((3, 1), 0.1)
    )
    probe = D.make_shape("sphere", np.array([[0.0, 0.5, 0]]), np.full((1, 1), 0.1))
    d = D.min_distance(probe, balls, jnp.array([0.0, 1.0, 1.0]))
    np.testing.assert_allclose(d, np.hypot(0.5, 0.5) - 0.2, atol=1e-6)


def test_constructors_validate():
    shape = D.from_geom(
        "box", np.zeros((4, 3)), np.tile(np.eye(3).ravel(), (4, 1)), np.full((4, 3), 0.1)
    )
    assert shape.batch_shape == (4,) and shape.rot.shape == (4, 3, 3)
    stacked = D.stack_shapes([D.make_shape("capsule", np.zeros(3), [0.1, 0.2])] * 3)
    assert stacked.batch_shape == (3,)
    with pytest.raises(ValueError, match="one kind"):
        D.stack_shapes(
            [
                D.make_shape("box", np.zeros(3), [0.1] * 3),
                D.make_shape("sphere", np.zeros(3), [0.1]),
            ]
        )
    with pytest.raises(ValueError, match="xmat"):
        D.from_geom("box", np.zeros(3), np.eye(2), np.ones(3))
    with pytest.raises(ValueError, match="one mask per batch"):
        D.min_distance([shape], [shape, shape], [jnp.ones(4, bool)])


# ----------------------------------------------------------------------------- accuracy survey


def measure_accuracy(n: int, seed: int = 0) -> None:
    """Print worst errors per pair kind over ``n`` random separated and overlapping poses."""
    rng = np.random.default_rng(seed)
    fn = jax.jit(lambda a, b: D.signed_distance(a, b))
    print(
        f"{'pair':20s} {'apart: max|ours-ref|':>21s} {'max(ours-ref)':>14s} "
        f"{'overlap: min(ours+PD)':>22s} {'max(ours+PD)':>13s}"
    )
    for ka, kb in PAIRS:
        apart = [random_pair(ka, kb, rng, overlap=False) for _ in range(n)]
        inside = [random_pair(ka, kb, rng, overlap=True) for _ in range(max(1, n // 4))]
        errs, over = [], []
        for chunk in range(0, len(apart), BATCH):
            part = apart[chunk : chunk + BATCH]
            d = np.asarray(fn(to_batch([p[0] for p in part]), to_batch([p[1] for p in part])))[
                : len(part)
            ]
            errs += [float(di) - reference_separation(a, b) for di, (a, b) in zip(d, part)]
        for chunk in range(0, len(inside), BATCH):
            part = inside[chunk : chunk + BATCH]
            d = np.asarray(fn(to_batch([p[0] for p in part]), to_batch([p[1] for p in part])))[
                : len(part)
            ]
            over += [float(di) - reference_max_separation(a, b) for di, (a, b) in zip(d, part)]
        errs, over = np.array(errs), np.array(over)
        print(
            f"{ka + '-' + kb:20s} {np.abs(errs).max():21.2e} {errs.max():14.2e} "
            f"{over.min():22.2e} {over.max():13.2e}",
            flush=True,
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--accuracy", type=int, default=200, help="random poses per pair kind")
    args = parser.parse_args()
    t0 = time.time()
    measure_accuracy(args.accuracy)
    print(f"{time.time() - t0:.1f} s")
