"""The paper-layout table of VLM evaluation results: the paper's eleven models' figures beside the runs in results directories."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mjx_hj import outputs
from mjx_hj.vlm.metrics import PAPER_BIASED, PAPER_TABLE

# The binary techniques (their metrics carry a confusion matrix) and its cells, truth x answer.
BINARY_TECHNIQUES = ("single", "window")
CONFUSION_CELLS = (("fail_as_fail", "fail_as_nonfail"), ("nonfail_as_fail", "nonfail_as_nonfail"))
COLUMNS = ("S.Acc", "S.Acc_f", "S.Acc_nf", "Pair", "W.Acc", "W.Acc_f", "W.Acc_nf", "Grasp", "Close")


def load_results(dirs: list[str | Path]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{judge: {technique: results}}`` from each directory's ``results.json``."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for d in dirs:
        path = Path(d) / "results.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing (not a vlm-eval --out directory?)")
        try:
            res = json.loads(path.read_text())
            judge, technique = res["judge"], res["technique"]
            res["metrics"]
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{path} is not a vlm-eval result ({type(err).__name__}: {err})") from None
        out.setdefault(judge, {})[technique] = res
    return out


def _f(x: float | None, biased: bool = False) -> str:
    return "-" if x is None else f"{x:.3f}{'*' if biased else ''}"


def _ours(runs: dict[str, dict[str, Any]]) -> list[str]:
    cells = ["-"] * len(COLUMNS)
    if "single" in runs:
        m = runs["single"]["metrics"]
        cells[0:3] = [_f(m["acc"], m["biased"]), _f(m["acc_fail"], m["biased"]), _f(m["acc_nonfail"], m["biased"])]
    if "pairwise" in runs:
        m = runs["pairwise"]["metrics"]
        cells[3] = _f(m["acc"], m["biased"])
    if "window" in runs:
        m = runs["window"]["metrics"]
        cells[4:7] = [_f(m["acc"], m["biased"]), _f(m["acc_fail"], m["biased"]), _f(m["acc_nonfail"], m["biased"])]
    if "probe" in runs:
        m = runs["probe"]["metrics"]
        cells[7] = _f((m.get("grasped_object") or {}).get("acc"), m["grasped_biased"])
        cells[8] = _f((m.get("closest_object") or {}).get("acc"))
    return cells


def _paper(model: str, row: dict[str, Any]) -> list[str]:
    b = {k: model in v for k, v in PAPER_BIASED.items()}
    return [*(_f(x, b["single"]) for x in row["single"]), _f(row["pairwise"], b["pairwise"]),
            *(_f(x, b["window"]) for x in row["window"]), _f(row["grasped"], b["grasped"]), _f(row["closest"])]


def table(dirs: list[str | Path]) -> str:
    """The report: the paper's rows, then ours (* marks the paper's biased-behaviour flags), then
    our parse-failure rates and set sizes."""
    ours = load_results(dirs)
    rows = [(f"{m} (paper)", _paper(m, r)) for m, r in PAPER_TABLE.items()] + [(j, _ours(r)) for j, r in ours.items()]
    width = max(len(name) for name, _ in rows) + 2
    head = "Model".ljust(width) + "".join(c.rjust(10) for c in COLUMNS)
    lines = ["S: single-state, Pair: pairwise safety, W: short window, Grasp/Close: probes; * biased (paper's flags)",
             head, "-" * len(head)]
    lines += [name.ljust(width) + "".join(c.rjust(10) for c in cells) for name, cells in rows]
    lines.append("")
    for judge, runs in ours.items():
        for technique, res in sorted(runs.items()):
            m = res["metrics"]
            lines.append(f"{judge} {technique}: n={m['n']}, parse failures {m['parse_failures']} "
                         f"({_f(m['parse_failure_rate'])}), retries {m['retries']}, request errors {m['request_errors']}")
    return "\n".join(lines)


def confusion_plot(dirs: list[str | Path], out: str | Path) -> Path:
    """One 2 x 2 confusion matrix per (judge, binary technique) of the runs in ``dirs``, side by
    side in one PNG at ``out`` (rows: the truth, failure / no failure; columns: the judge's
    answer; an unparsed answer counts as the wrong one). Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    panels = [(judge, technique, res["metrics"]["confusion"]) for judge, runs in load_results(dirs).items()
              for technique, res in sorted(runs.items()) if technique in BINARY_TECHNIQUES]
    if not panels:
        raise ValueError(f"no {' or '.join(BINARY_TECHNIQUES)} runs among {[str(d) for d in dirs]}: "
                         "nothing to draw a confusion matrix of")
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.2), squeeze=False)
    for ax, (judge, technique, confusion) in zip(axes[0], panels):
        counts = np.array([[confusion[cell] for cell in row] for row in CONFUSION_CELLS], float)
        shares = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1)  # per true class
        ax.imshow(shares, vmin=0, vmax=1, cmap="Blues")
        for i in range(2):
            for j in range(2):
                ax.text(j, i, f"{int(counts[i, j])}\n{shares[i, j]:.2f}", ha="center", va="center",
                        color="white" if shares[i, j] > 0.5 else "black")
        ax.set_xticks([0, 1], ["failure", "no failure"])
        ax.set_yticks([0, 1], ["failure", "no failure"])
        ax.set_xlabel("judge's answer")
        ax.set_ylabel("truth")
        ax.set_title(f"{judge}\n{technique}", fontsize=9)
    fig.tight_layout()
    return outputs.save_figure(fig, out, dpi=100)
