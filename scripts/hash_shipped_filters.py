"""Record the params hash of every shipped filter in its spec.json (idempotent).

The filters under ``checkpoints/<task>/<general|single>/`` were saved before ``spec.json``
carried ``params_sha256`` (see ``mjx_hj.trained``), so ``load`` warns that they are
unverified. This script restores each one's params exactly as stored (storage dtype, no
conversion), refuses params that are not all finite, computes ``mjx_hj.trained.params_sha256``
and adds it to spec.json. Only spec.json is written: the params files are never touched (check
with ``git status``). A spec that already records the same hash is left alone; one that records
a different hash is an error (the params changed or are damaged), unless ``--rehash`` is given.

    python scripts/hash_shipped_filters.py [--checkpoints checkpoints] [--check] [--rehash]

``--check`` writes nothing and exits 1 if any filter lacks its hash or does not match it.
"""

from __future__ import annotations

import mjx_hj  # noqa: F401  (XLA flags before jax)

import argparse
import json
import sys
from pathlib import Path

from mjx_hj import shipped, trained


def stored_hash(path: Path) -> str:
    """``params_sha256`` of the params in ``path`` as stored; raises if they are not all finite."""
    spec = trained.read_spec(path)
    params = trained.read_stored_params(path, spec)
    bad = trained.nonfinite_leaves(params)
    if bad:
        raise ValueError(f"{path}: params are not all finite ({'; '.join(bad[:4])}); not hashing them")
    return trained.params_sha256(params)


def record_hash(path: Path, *, rehash: bool = False, check: bool = False) -> str:
    """Write the hash into ``path/spec.json`` unless it is there already; returns what happened."""
    spec_file = path / "spec.json"
    text = spec_file.read_text(encoding="utf-8")
    values = json.loads(text)
    digest = stored_hash(path)
    recorded = values.get("params_sha256")
    if recorded == digest:
        return "verified"
    if recorded is not None and not rehash:
        raise ValueError(
            f"{path}: spec.json records params_sha256 {recorded}, the stored params hash to {digest}: "
            "the params changed or are damaged (re-copy them, or pass --rehash if the change is intended)"
        )
    if check:
        return "missing" if recorded is None else "mismatch"
    values["params_sha256"] = digest
    # Same layout as FilterSpec.to_json (indent 1), keeping the file's trailing newline if any.
    new_text = json.dumps(values, indent=1) + ("\n" if text.endswith("\n") else "")
    tmp = spec_file.with_suffix(".json.tmp")
    tmp.write_text(new_text, encoding="utf-8")
    tmp.replace(spec_file)
    return "recorded" if recorded is None else "rehashed"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", type=Path, default=shipped.ROOT, help="root of <task>/<kind>/ filters")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a hash is missing")
    parser.add_argument("--rehash", action="store_true", help="overwrite a recorded hash that differs")
    args = parser.parse_args(argv)
    paths = shipped.filters(args.checkpoints)
    if not paths:
        print(f"no filters under {args.checkpoints}", file=sys.stderr)
        return 2
    outcomes = {}
    for path in paths:
        try:
            outcomes[path] = record_hash(path, rehash=args.rehash, check=args.check)
        except (ValueError, OSError) as err:
            print(f"{path}: error: {err}", file=sys.stderr)
            return 2
        print(f"{path.relative_to(args.checkpoints)}: {outcomes[path]}")
    if args.check and any(v != "verified" for v in outcomes.values()):
        return 1
    # What load() will see: every filter verified, no unverified warning.
    if not args.check:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("error", trained.UnverifiedFilterWarning)
            for path in paths:
                trained.load(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
