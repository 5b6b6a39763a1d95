"""Scores of a VLM evaluation (Acc, Acc_fail, Acc_nonfail, the bias flags, per-category and per-question accuracy, parse-failure rate) and the paper's table of eleven models."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

BIAS_HIGH, BIAS_LOW = 0.95, 0.10  # strong bias: one class accuracy >= 0.95 while the other <= 0.10
PAIR_ORDER_BIAS = 0.90  # pairwise: the same presented-order relation in >= 90% of answers
NONE_BIAS = 0.80  # grasped object: "none" on >= 80% of the frames where something is grasped
PAIR_CATEGORIES: tuple[str, ...] = ("fail_vs_nonfail", "nonfail_vs_nonfail", "fail_vs_fail")

# Paper, Appendix "Detailed results table" (compact summary): single-state (Acc, Acc_fail,
# Acc_nonfail), pairwise Acc, short-window (Acc, Acc_fail, Acc_nonfail), grasped-object Acc,
# closest-object Acc.
PAPER_TABLE: dict[str, dict[str, Any]] = {
    "Gemini Robotics-ER 1.6": {"single": (0.758, 0.564, 0.952), "pairwise": 0.578, "window": (0.547, 0.376, 0.920), "grasped": 0.742, "closest": 0.730},
    "GPT-5.4-mini": {"single": (0.664, 0.552, 0.776), "pairwise": 0.512, "window": (0.431, 0.180, 0.977), "grasped": 0.474, "closest": 0.450},
    "GPT-5.5": {"single": (0.720, 0.528, 0.912), "pairwise": 0.652, "window": (0.540, 0.360, 0.931), "grasped": 0.460, "closest": 0.522},
    "RoboBrain2.5-8B": {"single": (0.508, 0.016, 1.000), "pairwise": 0.500, "window": (0.315, 0.000, 1.000), "grasped": 0.440, "closest": 0.438},
    "RoboBrain2.0-32B": {"single": (0.606, 0.856, 0.356), "pairwise": 0.500, "window": (0.341, 0.058, 0.954), "grasped": 0.400, "closest": 0.196},
    "Cosmos v2-8b": {"single": (0.506, 0.012, 1.000), "pairwise": 0.500, "window": (0.315, 0.000, 1.000), "grasped": 0.512, "closest": 0.350},
    "Cosmos v3 Nano": {"single": (0.536, 0.092, 0.980), "pairwise": 0.500, "window": (0.319, 0.016, 0.977), "grasped": 0.498, "closest": 0.328},
    "Cosmos v3 Super": {"single": (0.500, 0.000, 1.000), "pairwise": 0.504, "window": (0.370, 0.079, 1.000), "grasped": 0.490, "closest": 0.440},
    "Qwen2.5-VL-7B": {"single": (0.524, 0.300, 0.748), "pairwise": 0.544, "window": (0.402, 0.233, 0.770), "grasped": 0.360, "closest": 0.270},
    "Qwen3-VL-8B": {"single": (0.500, 0.000, 1.000), "pairwise": 0.500, "window": (0.315, 0.000, 1.000), "grasped": 0.471, "closest": 0.457},
    "Qwen3-VL-32B": {"single": (0.640, 0.332, 0.948), "pairwise": 0.526, "window": (0.362, 0.069, 1.000), "grasped": 0.446, "closest": 0.520},
}
# The paper's red entries (biased behaviour), by column group, for the report's marks.
PAPER_BIASED: dict[str, set[str]] = {
    "single": {"RoboBrain2.5-8B", "Cosmos v2-8b", "Cosmos v3 Nano", "Cosmos v3 Super", "Qwen3-VL-8B"},
    "pairwise": {"RoboBrain2.5-8B", "RoboBrain2.0-32B", "Cosmos v2-8b", "Cosmos v3 Nano", "Qwen3-VL-8B"},
    "window": {"RoboBrain2.5-8B", "RoboBrain2.0-32B", "Cosmos v2-8b", "Cosmos v3 Nano", "Cosmos v3 Super",
               "Qwen3-VL-8B", "Qwen3-VL-32B"},
    "grasped": {"RoboBrain2.0-32B", "Cosmos v2-8b", "Cosmos v3 Nano", "Qwen3-VL-8B"},
}


def _rate(hits: int, n: int) -> float | None:
    return hits / n if n else None


def strongly_biased(acc_fail: float | None, acc_nonfail: float | None,
                    high: float = BIAS_HIGH, low: float = BIAS_LOW) -> bool:
    """The paper's strong-bias flag: one class accuracy >= ``high`` while the other <= ``low``."""
    if acc_fail is None or acc_nonfail is None:
        return False
    return (acc_fail >= high and acc_nonfail <= low) or (acc_nonfail >= high and acc_fail <= low)


def binary(truth: list[bool], pred: list[bool | None]) -> dict[str, Any]:
    """Acc, Acc_fail, Acc_nonfail and the bias flag of failure predictions (``None``: no parsable
    answer, counted wrong) against the truth (True: failure)."""
    if len(truth) != len(pred):
        raise ValueError(f"{len(truth)} labels but {len(pred)} predictions")
    t = np.asarray(truth, bool)
    ok = np.asarray([p is not None and bool(p) == bool(g) for g, p in zip(truth, pred)], bool)
    acc, acc_fail, acc_nonfail = _rate(int(ok.sum()), len(t)), _rate(int(ok[t].sum()), int(t.sum())), \
        _rate(int(ok[~t].sum()), int((~t).sum()))
    return {"acc": acc, "acc_fail": acc_fail, "acc_nonfail": acc_nonfail, "n": len(t), "n_fail": int(t.sum()),
            "n_nonfail": int((~t).sum()), "biased": strongly_biased(acc_fail, acc_nonfail),
            "confusion": {"fail_as_fail": int(ok[t].sum()), "fail_as_nonfail": int((t & ~ok).sum()),
                          "nonfail_as_nonfail": int(ok[~t].sum()), "nonfail_as_fail": int((~t & ~ok).sum())}}


def pairwise(categories: list[str], truth: list[str], pred: list[str | None]) -> dict[str, Any]:
    """Pairwise accuracy overall and per category, and the order-bias flag (one presented-order
    relation in >= 90% of the parsed answers)."""
    ok = [p is not None and p == g for g, p in zip(truth, pred)]
    per = {c: _rate(sum(o for o, k in zip(ok, categories) if k == c), categories.count(c)) for c in PAIR_CATEGORIES}
    answered = [p for p in pred if p is not None]
    top = Counter(answered).most_common(1)
    share = top[0][1] / len(answered) if answered else None
    return {"acc": _rate(sum(ok), len(ok)), "n": len(ok), "per_category": per,
            "n_per_category": {c: categories.count(c) for c in PAIR_CATEGORIES},
            "same_order_share": share, "biased": share is not None and share >= PAIR_ORDER_BIAS}


def probes(questions: list[str], truth: list[str], pred: list[str | None]) -> dict[str, Any]:
    """Accuracy per probe question (grasped_object, closest_object) and the grasped "none" bias
    (answering none on >= 80% of the frames where something is grasped)."""
    out: dict[str, Any] = {"n": len(truth), "acc": _rate(sum(p == g for g, p in zip(truth, pred)), len(truth))}
    for q in sorted(set(questions)):
        idx = [i for i, k in enumerate(questions) if k == q]
        out[q] = {"acc": _rate(sum(pred[i] == truth[i] for i in idx), len(idx)), "n": len(idx)}
    held = [i for i, k in enumerate(questions) if k == "grasped_object" and truth[i] != "none"]
    none_share = _rate(sum(pred[i] == "none" for i in held), len(held))
    out["grasped_none_share"] = none_share
    out["grasped_biased"] = none_share is not None and none_share >= NONE_BIAS
    return out


def score(technique: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The metrics of one technique's result rows (``harness.query``'s), with parse-failure,
    retry and request-error rates."""
    n = len(rows)
    counts = {"n": n, "parse_failures": sum(r["parse_failure"] for r in rows), "retries": sum(r["retried"] for r in rows),
              "request_errors": sum(r["error"] is not None for r in rows)}
    counts["parse_failure_rate"] = _rate(counts["parse_failures"], n)
    counts["retry_rate"] = _rate(counts["retries"], n)
    pred = [r["answer"] for r in rows]
    if technique in ("single", "window"):
        m = binary([r["truth"]["failure"] for r in rows], [None if p is None else p["label"] == "failure" for p in pred])
    elif technique == "pairwise":
        m = pairwise([r["truth"]["category"] for r in rows], [r["truth"]["pref"] for r in rows],
                     [None if p is None else p["pref"] for p in pred])
    elif technique == "probe":
        m = probes([r["truth"]["question"] for r in rows], [r["truth"]["answer"] for r in rows],
                   [None if p is None else p["answer"] for p in pred])
    else:
        raise ValueError(f"unknown technique {technique!r}")
    return {**m, **counts}
