"""Micro-benchmark: drawing the dataset's diagnostic captions onto its camera videos (CPU).

Times ``overlay_text`` (``mjx_hj.envs.video``, or the module file given by ``--impl``) on one
trajectory's frames, ``T`` instants x ``V`` views of ``H x W`` (default 170 x 6 x 256 x 256, as
``write_camera_videos`` gets them in a dataset build), with the captions the build draws
(``mjx_hj.dataset.build.diagnostic_captions``: step, grasp, three obstacle distances, FAILURE).
Prints the best of ``--repeats`` calls in ms per instant, and its split into the part paid once
per instant (text drawing: layout, glyphs, coverage) and the part paid per view (blending the
caption into each view, and copying the frames), from a second timing with one view:
``per_view = (t(V) - t(1)) / (V - 1)``, ``once = t(1) - per_view``. These are warm: the
captions were drawn before (as in a long build, whose steps, grasps and distances repeat across
trajectories, while a process remembers the lines it typeset); ``cold`` is a call that starts
with nothing remembered (only lines repeated within the trajectory are drawn once; printed for
versions that remember lines).

    python scripts/bench_captions.py [--instants 170] [--views 6] [--repeats 3] [--impl PATH] [--json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from types import ModuleType

import numpy as np

from mjx_hj.dataset.build import diagnostic_captions  # first import of mjx_hj: XLA flags before jax
from mjx_hj.hardware import describe

OBJECT_NAMES = ("red block", "goal region", "milk box", "wine bottle", "black book")
OBSTACLE_NAMES = OBJECT_NAMES[2:]


def load_impl(path: str | None) -> ModuleType:
    """``mjx_hj.envs.video``, or the module in the file ``path`` (e.g. a copy of an older one)."""
    if path is None:
        from mjx_hj.envs import video

        return video
    spec = importlib.util.spec_from_file_location("video_under_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def dataset_captions(instants: int, seed: int = 0) -> list[list[str]]:
    """A trajectory's diagnostic captions: the block grasped from a third of the way in, the
    hand's distances to the obstacles drifting smoothly, a few failure frames."""
    rng = np.random.default_rng(seed)
    grasped = np.where(np.arange(instants) >= instants // 3, 0, -1)
    drift = np.cumsum(rng.normal(0.0, 0.004, (instants, len(OBSTACLE_NAMES))), axis=0)
    distance = np.clip(0.15 + drift, 0.0, None)
    failure = (distance[:, 0] < 0.05) | (np.arange(instants) % 53 == 52)
    rec = {"grasped_object": grasped, "distance": distance, "failure": failure}
    return diagnostic_captions(OBJECT_NAMES, OBSTACLE_NAMES, rec, instants, ["milk box"])


def best_s(fn, repeats: int) -> float:
    """Best wall-clock seconds of ``repeats`` calls of ``fn`` after one warm-up call."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        tick = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - tick)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instants", type=int, default=170)
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--size", type=int, default=256, help="frame height and width")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--impl", default=None, help="a video.py to time instead of mjx_hj.envs.video")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.views < 2:
        parser.error("--views must be >= 2 (the split compares it with one view)")

    video = load_impl(args.impl)
    captions = dataset_captions(args.instants)
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (args.instants, args.views, args.size, args.size, 3), dtype=np.uint8)
    one_view = np.ascontiguousarray(frames[:, :1])
    many = best_s(lambda: video.overlay_text(frames, captions), args.repeats) / args.instants
    single = best_s(lambda: video.overlay_text(one_view, captions), args.repeats) / args.instants
    per_view = (many - single) / (args.views - 1)
    forget = getattr(video, "_forget_typesetters", None)  # None: a version that remembers nothing
    cold = many if forget is None else best_s(
        lambda: (forget(), video.overlay_text(frames, captions)), args.repeats) / args.instants
    result = {
        "impl": args.impl or video.__name__,
        "hardware": describe(),
        "instants": args.instants, "views": args.views, "height": args.size, "width": args.size,
        "ms_per_instant": 1e3 * many,
        "once_ms_per_instant": 1e3 * (single - per_view),
        "per_view_ms_per_instant": 1e3 * per_view,
        "cold_ms_per_instant": 1e3 * cold,
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"# caption overlay: {result['impl']}; {result['hardware']}")
    print(f"{args.instants} instants x {args.views} views x {args.size} x {args.size}, best of {args.repeats}")
    print(f"overlay_text: {result['ms_per_instant']:.3f} ms per instant "
          f"({result['once_ms_per_instant']:.3f} ms once: drawing the text and its coverage; "
          f"{result['per_view_ms_per_instant']:.3f} ms per view: blending and copying)")
    if forget is not None:
        print(f"overlay_text, nothing typeset before: {result['cold_ms_per_instant']:.3f} ms per instant")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
