"""Micro-benchmark: manipulator-vs-obstacles minimum signed distance, batched.

One evaluation is one environment's ``d_min(manipulator + grasped object, designated
obstacles)``: 8 link capsules, hand box, 2 finger-pad boxes and a grasped cube (12 shapes)
against a milk box, a book (boxes) and a wine bottle (cylinder), 36 pair distances, with a
random designation mask. Prints compile time and evaluations/s on the current JAX backend.

    python scripts/bench_distances.py --batch 4096 [--repeats 20] [--json]
"""

from __future__ import annotations

import mjx_hj  # noqa: F401  (XLA flags before jax)

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from mjx_hj.envs import distances


def random_rotations(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Uniform random rotation matrices (via normalised quaternions)."""
    q = rng.normal(size=shape + (4,))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(shape + (3, 3))


def make_scene(batch: int, seed: int = 0):
    """Random manipulator / obstacle shapes for ``batch`` environments and obstacle masks."""
    rng = np.random.default_rng(seed)

    def shapes(kind, n, centre, spread, size):
        pos = np.asarray(centre) + rng.uniform(-spread, spread, (batch, n, 3))
        sizes = np.broadcast_to(np.asarray(size, np.float32), (batch, n, 3))
        return distances.from_geom(kind, pos, random_rotations(rng, (batch, n)), sizes)

    manipulator = [
        shapes("capsule", 8, (0.3, 0.0, 0.5), 0.25, (0.05, 0.08, 0.0)),  # Panda links
        shapes("box", 4, (0.5, 0.0, 0.2), 0.1, (0.03, 0.03, 0.03)),  # hand, 2 pads, cube
    ]
    obstacles = [
        shapes("box", 2, (0.5, 0.0, 0.1), 0.2, (0.04, 0.04, 0.1)),  # milk box, black book
        shapes("cylinder", 1, (0.5, 0.0, 0.15), 0.2, (0.04, 0.15, 0.0)),  # wine bottle
    ]
    masks = [
        jnp.asarray(rng.uniform(size=(batch, 2)) > 0.5),
        jnp.asarray(rng.uniform(size=(batch, 1)) > 0.5),
    ]
    return manipulator, obstacles, masks


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    manipulator, obstacles, masks = make_scene(args.batch)
    fn = jax.jit(distances.min_distance)
    t0 = time.perf_counter()
    compiled = fn.lower(manipulator, obstacles, masks).compile()
    compile_s = time.perf_counter() - t0
    compiled(manipulator, obstacles, masks).block_until_ready()  # warm-up
    t0 = time.perf_counter()
    for _ in range(args.repeats):
        out = compiled(manipulator, obstacles, masks)
    out.block_until_ready()
    per_call = (time.perf_counter() - t0) / args.repeats
    pairs = sum(a.batch_shape[-1] for a in manipulator) * sum(b.batch_shape[-1] for b in obstacles)
    result = {
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind),
        "batch": args.batch,
        "pairs_per_evaluation": pairs,
        "compile_s": round(compile_s, 2),
        "ms_per_call": round(per_call * 1e3, 3),
        "evaluations_per_s": round(args.batch / per_call),
        "pair_distances_per_s": round(args.batch * pairs / per_call),
        "finite": bool(np.all(np.isfinite(np.asarray(out)))),
    }
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:22s} {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
