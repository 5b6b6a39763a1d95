"""The constraint language: the paper's templates <-> a structured ``Constraint``.

Templates (paper Section 4.1 and Appendix A):

- Safe Grab / Safe Wipe: ``"avoid the <object>"`` and ``"avoid the <object> and the <object>"``;
- Stack Blocks: ``"grasp the <color> cube"`` (and, for the OOD suites, ``"... cylinder"``).

Each task has a *training vocabulary* (the nouns a GT filter's multi-hot covers) and an
*unseen vocabulary* for the out-of-distribution suites. Parsing accepts both; the GT
multi-hot accepts only the training vocabulary. Unknown words raise ``ValueError`` naming
the bad words and listing the accepted ones.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Literal

import numpy as np

AVOID_TRAINING = ("milk box", "wine bottle", "black book")
AVOID_UNSEEN = ("moka pot", "yellow book", "white box")
STACK_COLORS_3 = ("green", "blue", "red")
STACK_COLORS_4 = ("green", "blue", "red", "white")
UNSEEN_COLORS = ("yellow", "purple", "orange", "pink", "cyan")
SHAPES = ("cube", "cylinder")
# The text of a code naming no target (possible mid-episode on Stack Blocks): what a VL filter reads then.
NO_CONSTRAINT_TEXT = "none"


@dataclasses.dataclass(frozen=True)
class Vocabulary:
    """What one task's constraints may name."""

    kind: Literal["avoid", "grasp"]
    training: tuple[str, ...]  # object names (avoid) or colours (grasp), in multi-hot order
    unseen: tuple[str, ...]
    max_targets: int

    @property
    def accepted(self) -> tuple[str, ...]:
        return self.training + self.unseen


VOCABULARIES: dict[str, Vocabulary] = {
    "safe_grab": Vocabulary("avoid", AVOID_TRAINING, AVOID_UNSEEN, 2),
    "safe_wipe": Vocabulary("avoid", AVOID_TRAINING, AVOID_UNSEEN, 2),
    "stack_blocks_3": Vocabulary("grasp", STACK_COLORS_3, UNSEEN_COLORS, 1),
    "stack_blocks_4": Vocabulary("grasp", STACK_COLORS_4, UNSEEN_COLORS, 1),
}


def vocabulary(task: str) -> Vocabulary:
    if task not in VOCABULARIES:
        raise ValueError(f"unknown task {task!r}; accepted tasks: {sorted(VOCABULARIES)}")
    return VOCABULARIES[task]


@dataclasses.dataclass(frozen=True)
class Constraint:
    """A parsed constraint. ``targets`` are object names (avoid) or colours (grasp)."""

    kind: Literal["avoid", "grasp"]
    targets: tuple[str, ...]
    shape: str = "cube"  # grasp constraints only

    def text(self) -> str:
        if self.kind == "avoid":
            return "avoid " + " and ".join(f"the {t}" for t in self.targets)
        return f"grasp the {self.targets[0]} {self.shape}"


_AVOID = re.compile(r"^avoid (?P<rest>.+)$")
_GRASP = re.compile(r"^grasp the (?P<color>\w+) (?P<shape>\w+)$")


def _normalise(text: str) -> str:
    return " ".join(text.lower().strip().rstrip(".").split())


def parse(text: str, task: str) -> Constraint:
    """Parse one of the paper's templates for ``task``.

    >>> parse("avoid the milk box and the wine bottle", "safe_grab").targets
    ('milk box', 'wine bottle')
    """
    vocab = vocabulary(task)
    clean = _normalise(text)
    if vocab.kind == "avoid":
        match = _AVOID.match(clean)
        if not match:
            raise ValueError(
                f"constraint {text!r} does not follow the {task} template "
                "'avoid the <object>[ and the <object>]'"
            )
        parts = [p.strip() for p in match["rest"].split(" and ")]
        names = []
        for part in parts:
            if not part.startswith("the "):
                raise ValueError(f"constraint {text!r}: expected 'the <object>', got {part!r}")
            names.append(part[4:])
        bad = [n for n in names if n not in vocab.accepted]
        if bad:
            raise ValueError(
                f"constraint {text!r} names unknown object(s) {bad}; "
                f"accepted objects for {task}: {list(vocab.accepted)}"
            )
        if len(names) > vocab.max_targets or len(set(names)) != len(names):
            raise ValueError(
                f"constraint {text!r}: {task} takes 1 to {vocab.max_targets} distinct objects"
            )
        return Constraint("avoid", tuple(names))
    match = _GRASP.match(clean)
    if not match:
        raise ValueError(
            f"constraint {text!r} does not follow the {task} template "
            "'grasp the <color> cube' (or '... cylinder')"
        )
    color, shape = match["color"], match["shape"]
    if color not in vocab.accepted:
        raise ValueError(
            f"constraint {text!r} names unknown colour {color!r}; "
            f"accepted colours for {task}: {list(vocab.accepted)}"
        )
    if shape not in SHAPES:
        raise ValueError(
            f"constraint {text!r} names unknown shape {shape!r}; accepted shapes: {list(SHAPES)}"
        )
    return Constraint("grasp", (color,), shape)


def multi_hot(constraint: Constraint, task: str) -> np.ndarray:
    """The GT encoding: one slot per training-vocabulary word, in vocabulary order."""
    vocab = vocabulary(task)
    if constraint.kind != vocab.kind:
        raise ValueError(f"a {constraint.kind!r} constraint does not apply to {task}")
    outside = [t for t in constraint.targets if t not in vocab.training]
    if outside:
        raise ValueError(
            f"{outside} are outside the GT vocabulary of {task} (a GT filter can only "
            f"encode {list(vocab.training)}); use a VL filter for unseen objects"
        )
    if constraint.kind == "grasp" and constraint.shape != "cube":
        raise ValueError(f"GT filters of {task} are trained on cubes, not {constraint.shape!r}")
    code = np.zeros(len(vocab.training), np.float32)
    for t in constraint.targets:
        code[vocab.training.index(t)] = 1.0
    return code


def named_words(code: np.ndarray, words: tuple[str, ...], what: str = "multi-hot") -> tuple[str, ...]:
    """The entries of ``words`` whose entry of ``code`` is set (> 0.5), in ``words``' order."""
    code = np.asarray(code)
    if code.shape != (len(words),):
        raise ValueError(f"{what} must have shape ({len(words)},), got {code.shape}")
    return tuple(w for w, c in zip(words, code) if c > 0.5)


def from_multi_hot(code: np.ndarray, task: str) -> Constraint:
    """Inverse of :func:`multi_hot`."""
    vocab = vocabulary(task)
    code = np.asarray(code)
    names = named_words(code, vocab.training, f"multi-hot for {task}")
    if not names:
        raise ValueError(f"multi-hot {code.tolist()} names no {vocab.kind} target")
    return Constraint(vocab.kind, names)


def atomic_constraints(task: str) -> tuple[Constraint, ...]:
    """One constraint per training word: what each Single filter is trained on."""
    vocab = vocabulary(task)
    return tuple(Constraint(vocab.kind, (w,)) for w in vocab.training)
