"""Micro-benchmark: a VL Single set's encoding of one control step (CPU or GPU).

A VL Single set of K filters reads each row's views and robot state encoded with each filter's own
constraint as the text (``mjx_hj.vl.observe.VLObserver.member_inputs``). This times that call on
B rendered rows of a task, two ways in one run: ``shared``, the encoder's own ``encode_texts``
(the default encoder runs its image tower once for the K texts), and ``per_filter``, the base
class's fallback (``Encoder.encode_texts``: K whole encodings, what member_inputs did before).
Both must give the same inputs (checked, bit for bit). Prints the best of ``--repeats`` calls in
ms and the ratio, with the machine.

    python scripts/bench_member_encoding.py [--task stack_blocks_3] [--batch 50] [--size 64] [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import json

import mjx_hj  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np

from mjx_hj.envs import make
from mjx_hj.hardware import best_time_s, describe, hardware_info
from mjx_hj.vl.encoders import Encoder
from mjx_hj.vl.observe import VLObserver


def best_ms(call, repeats: int) -> float:
    """Best of ``repeats`` calls after a warm-up, in ms (``mjx_hj.hardware.best_time_s``)."""
    return 1000.0 * best_time_s(lambda _: call(), None, repeats)[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="stack_blocks_3")
    parser.add_argument("--batch", type=int, default=50)
    parser.add_argument("--size", type=int, default=64, help="view size in px (the default encoder's 64)")
    parser.add_argument("--pooling", default="modality")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    env = make(args.task)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), args.batch))
    with VLObserver(env, "default", args.pooling, image_size=args.size,
                    single_members=env.constraint_size) as observer:
        views, obs = observer.render(states), np.asarray(states.obs)
        encoder = observer.encoder
        shared = observer.member_inputs(views, obs)
        shared_ms = best_ms(lambda: observer.member_inputs(views, obs), args.repeats)
        encoder.encode_texts = lambda v, t, s: Encoder.encode_texts(encoder, v, t, s)  # the fallback
        per_filter = observer.member_inputs(views, obs)
        per_filter_ms = best_ms(lambda: observer.member_inputs(views, obs), args.repeats)
    np.testing.assert_array_equal(shared, per_filter)
    result = {"task": args.task, "filters": env.constraint_size, "batch": args.batch, "size": args.size,
              "pooling": args.pooling, "shared_ms": round(shared_ms, 2), "per_filter_ms": round(per_filter_ms, 2),
              "speedup": round(per_filter_ms / shared_ms, 2), "hardware": hardware_info()}
    if args.json:
        print(json.dumps(result))
        return
    print(f"VL Single encoding of one step: {args.task}, {env.constraint_size} filters, batch {args.batch}, "
          f"{args.size} px, {args.pooling} pooling; {describe(result['hardware'])}")
    print(f"  shared image tower (encode_texts): {shared_ms:.1f} ms")
    print(f"  per filter (K whole encodings):    {per_filter_ms:.1f} ms")
    print(f"  ratio: {result['speedup']:.2f}x (the same inputs, bit for bit)")


if __name__ == "__main__":
    main()
