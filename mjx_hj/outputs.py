"""Output locations checked before any long work, and left clean when a command fails.

``check_output_dir`` refuses an empty path, a path that is a file, and a location this
process cannot write, naming the option. ``output_dir`` creates the directory for a command
and removes what it created (if still empty) when the command fails, so failing commands
leave no empty directories behind. ``atomic_path`` / ``write_text_atomic``: the one way a file
is written so that an interrupted write never leaves a half file under the real name.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import threading
from collections.abc import Iterator
from pathlib import Path


def check_output_dir(path: str | os.PathLike, option: str = "--out") -> Path:
    """``path`` as a ``Path`` if a directory can be made or written there; raises otherwise."""
    text = os.fspath(path)
    if not text.strip():
        raise ValueError(f"{option} is empty; give a directory to write into")
    target = Path(text)
    if target.exists() and not target.is_dir():
        raise NotADirectoryError(f"{option} {text!r} is an existing file, not a directory")
    probe = target
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise NotADirectoryError(f"{option} {text!r}: {str(probe)!r} is a file, so no directory can be made there")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise PermissionError(f"{option} {text!r}: {str(probe)!r} is not writable by this user")
    return target


def check_output_file(path: str | os.PathLike, option: str = "--out") -> Path:
    """``path`` as a ``Path`` if a file can be written there (not a directory); raises otherwise."""
    text = os.fspath(path)
    if not text.strip():
        raise ValueError(f"{option} is empty; give a file to write")
    target = Path(text)
    if target.is_dir():
        raise IsADirectoryError(f"{option} {text!r} is a directory; give a file path")
    if target.exists() and not os.access(target, os.W_OK):
        raise PermissionError(f"{option} {text!r} is not writable by this user")
    check_output_dir(target.parent if str(target.parent) else ".", option)
    return target


def _missing_ancestors(target: Path) -> list[Path]:
    """``target`` and its parents that do not exist yet, deepest first."""
    missing = []
    probe = target.absolute()
    while not probe.exists():
        missing.append(probe)
        if probe.parent == probe:
            break
        probe = probe.parent
    return missing


@contextlib.contextmanager
def output_dir(path: str | os.PathLike, option: str = "--out") -> Iterator[Path]:
    """Check and create ``path``; if the body raises, remove the directories made here that are still empty."""
    target = check_output_dir(path, option)
    created = _missing_ancestors(target)
    target.mkdir(parents=True, exist_ok=True)
    try:
        yield target
    except BaseException:
        for directory in created:  # deepest first
            remove_empty_tree(directory)
        raise


def remove_empty_tree(directory: Path) -> None:
    """Remove ``directory`` and its subdirectories where they hold no files (files are kept)."""
    if not directory.is_dir():
        return
    for root, _, _ in sorted(os.walk(directory), key=lambda entry: -len(entry[0])):
        with contextlib.suppress(OSError):
            os.rmdir(root)  # only succeeds while empty


def hash_file_into(digest: "hashlib._Hash", path: str | os.PathLike) -> None:
    """Feed the bytes of ``path`` into ``digest`` in 16 MiB chunks (files of any size)."""
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 24), b""):
            digest.update(chunk)


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 of the file at ``path`` (hex): the integrity record of written files."""
    digest = hashlib.sha256()
    hash_file_into(digest, path)
    return digest.hexdigest()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary sibling of ``path`` to write; renamed onto ``path`` when the block ends
    without error, removed when it fails, so readers see the old file or the whole new one.

    The temporary name is unique per process and thread (concurrent writers of one path,
    e.g. the VLM answer cache's worker threads, never share it)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.{threading.get_ident()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through :func:`atomic_path`, flushed to disk before the rename."""
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())


def save_figure(fig, path: str | os.PathLike, dpi: int) -> Path:
    """Save a matplotlib figure to ``path`` (its parents made, the format from its suffix, PNG
    if it has none) through :func:`atomic_path`, then close the figure; returns the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format=path.suffix[1:] or "png")
    finally:
        plt.close(fig)
    return path
