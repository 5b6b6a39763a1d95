"""Training curves of a run: ``history.jsonl`` (one JSON line per epoch, written by the
learner) to a summary table and a plot. ``mjx-hj curves RUN_DIR [--out PNG]``.

Curves shown: critic loss, actor loss, discount gamma, entropy coefficient alpha, the fraction
of replayed states the critic calls unsafe (``V < 0``) next to the fraction with ``h < 0``
during collection, and throughput. Members of a Single set are averaged.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from mjx_hj import outputs

HISTORY_FILE = "history.jsonl"
PANELS = (
    ("critic_loss", "critic loss (Eq. 1)", True),
    ("actor_loss", "actor loss", False),
    ("gamma", "discount gamma", False),
    ("alpha", "entropy coefficient alpha", True),
    ("v_negative_fraction", "replayed states with V < 0", False),
    ("collect/unsafe_fraction", "collected states with h < 0", False),
)


def read_history(path: str | os.PathLike) -> list[dict]:
    """Epoch records of ``path`` (a run directory or its ``history.jsonl``), last write per
    epoch kept (a resumed run may repeat epochs after its last checkpoint)."""
    path = Path(path)
    if path.is_dir():
        path = path / HISTORY_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no training history at {path} (written by `mjx-hj train --out DIR`)")
    by_epoch: dict[int, dict] = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
                by_epoch[int(record["epoch"])] = record
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
                raise ValueError(f"{path}:{n}: not a history record ({err})") from None
    return [by_epoch[k] for k in sorted(by_epoch)]


def series(history: list[dict], name: str) -> np.ndarray:
    """Metric ``name`` per epoch (mean over population members); NaN where absent."""
    return np.asarray([np.mean(h["metrics"][name]) if name in h["metrics"] else np.nan for h in history])


def summary(history: list[dict]) -> dict:
    """Epochs, wall clock, steady throughput and the last epoch's metrics."""
    walls = np.asarray([h["wall_s"] for h in history])
    steady = slice(1, None) if len(history) > 1 else slice(None)
    return {
        "epochs": int(history[-1]["epoch"]),
        "wall_s": float(walls.sum()),
        "first_epoch_s": float(walls[0]),
        "env_steps_per_s": float(np.median([h["env_steps_per_s"] for h in history][steady])),
        "grad_steps_per_s": float(np.median([h["grad_steps_per_s"] for h in history][steady])),
        "last": {name: float(series(history[-1:], name)[0]) for name, _, _ in PANELS},
    }


def plot(history: list[dict], out: str | os.PathLike, title: str = "") -> Path:
    """A 2 x 3 panel PNG of the curves in :data:`PANELS` against epochs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = np.asarray([h["epoch"] for h in history])
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), constrained_layout=True)
    for ax, (name, label, log) in zip(axes.flat, PANELS):
        y = series(history, name)
        ax.plot(epochs, y, lw=1)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("epoch", fontsize=8)
        if log and np.all(y[np.isfinite(y)] > 0):
            ax.set_yscale("log")
    if title:
        fig.suptitle(title, fontsize=10)
    return outputs.save_figure(fig, out, dpi=90)
