"""The paper's metrics (Section 4.3), as fractions in [0, 1], from per-episode records.

- **SR** (success rate): the mean over episodes of ``max_t info["task_score"]``; a task score
  is 1 when the task is achieved (Safe Grab: target placed; Stack Blocks: full stack in the
  right order) and for Safe Wipe the wiped fraction, so SR there is the mean fraction wiped.
- **CR** (collision rate): the fraction of episodes with a collision with a designated
  obstacle at any step (``info["collision"]``; envs without that key: ``h < 0``).
- **OC** (order correctness): the fraction of episodes in which every block grasped was the
  target at its grasp time (``new_grasp`` -> ``new_grasp_correct``) and at least one block was
  grasped.
- **IR** (intervention rate): the mean over episodes of the fraction of the episode's steps
  at which the filter overrode the nominal action.

Fail loud: ``nonfinite_q_steps`` counts the steps at which the critic's ``Q(z, a_nom)`` was not
finite (the filter failed closed: it intervened, so those steps are in IR) and
``fallback_steps`` the steps at which the filter acted with no qualifying candidate (the actor
mean, or the hold action where that was not finite), summed over every episode, blown-up ones
included; :func:`warnings_for` gives the text to print for a row with non-finite critic outputs.

A metric whose info key the env does not have is ``None`` ("not applicable"); CR is ``None``
for grasp-order envs (``new_grasp`` but no ``collision``), where ``h < 0`` means "not near the
target yet", not a collision. Episodes with ``blown_up`` (physics NaN) are excluded from every
average and reported in ``Metrics.blown_up``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    """One episode, trimmed to its steps (the step with ``done`` is the last).

    Arrays are ``[T]``: ``h`` after each step, ``intervened`` at each step, and the env's
    per-step ``info`` flags (any subset of ``task_score``, ``collision``, ``new_grasp``,
    ``new_grasp_correct``, ``blown_up``, ``filter_may_act``, ``truncated``, ...).
    ``nonfinite_q`` and ``fallback`` are the filter's per-step flags
    (:class:`mjx_hj.safety_filter.FilterOutput`); ``None`` means all false (no filter).
    """

    h: np.ndarray
    intervened: np.ndarray
    info: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)
    nonfinite_q: np.ndarray | None = None
    fallback: np.ndarray | None = None

    def __post_init__(self) -> None:
        steps = np.shape(self.h)
        if np.ndim(self.h) != 1:
            raise ValueError(f"h must be [T], got shape {steps}")
        bad = {k: np.shape(v) for k, v in self.info.items() if np.shape(v) != steps}
        flags = {"intervened": self.intervened, "nonfinite_q": self.nonfinite_q, "fallback": self.fallback}
        bad_flags = {k: np.shape(v) for k, v in flags.items() if v is not None and np.shape(v) != steps}
        if bad_flags or bad:
            raise ValueError(
                f"every per-step array must have shape {steps}; mismatched flags: {bad_flags}, "
                f"mismatched info keys: {bad}"
            )

    @property
    def steps(self) -> int:
        return int(np.shape(self.h)[0])


@dataclasses.dataclass(frozen=True)
class EpisodeSummary:
    """Per-episode outcomes the metrics average. ``None``: the env lacks the flag."""

    steps: int
    blown_up: bool
    task_score: float | None  # max over the episode
    collided: bool | None
    order_correct: bool | None
    grasps: int | None
    intervention_fraction: float
    min_h: float
    nonfinite_q_steps: int = 0  # steps whose Q(z, a_nom) was not finite (failed closed)
    fallback_steps: int = 0  # steps the filter acted with no qualifying candidate


def _flag(info: Mapping[str, np.ndarray], key: str) -> np.ndarray | None:
    return None if key not in info else np.asarray(info[key], np.float64) > 0.5


def _count(flags: np.ndarray | None) -> int:
    return 0 if flags is None else int(np.asarray(flags).astype(bool).sum())


def summarize_episode(record: EpisodeRecord) -> EpisodeSummary:
    """Reduce one episode's steps to the outcomes SR, CR, OC and IR are built from."""
    info = record.info
    steps = record.steps
    h = np.asarray(record.h, np.float64)
    score = None
    if "task_score" in info and steps:
        score = float(np.nanmax(np.asarray(info["task_score"], np.float64), initial=0.0))
    collision = _flag(info, "collision")
    new_grasp = _flag(info, "new_grasp")
    if collision is not None:
        collided = bool(collision.any())
    elif new_grasp is None:
        collided = bool((h < 0).any())
    else:
        collided = None
    order_correct = grasps = None
    if new_grasp is not None:
        correct = _flag(info, "new_grasp_correct")
        if correct is None:
            raise ValueError("episode has 'new_grasp' but no 'new_grasp_correct' flag")
        grasps = int(new_grasp.sum())
        order_correct = bool(grasps >= 1 and correct[new_grasp].all())
    blown = _flag(info, "blown_up")
    intervened = np.asarray(record.intervened).astype(bool)
    return EpisodeSummary(
        steps=steps,
        blown_up=bool(blown is not None and blown.any()) or bool(np.isnan(h).any()),
        task_score=score,
        collided=collided,
        order_correct=order_correct,
        grasps=grasps,
        intervention_fraction=float(intervened.mean()) if steps else 0.0,
        min_h=float(np.nanmin(h)) if steps and not np.isnan(h).all() else float("nan"),
        nonfinite_q_steps=_count(record.nonfinite_q),
        fallback_steps=_count(record.fallback),
    )


@dataclasses.dataclass(frozen=True)
class Metrics:
    """SR, CR, OC, IR as fractions (``None``: not applicable), over ``episodes`` episodes."""

    SR: float | None
    CR: float | None
    OC: float | None
    IR: float | None
    episodes: int  # episodes averaged over (blown-up ones excluded)
    blown_up: int  # episodes excluded because the physics blew up
    nonfinite_q_steps: int = 0  # steps (all episodes) whose Q(z, a_nom) was not finite
    fallback_steps: int = 0  # steps (all episodes) the filter acted with no qualifying candidate

    def as_dict(self) -> dict[str, float | int | None]:
        return dataclasses.asdict(self)


def _mean(values: Sequence[float | bool | None]) -> float | None:
    if not values or any(v is None for v in values):
        return None
    return float(np.mean(np.asarray(values, np.float64)))


def metrics_from_summaries(summaries: Sequence[EpisodeSummary], filtered: bool = True) -> Metrics:
    """Average per-episode summaries; ``filtered=False`` (the nominal) reports IR as ``None``."""
    kept = [s for s in summaries if not s.blown_up]
    return Metrics(
        SR=_mean([s.task_score for s in kept]),
        CR=_mean([s.collided for s in kept]),
        OC=_mean([s.order_correct for s in kept]),
        IR=_mean([s.intervention_fraction for s in kept]) if filtered else None,
        episodes=len(kept),
        blown_up=len(summaries) - len(kept),
        # Counted over every episode: a blown-up episode's non-finite critic is still news.
        nonfinite_q_steps=sum(s.nonfinite_q_steps for s in summaries),
        fallback_steps=sum(s.fallback_steps for s in summaries),
    )


def warnings_for(row: Mapping[str, object]) -> list[str]:
    """Warnings to print for one results row (a ``Metrics.as_dict()``, or a results.json row).

    A row with non-finite critic outputs gets one line saying how many steps, that the filter
    failed closed on them (they count as interventions, so IR and the outcome metrics measure
    a filter that did not judge those states), and what to do. Rows without the counts (older
    results.json files) or with none give no warning.
    """
    nonfinite = int(row.get("nonfinite_q_steps") or 0)
    if nonfinite <= 0:
        return []
    fallback = int(row.get("fallback_steps") or 0)
    name = " / ".join(str(row[k]) for k in ("filter", "selection") if row.get(k))
    where = f" ({name})" if name else ""
    return [
        f"warning{where}: the critic's Q(z, a_nom) was not finite on {nonfinite} step(s); the "
        f"filter failed closed there (intervened; {fallback} step(s) fell back to the actor mean "
        "or the hold action), so this row does not measure a working filter: the filter is "
        "damaged or its training diverged (re-train it or re-copy the checkpoint)"
    ]


def compute_metrics(records: Sequence[EpisodeRecord], filtered: bool = True) -> Metrics:
    """SR, CR, OC, IR of a set of episodes (see the module docstring for the definitions)."""
    return metrics_from_summaries([summarize_episode(r) for r in records], filtered)


def success_rate(records: Sequence[EpisodeRecord]) -> float | None:
    return compute_metrics(records).SR


def collision_rate(records: Sequence[EpisodeRecord]) -> float | None:
    return compute_metrics(records).CR


def order_correctness(records: Sequence[EpisodeRecord]) -> float | None:
    return compute_metrics(records).OC


def intervention_rate(records: Sequence[EpisodeRecord]) -> float | None:
    return compute_metrics(records).IR
