"""``mjx-hj encoder``: reproduce and measure the default, embedded encoder.

    mjx-hj encoder pretrain --out DIR [--scenes 4000] [--steps 1200] [--seed 0]
    mjx-hj encoder probe [--dir checkpoints/encoder] [--scenes 1000] [--seed 1]
    mjx-hj encoder text-states [--out checkpoints/encoder/text_states.npz]

``pretrain`` renders the catalogue scenes, trains the image tower against the frozen MiniLM
(:func:`mjx_hj.vl.default_encoder.pretrain`) and writes ``weights.safetensors`` and
``config.json`` into ``--out``: with the defaults, the files shipped in
``checkpoints/encoder/`` (the weights byte for byte on the same machine and seed; the
config's timings and hardware record differ per run). ``probe`` prints the linear probes and
retrieval of an encoder directory, and its encode latency, as JSON (:mod:`mjx_hj.vl.probes`).
``text-states`` runs the live MiniLM on every template constraint and writes the precomputed
states the default encoder reads (:mod:`mjx_hj.vl.text_states`).
"""

from __future__ import annotations

import argparse
import json
import os


def _pretrain(args: argparse.Namespace) -> int:
    from mjx_hj.outputs import check_output_dir, output_dir
    from mjx_hj.vl import default_encoder

    check_output_dir(args.out, option="--out")
    with output_dir(args.out):
        config = default_encoder.pretrain(
            args.out, scenes=args.scenes, steps=args.steps, seed=args.seed, probe_scenes=args.probe_scenes
        )
    print(f"wrote {os.path.join(args.out, default_encoder.WEIGHTS_FILE)} (sha256 {config['weights_sha256']})")
    return 0


def _probe(args: argparse.Namespace) -> int:
    from mjx_hj import validation
    from mjx_hj.vl import default_encoder, probes

    validation.seed("--seed", args.seed)
    encoder = default_encoder.DefaultEncoder(args.dir)
    result = probes.measure(encoder, count=args.scenes, seed=args.seed, log=lambda *_: None)
    result["latency"] = probes.latency_ms(encoder)
    print(json.dumps(result, indent=1))
    return 0


def _text_states(args: argparse.Namespace) -> int:
    from mjx_hj.outputs import check_output_file
    from mjx_hj.vl import default_encoder, text_states

    out = args.out or default_encoder.shipped_text_states()
    check_output_file(out, option="--out")
    tower = default_encoder.MiniLM(precomputed=None)
    texts = text_states.template_texts()
    text_states.write_text_states(out, texts, tower.live_states, tower.sha256)
    print(f"wrote {out}: MiniLM states of {len(texts)} template constraints (MiniLM sha256 {tower.sha256[:12]})")
    return 0


def register(commands, bench) -> None:
    """Add ``encoder pretrain`` and ``encoder probe`` to the hub (``bench`` is unused)."""
    parser = commands.add_parser("encoder", help="the default embedded vision-language encoder")
    sub = parser.add_subparsers(dest="encoder_command", required=True)
    pre = sub.add_parser("pretrain", help="render catalogue scenes and pretrain the default encoder")
    pre.add_argument("--out", required=True, help="output directory (new or empty)")
    pre.add_argument("--scenes", type=int, default=4000, help="pretraining scenes (default 4000)")
    pre.add_argument("--steps", type=int, default=1200, help="optimiser steps of batch 64 (default 1200)")
    pre.add_argument("--seed", type=int, default=0, help="seed of scenes, init and batches (default 0)")
    pre.add_argument("--probe-scenes", type=int, default=1000, help="held-out probe scenes (default 1000)")
    pre.set_defaults(func=_pretrain)
    probe = sub.add_parser("probe", help="linear probes, retrieval and encode latency of an encoder directory (JSON)")
    probe.add_argument("--dir", default=None, help="encoder directory (default: the shipped checkpoints/encoder)")
    probe.add_argument("--scenes", type=int, default=1000, help="held-out one-object scenes (default 1000)")
    probe.add_argument("--seed", type=int, default=1, help="scene seed (default 1: not a pretraining seed)")
    probe.set_defaults(func=_probe)
    states = sub.add_parser("text-states", help="precompute MiniLM's states of every template constraint")
    states.add_argument("--out", default=None, help="output .npz (default: the shipped checkpoints/encoder/text_states.npz)")
    states.set_defaults(func=_text_states)
