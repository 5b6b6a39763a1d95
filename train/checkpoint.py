"""Run checkpoints (orbax ``CheckpointManager``) that make ``resume`` exact.

A checkpoint holds the *whole* run state of every population member: parameters,
target critics, optimiser states, log alpha, the replay buffer, the environment states and
behaviour modes, the PRNG key and the epoch counter, so a resumed run continues the very
same computation as an uninterrupted one. Beside it (``meta``) the run's configs,
constraint codes, env sizes and vocabulary, checked against the resuming run.

Layout of ``out_dir``: ``checkpoints/<epoch>/{state,meta}`` (the last two kept; orbax
writes each step to a temporary directory and renames it when complete, so a run killed
while saving leaves the previous checkpoint intact), ``config.json``, ``run.json`` and
``vocabulary.json``.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

# Fields that do not change the computation: they may differ on resume.
RESUME_MAY_CHANGE = ("checkpoint_every", "log_every")


def _fill_empty(tree: Any) -> Any:
    """orbax cannot store zero-size arrays (e.g. ``mjx.Data.act`` of a model without
    activations): store a one-element stand-in; :func:`_restore_empty` puts the empty back."""
    return jax.tree_util.tree_map(lambda x: np.zeros((1,), x.dtype) if x.size == 0 else x, tree)


def _restore_empty(stored: Any, abstract: Any) -> Any:
    return jax.tree_util.tree_map(
        lambda s, a: np.zeros(a.shape, a.dtype) if int(np.prod(a.shape)) == 0 else s, stored, abstract
    )


def _fill_empty_abstract(abstract: Any) -> Any:
    return jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct((1,), a.dtype, sharding=getattr(a, "sharding", None))
        if int(np.prod(a.shape)) == 0 else a,
        abstract,
    )


class CheckpointError(ValueError):
    """A checkpoint is missing pieces, corrupt, or belongs to a different run."""


class RunCheckpoints:
    def __init__(self, out_dir: str, meta: dict[str, Any], max_to_keep: int = 2):
        self.out_dir = os.path.abspath(out_dir)
        self.directory = os.path.join(self.out_dir, "checkpoints")
        self.meta = meta
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False
            ),
        )

    def latest(self) -> int | None:
        return self.manager.latest_step()

    def require_fresh(self) -> None:
        """A new run must not silently mix with an old one in the same directory."""
        step = self.latest()
        if step is not None:
            raise FileExistsError(
                f"{self.out_dir} already holds checkpoints (latest: epoch {step}); pass "
                "resume=True (--resume) to continue that run, or choose a new out_dir"
            )
        self._write_side_files()

    def save(self, epoch: int, state: Any) -> None:
        self.manager.save(
            epoch,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(_fill_empty(state)), meta=ocp.args.JsonSave({**self.meta, "epoch": epoch})
            ),
            force=True,
        )
        self.manager.wait_until_finished()

    def restore(self, abstract_state: Any) -> Any:
        """The latest checkpoint's state; raises if missing, corrupt or from another run."""
        step = self.latest()
        if step is None:
            raise FileNotFoundError(
                f"no checkpoint to resume from in {self.directory} "
                "(train without resume first, or point out_dir at the run to continue)"
            )
        where = os.path.join(self.directory, str(step))
        try:
            stored = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as err:  # orbax raises several types for damaged directories
            raise CheckpointError(f"checkpoint {where} is incomplete or corrupt: meta unreadable ({err})") from None
        differ = self._differences(stored)
        if differ:
            raise CheckpointError(
                f"checkpoint {where} belongs to a different run; differences (stored != now): "
                + "; ".join(differ)
            )
        try:
            state = self.manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(_fill_empty_abstract(abstract_state)))
            )["state"]
            state = _restore_empty(state, abstract_state)
        except Exception as err:
            raise CheckpointError(f"checkpoint {where} is incomplete or corrupt: state unreadable ({err})") from None
        if int(state.epoch.reshape(-1)[0]) != step:
            raise CheckpointError(f"checkpoint {where} holds epoch {int(state.epoch.reshape(-1)[0])}, not {step}")
        self._write_side_files()
        return state

    def close(self) -> None:
        self.manager.close()

    def _differences(self, stored: dict[str, Any]) -> list[str]:
        lines = []
        for key, now in self.meta.items():
            then = stored.get(key)
            if key == "configs":
                if len(then or []) != len(now):
                    lines.append(f"population size: {len(then or [])} != {len(now)}")
                    continue
                for i, (a, b) in enumerate(zip(then, now)):
                    for field in sorted(set(a) | set(b)):
                        if field not in RESUME_MAY_CHANGE and a.get(field) != b.get(field):
                            lines.append(f"member {i} {field}: {a.get(field)!r} != {b.get(field)!r}")
            elif then != now:
                lines.append(f"{key}: {then!r} != {now!r}")
        return lines

    def _write_side_files(self) -> None:
        os.makedirs(self.out_dir, exist_ok=True)
        files = {
            "config.json": self.meta["configs"][0],
            "run.json": self.meta,
            "vocabulary.json": self.meta["vocabulary"],
        }
        for name, content in files.items():
            path = os.path.join(self.out_dir, name)
            with open(path + ".tmp", "w") as f:
                json.dump(content, f, indent=1, sort_keys=True)
            os.replace(path + ".tmp", path)
