"""The ``mjx-hj`` command. Each room registers its own sub-commands:

- ``mjx_hj.train.cli``: ``train``, ``sweep``, ``curves``, ``as-gt``, ``bench learner``;
- ``mjx_hj.eval.cli``: ``eval``, ``report``, ``demo``, ``bench filter``;
- ``mjx_hj.envs.cli``: ``bench env``, ``bench render``;
- ``mjx_hj.vl.cli``: ``latents`` (latent datasets of camera views for VL filters);
- ``mjx_hj.vl.encoder_cli``: ``encoder pretrain``, ``encoder probe`` (the default embedded encoder);
- ``mjx_hj.dataset.cli``: ``dataset build``, ``dataset check``, ``dataset card`` (the trajectory dataset);
- ``mjx_hj.vlm.cli``: ``vlm-eval``, ``vlm-train-classifier``, ``vlm-report`` (VLMs as failure functions).

A room registers with ``register(commands, bench)`` where both are argparse sub-parser
groups; each parser sets ``func=callable(args) -> int``. The hub is the one error path: an
expected error (:data:`mjx_hj.errors.EXPECTED`: a bad value, a missing or unreadable file,
an unwritable output, a corrupt checkpoint) becomes one line on stderr and exit code 2;
``--verbose`` adds its traceback. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

import mjx_hj  # noqa: F401  (sets XLA flags before jax loads)
from mjx_hj.errors import EXPECTED, one_line

ROOMS = ("mjx_hj.envs.cli", "mjx_hj.train.cli", "mjx_hj.eval.cli", "mjx_hj.vl.cli", "mjx_hj.vl.encoder_cli",
         "mjx_hj.dataset.cli", "mjx_hj.vlm.cli")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mjx-hj", description=__doc__.splitlines()[0])
    parser.add_argument("--verbose", action="store_true", help="show the traceback of expected errors too")
    commands = parser.add_subparsers(dest="command", required=True)
    bench_parser = commands.add_parser("bench", help="benchmarks that print figures and hardware")
    bench = bench_parser.add_subparsers(dest="bench_command", required=True)
    for room in ROOMS:
        importlib.import_module(room).register(commands, bench)
    return parser


def command_name(args: argparse.Namespace) -> str:
    """``train``, ``bench filter``, ...: how error lines name the command."""
    name = args.command
    return f"{name} {args.bench_command}" if name == "bench" else name


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = "--verbose" in argv  # accepted anywhere on the line, not only before the command
    args = build_parser().parse_args([a for a in argv if a != "--verbose"])
    args.verbose = verbose
    try:
        return int(args.func(args) or 0)
    except EXPECTED as err:
        if args.verbose:
            traceback.print_exc()
        print(f"mjx-hj {command_name(args)}: error: {one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mjx-hj {command_name(args)}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
