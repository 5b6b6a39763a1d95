"""The ``mjx-hj`` command. Each room registers its own sub-commands:

- ``mjx_hj.train.cli``: ``train``, ``sweep``, ``bench learner``;
- ``mjx_hj.eval.cli``: ``eval``, ``report``, ``demo``, ``bench filter``;
- ``mjx_hj.envs.cli``: ``bench env``.

A room registers with ``register(commands, bench)`` where both are argparse sub-parser
groups; each parser sets ``func=callable(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

import mjx_hj  # noqa: F401  (sets XLA flags before jax loads)

ROOMS = ("mjx_hj.envs.cli", "mjx_hj.train.cli", "mjx_hj.eval.cli")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mjx-hj", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    bench_parser = commands.add_parser("bench", help="benchmarks that print figures and hardware")
    bench = bench_parser.add_subparsers(dest="bench_command", required=True)
    for room in ROOMS:
        try:
            module = importlib.import_module(room)
        except ModuleNotFoundError as err:
            if err.name != room:
                raise
            continue  # room not built yet
        module.register(commands, bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
