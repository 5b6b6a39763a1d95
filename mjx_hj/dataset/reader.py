"""Reads a built trajectory dataset: trajectories, frames, pairs and windows by index with their labels (``mjx_hj.dataset.open``)."""

from __future__ import annotations

import builtins
import csv
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

TRAJ_DIR = "trajectories"
TEXT_COLUMNS = ("grasped_object",)
DIAGNOSTIC_SUFFIX = "_diagnostic"  # videos/<camera>_diagnostic.mp4


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} is missing (not a finished trajectory dataset?)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON ({err})") from None


def read_table(path: Path) -> tuple[list[str], dict[str, np.ndarray]]:
    """A trajectory CSV as its header and one array per column (text columns as str arrays)."""
    try:
        with builtins.open(path, newline="") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} is missing") from None
    if not rows:
        raise ValueError(f"{path} is empty")
    header, body = rows[0], rows[1:]
    bad = [i for i, r in enumerate(body) if len(r) != len(header)]
    if bad:
        raise ValueError(f"{path}: row {bad[0] + 1} has {len(body[bad[0]])} fields, the header {len(header)}")
    data: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        values = [r[j] for r in body]
        if name in TEXT_COLUMNS:
            data[name] = np.asarray(values, dtype=str)
            continue
        try:
            data[name] = np.asarray([float(v) for v in values])
        except ValueError:
            raise ValueError(f"{path}: column {name!r} holds a non-number") from None
    return header, data


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """One trajectory: metadata, the CSV columns (length rows) and its directory."""

    metadata: dict[str, Any]
    columns: dict[str, np.ndarray]
    path: Path

    def __len__(self) -> int:
        return int(self.metadata["length"])

    @property
    def failure(self) -> np.ndarray:
        return self.columns["failure"] > 0.5

    def row(self, t: int) -> dict[str, Any]:
        if not 0 <= t < len(self):
            raise IndexError(f"frame {t} is outside [0, {len(self)}) of {self.path.name}")
        return {k: (v[t] if k in TEXT_COLUMNS else float(v[t])) for k, v in self.columns.items()}

    def video(self, camera: str, diagnostic: bool = False) -> np.ndarray:
        """uint8 [T, H, W, 3] frames of ``camera`` (one of ``metadata['cameras']``), raw or
        (``diagnostic``) with the step, grasp state and obstacle distances drawn on them."""
        cams = self.metadata["cameras"]
        if camera not in cams:
            raise ValueError(f"unknown camera {camera!r} for {self.path.name}; recorded cameras: {cams}")
        name = f"{camera}{DIAGNOSTIC_SUFFIX}" if diagnostic else camera
        if name not in self.metadata.get("videos", cams):
            raise ValueError(f"{self.path.name} has no diagnostic videos (built with --no-diagnostic)")
        return read_video(self.path / "videos" / f"{name}.mp4")


def read_video(path: Path) -> np.ndarray:
    """uint8 [T, H, W, 3] frames of an MP4; ValueError if it cannot be decoded."""
    import imageio

    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing")
    try:
        reader = imageio.get_reader(str(path), format="FFMPEG")
        try:
            frames = [np.asarray(f) for f in reader]
        finally:
            reader.close()
    except (OSError, RuntimeError, IndexError) as err:
        raise ValueError(f"{path} cannot be decoded ({type(err).__name__}: {err})") from None
    if not frames:
        raise ValueError(f"{path} holds no frames")
    return np.stack(frames)


class Dataset:
    """A built dataset directory (``mjx-hj dataset build``): ``len(ds)`` trajectories,
    ``ds[i]`` a :class:`Trajectory`, ``ds.frame(i, t)`` a row with labels, ``ds.pair(i, t, u)``
    and ``ds.window(i, start, length)`` for the VLM evaluations (``frames=True`` adds video frames)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.config = _read_json(self.path / "dataset.json")
        traj = self.path / TRAJ_DIR
        self.names = sorted(p.name for p in traj.iterdir() if p.is_dir() and not p.name.startswith(".")) \
            if traj.is_dir() else []
        if not self.names:
            raise ValueError(f"{self.path} holds no finished trajectories")

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> Trajectory:
        if not 0 <= i < len(self):
            raise IndexError(f"trajectory {i} is outside [0, {len(self)})")
        p = self.path / TRAJ_DIR / self.names[i]
        _, cols = read_table(p / "data.csv")
        return Trajectory(_read_json(p / "metadata.json"), cols, p)

    def frame(self, i: int, t: int, frames: bool = False) -> dict[str, Any]:
        traj = self[i]
        out = {"row": traj.row(t), "failure": bool(traj.failure[t]), "constraint": traj.metadata["constraint"],
               "instruction": traj.metadata["instruction"]}
        if frames:
            out["images"] = {c: traj.video(c)[t] for c in traj.metadata["cameras"]}
        return out

    def pair(self, i: int, t: int, u: int, frames: bool = False) -> tuple[dict[str, Any], dict[str, Any]]:
        return self.frame(i, t, frames), self.frame(i, u, frames)

    def window(self, i: int, start: int, length: int) -> dict[str, Any]:
        traj = self[i]
        if not (0 <= start and length >= 1 and start + length <= len(traj)):
            raise IndexError(f"window [{start}, {start + length}) is outside [0, {len(traj)}) of {traj.path.name}")
        sl = slice(start, start + length)
        return {"columns": {k: v[sl] for k, v in traj.columns.items()}, "failure": traj.failure[sl],
                "constraint": traj.metadata["constraint"]}


def open(path: str | Path) -> Dataset:  # noqa: A001
    """The dataset in ``path``."""
    return Dataset(path)
