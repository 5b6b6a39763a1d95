"""Run checkpoints (orbax ``CheckpointManager``) that make ``resume`` exact.

A checkpoint holds the *whole* run state of every population member: parameters,
target critics, optimiser states, log alpha, the replay buffer, the environment states and
behaviour modes, the PRNG key and the epoch counter, so a resumed run continues the very
same computation as an uninterrupted one. Beside it (``meta``) the run's configs,
constraint codes, env sizes and vocabulary, checked against the resuming run.

Layout of ``out_dir``: ``checkpoints/<epoch>/{state,meta}`` (the last two kept; orbax
writes each step to a temporary directory and renames it when complete, so a run killed
while saving leaves the previous checkpoint intact), ``config.json``, ``run.json`` and
``vocabulary.json``. A resume whose newest checkpoint is damaged (e.g. a disk filled up)
falls back to the newest intact one with a warning and moves the damaged ones to
``corrupt_checkpoints/``; a checkpoint of another run is an error, never a fallback.

Nothing of another run is overwritten: a fresh run refuses a directory that holds a trained
filter or run files (:func:`refuse_existing_run`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from mjx_hj.errors import drop_failed_reads, storage_error
from mjx_hj import outputs
from mjx_hj.outputs import remove_empty_tree

# Fields that do not change the computation: they may differ on resume.
RESUME_MAY_CHANGE = ("checkpoint_every", "log_every")
CHECKPOINTS = "checkpoints"
RUN_FILES = ("config.json", "run.json", "history.jsonl")  # written by a training run
FILTER_MARKS = ("spec.json", "filter")  # a trained filter, or a run's saved one


def _config_default(field: str) -> Any:
    """A :class:`~mjx_hj.train.config.TrainConfig` field's default (None for no such field)."""
    from mjx_hj.train.config import TrainConfig

    for f in dataclasses.fields(TrainConfig):
        if f.name == field and f.default is not dataclasses.MISSING:
            return f.default
    return None


def checkpoint_steps(out_dir: str | os.PathLike) -> list[int]:
    """The epochs of the checkpoints in ``out_dir/checkpoints`` (orbax names each step's
    directory by its number; unfinished writes carry a temporary suffix)."""
    directory = Path(out_dir) / CHECKPOINTS
    if not directory.is_dir():
        return []
    return sorted(int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit())


def refuse_existing_run(out_dir: str | os.PathLike) -> None:
    """Raise ``FileExistsError`` if ``out_dir`` holds checkpoints, a trained filter or run files:
    a fresh run there would overwrite (or mix with) them."""
    path = Path(out_dir)
    found = []
    steps = checkpoint_steps(path)
    if steps:
        found.append(f"checkpoints (latest: epoch {steps[-1]})")
    marks = [name + ("/" if (path / name).is_dir() else "") for name in FILTER_MARKS if (path / name).exists()]
    if marks:
        found.append(f"a trained filter ({', '.join(marks)})")
    own = ("config.json",) if (path / "spec.json").exists() else ()  # a trained filter's own config.json
    files = [name for name in RUN_FILES if (path / name).exists() and name not in own]
    if files:
        found.append(f"run files ({', '.join(files)})")
    if found:
        raise FileExistsError(
            f"{os.fspath(out_dir)} already holds {'; '.join(found)}; a fresh run would overwrite them: "
            "pass --resume (resume=True) to continue the run there, or choose another --out"
        )


def _fill_empty(tree: Any) -> Any:
    """orbax cannot store zero-size arrays (e.g. ``mjx.Data.act`` of a model without
    activations): store a one-element stand-in; :func:`_restore_empty` puts the empty back."""
    return jax.tree_util.tree_map(lambda x: np.zeros((1,), x.dtype) if x.size == 0 else x, tree)


def _restore_empty(stored: Any, abstract: Any) -> Any:
    return jax.tree_util.tree_map(
        lambda s, a: np.zeros(a.shape, a.dtype) if int(np.prod(a.shape)) == 0 else s, stored, abstract
    )


def _fill_empty_abstract(abstract: Any) -> Any:
    """The abstract state with each zero-size leaf's one-element stand-in. The stand-in is
    replicated: the leaf's own sharding (e.g. ``P(None, "data")`` over envs) may need more
    dimensions than the stand-in has."""
    return jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct((1,), a.dtype, sharding=_replicated(getattr(a, "sharding", None)))
        if int(np.prod(a.shape)) == 0 else a,
        abstract,
    )


def _replicated(sharding: Any) -> Any:
    """The same devices, the array on each whole (None stays None)."""
    if isinstance(sharding, jax.sharding.NamedSharding):
        return jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
    return sharding


class CheckpointError(ValueError):
    """A checkpoint is missing pieces, corrupt, or belongs to a different run."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint is missing pieces or unreadable (resume falls back past it)."""


class CheckpointFallbackWarning(UserWarning):
    """Resume skipped damaged newer checkpoints and continues from an older intact one."""


class RunCheckpoints:
    """The checkpoints of one run in ``out_dir/checkpoints`` and its side files; ``meta``
    (:func:`mjx_hj.train.loop.run_meta`) is stored with every checkpoint and compared on resume."""

    def __init__(self, out_dir: str, meta: dict[str, Any], max_to_keep: int = 2):
        self.out_dir = os.path.abspath(out_dir)
        self.directory = os.path.join(self.out_dir, CHECKPOINTS)
        self.meta = meta
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False
            ),
        )

    def latest(self) -> int | None:
        return self.manager.latest_step()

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
        """The newest intact checkpoint's state, trying the steps newest first.

        Damaged newer checkpoints are skipped with a :class:`CheckpointFallbackWarning` and
        moved to ``corrupt_checkpoints/`` (so this run can write those epochs again); raises if
        there is none, if none is intact, or if one belongs to a different run.
        """
        steps = sorted(self.manager.all_steps(), reverse=True)
        if not steps:
            raise FileNotFoundError(
                f"no checkpoint to resume from in {self.directory} "
                "(train without resume first, or point out_dir at the run to continue)"
            )
        damaged: list[tuple[int, str]] = []
        for step in steps:
            try:
                state = self._restore_step(step, abstract_state)
            except CorruptCheckpointError as err:
                damaged.append((step, str(err)))
                continue
            if damaged:
                self._set_aside(damaged, step)
            self.write_side_files()
            return state
        raise CorruptCheckpointError(
            f"no intact checkpoint to resume from: {'; '.join(reason for _, reason in damaged)}"
        )

    def _restore_step(self, step: int, abstract_state: Any) -> Any:
        where = os.path.join(self.directory, str(step))
        try:
            stored = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as err:  # orbax raises several types for damaged directories
            message = storage_error(err)
            drop_failed_reads()
            raise CorruptCheckpointError(
                f"checkpoint {where} is incomplete or corrupt: meta unreadable ({message})"
            ) from None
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
            message = storage_error(err)
            drop_failed_reads()
            raise CorruptCheckpointError(
                f"checkpoint {where} is incomplete or corrupt: state unreadable ({message})"
            ) from None
        if int(state.epoch.reshape(-1)[0]) != step:
            raise CorruptCheckpointError(
                f"checkpoint {where} holds epoch {int(state.epoch.reshape(-1)[0])}, not {step}"
            )
        return state

    def _set_aside(self, damaged: list[tuple[int, str]], restored: int) -> None:
        """Warn about each damaged checkpoint and move it out of orbax's way."""
        aside = os.path.join(self.out_dir, "corrupt_checkpoints")
        for step, reason in damaged:
            target = os.path.join(aside, str(step))
            warnings.warn(CheckpointFallbackWarning(
                f"{reason}; resuming from the newest intact checkpoint, epoch {restored} "
                f"(the damaged one is moved to {target})"
            ), stacklevel=3)
            if jax.process_index() == 0:
                os.makedirs(aside, exist_ok=True)
                if os.path.exists(target):
                    shutil.rmtree(target)  # an older damaged copy of the same epoch
                os.replace(os.path.join(self.directory, str(step)), target)
        self.manager.reload()

    def close(self) -> None:
        """Close the manager; an empty ``checkpoints/`` (nothing was saved) is removed."""
        self.manager.close()
        if jax.process_index() == 0:
            remove_empty_tree(Path(self.directory))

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
                        # a field added after the run started stored nothing: its default then
                        before = a.get(field, _config_default(field))
                        if field not in RESUME_MAY_CHANGE and before != b.get(field):
                            lines.append(f"member {i} {field}: {a.get(field)!r} != {b.get(field)!r}")
            elif then != now:
                lines.append(f"{key}: {then!r} != {now!r}")
        return lines

    def write_side_files(self) -> None:
        """``config.json``, ``run.json`` and ``vocabulary.json`` of this run (atomic writes)."""
        os.makedirs(self.out_dir, exist_ok=True)
        files = {
            "config.json": self.meta["configs"][0],
            "run.json": self.meta,
            "vocabulary.json": self.meta["vocabulary"],
        }
        for name, content in files.items():
            outputs.write_text_atomic(os.path.join(self.out_dir, name), json.dumps(content, indent=1, sort_keys=True))
