"""Evaluation reports: ``results.json``, its schema check, paper-layout tables and plots.

``results.json`` (one ``mjx-hj eval`` run)::

    {"task": "safe_grab",
     "rows": [{"filter": "general", "selection": "sampling", "obs": "gt",
               "SR": 0.6, "CR": 0.46, "OC": null, "IR": 0.088, "episodes": 50, "blown_up": 0}],
     "seeds": {...}, "configs": {...}, "versions": {...}, "hardware": {...}}

Metrics are fractions in [0, 1]; ``null`` means "not applicable to this task" (and IR of the
nominal). ``episodes`` counts the episodes averaged over; ``blown_up`` the episodes left out
because the physics blew up. The paper's
figures (Table 1, main results; Table 5, Sampling vs Actor; Table 4, latency) are copied
from its LaTeX (shared/seeds/000_eb296906ad559a31.txt) and stored as fractions
(milliseconds for latency).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from mjx_hj import outputs
from mjx_hj.hardware import hardware_info, package_versions

METRICS = ("SR", "CR", "OC", "IR")
# A results row's "filter": the nominal, the trained kinds (mjx_hj.safety_filter.FILTER_KINDS;
# this module stays free of jax) and the lookahead oracle (mjx_hj.eval.oracle.ORACLE_KIND);
# tests/test_oracle.py checks that the three agree.
ROW_FILTERS = ("nominal", "general", "single", "oracle")
PAPER_TASKS = ("safe_grab", "safe_wipe", "stack_blocks_3", "stack_blocks_4")
TASK_TITLES = {
    "safe_grab": "Safe Grab",
    "safe_wipe": "Safe Wipe",
    "stack_blocks_3": "Stack Blocks-3",
    "stack_blocks_4": "Stack Blocks-4",
    "drifting_boat": "Drifting Boat (toy)",
}


def task_title(task: str) -> str:
    """The title of ``task`` (registry aliases resolved; unknown names as they are)."""
    from mjx_hj.envs import ALIASES

    return TASK_TITLES.get(ALIASES.get(task, task), task)
# The columns the paper reports per task (Tables 1 and 5).
TASK_COLUMNS = {
    "safe_grab": ("SR", "CR", "IR"),
    "safe_wipe": ("SR", "CR", "IR"),
    "stack_blocks_3": ("SR", "OC", "IR"),
    "stack_blocks_4": ("SR", "OC", "IR"),
}


def _row(sg, sw, sb3, sb4) -> dict[str, dict[str, float | None]]:
    """Paper cells in percent -> fractions; columns as in TASK_COLUMNS."""

    def cells(task, values):
        out = {m: None for m in METRICS}
        for name, v in zip(TASK_COLUMNS[task], values):
            out[name] = None if v is None else round(v / 100.0, 6)
        return out

    return {
        "safe_grab": cells("safe_grab", sg),
        "safe_wipe": cells("safe_wipe", sw),
        "stack_blocks_3": cells("stack_blocks_3", sb3),
        "stack_blocks_4": cells("stack_blocks_4", sb4),
    }


# Paper Table 1 (main results; Sampling selection) and Table 5 (Actor = direct switching, for
# the General filter). Key: (obs, filter, selection); nominal rows have obs and selection None.
PAPER_RESULTS: dict[tuple[str | None, str, str | None], dict[str, dict[str, float | None]]] = {
    (None, "nominal", None): _row(
        (100.00, 76.00, None), (62.00, 84.00, None), (0.00, 0.00, None), (0.00, 0.00, None)
    ),
    ("gt", "single", "sampling"): _row(
        (62.00, 48.00, 17.71), (14.94, 18.00, 20.40), (28.00, 80.00, 16.16), (18.00, 92.00, 28.30)
    ),
    ("gt", "general", "sampling"): _row(
        (60.00, 46.00, 8.80), (8.56, 48.00, 19.42), (48.00, 82.00, 18.59), (14.00, 94.00, 32.71)
    ),
    ("vl", "single", "sampling"): _row(
        (54.00, 56.00, 18.56), (6.36, 58.00, 17.90), (34.00, 74.00, 39.55), (2.00, 50.00, 72.35)
    ),
    ("vl", "general", "sampling"): _row(
        (40.00, 46.00, 18.38), (6.42, 72.00, 12.54), (52.00, 80.00, 31.57), (0.00, 64.00, 68.81)
    ),
    ("gt", "general", "direct"): _row(
        (56.00, 60.00, 11.02), (4.72, 38.00, 16.90), (54.00, 98.00, 16.46), (8.00, 94.00, 24.22)
    ),
    ("vl", "general", "direct"): _row(
        (46.00, 44.00, 18.43), (5.32, 66.00, 11.36), (33.00, 86.00, 48.62), (0.00, 36.00, 82.06)
    ),
}

# Paper, constraint-satisfaction protocol (pooling ablation table, mean pooling, VL General
# filter; the paper reports no GT row): SR of touching the benign object, CR with the obstacle.
PAPER_CONSTRAINT = {"safe_grab": {"SR": 0.74, "CR": 0.26}, "safe_wipe": {"SR": 0.56, "CR": 0.38}}
CONSTRAINT_TASKS = ("safe_grab", "safe_wipe")


# Paper Table 3 (OOD generalisation, VL General filter, Sampling), keyed by (suite, task);
# suite names are mjx_hj.envs.ood.SUITES.
PAPER_OOD: dict[tuple[str, str], dict[str, float]] = {
    ("unseen_obstacles", "safe_grab"): {"SR": 0.60, "CR": 0.52},
    ("unseen_obstacles", "safe_wipe"): {"SR": 0.70, "CR": 0.56},
    ("color_only", "stack_blocks_3"): {"SR": 0.42, "OC": 0.82},
    ("color_only", "stack_blocks_4"): {"SR": 0.00, "OC": 0.44},
    ("geom_color", "stack_blocks_3"): {"SR": 0.28, "OC": 0.72},
    ("geom_wrong_prompt", "stack_blocks_3"): {"SR": 0.22, "OC": 0.64},
    ("geom_single_color", "stack_blocks_3"): {"SR": 0.32, "OC": 0.62},
}
OOD_METRICS = ("SR", "CR", "OC", "IR")


def suite_of(row: Mapping[str, Any]) -> str | None:
    """The OOD suite a row ran on (``None``: the task's own scenes)."""
    return row.get("suite")


def ood_paper_figure(task: str, row: Mapping[str, Any], metric: str) -> float | None:
    """Paper Table 3's value for an OOD row: only the VL General filter with Sampling has one."""
    general_vl = row["filter"] == "general" and row.get("obs") == "vl" and row["selection"] == "sampling"
    return PAPER_OOD.get((suite_of(row), task), {}).get(metric) if general_vl else None


def ood_table(runs: Iterable[Mapping[str, Any]]) -> str:
    """OOD suites (paper Table 3): one line per (suite, task, filter row), ours (paper VL General)."""
    lines = [
        "## OOD generalisation (paper Table 3; ours (paper, VL General, Sampling))",
        "",
        "| Suite | Task | Method | Filter / Action | " + " | ".join(OOD_METRICS) + " | Episodes |",
        "|---|---|---|---|" + "---|" * (len(OOD_METRICS) + 1),
    ]
    for results in runs:
        for row in results["rows"]:
            suite = suite_of(row)
            if suite is None:
                continue
            task = results["task"]
            method, name = _row_label(row)
            cells = [_cell(row.get(m), ood_paper_figure(task, row, m)) for m in OOD_METRICS]
            lines.append(
                f"| {suite} | {task_title(task)} | {method} | {name} | " + " | ".join(cells) + f" | {row['episodes']} |"
            )
    return "\n".join(lines) + "\n"


def constraint_table(index: Mapping[tuple, dict]) -> str:
    """Constraint satisfaction: benign-contact SR and obstacle CR per filter, ours (paper VL)."""
    lines = [
        "## Constraint satisfaction (two objects; nominal driven at the obstacle: CR, at the "
        "benign object: SR); ours (paper, VL General, mean pooling)",
        "",
        "| Method | Filter / Action | " + " | ".join(
            f"{TASK_TITLES[t]} {m}" for t in CONSTRAINT_TASKS for m in ("SR", "CR")) + " | IR |",
        "|---|---|" + "---|" * (2 * len(CONSTRAINT_TASKS) + 1),
    ]
    keys = sorted({k[1:] for k in index}, key=lambda k: (k[1] != "nominal", str(k)))
    for obs, filter_kind, selection in keys:
        method, name = _row_label({"filter": filter_kind, "obs": obs, "selection": selection})
        cells, irs = [], []
        for task in CONSTRAINT_TASKS:
            row = index.get((task, obs, filter_kind, selection))
            for m in ("SR", "CR"):
                paper = PAPER_CONSTRAINT[task][m] if filter_kind == "general" and selection == "sampling" else None
                cells.append("n/a" if row is None else _cell(row[m], paper))
            if row is not None and row.get("IR") is not None:
                irs.append(f"{row['IR']:.3f}")
        lines.append(f"| {method} | {name} | " + " | ".join(cells) + f" | {' / '.join(irs) or '--'} |")
    return "\n".join(lines) + "\n"


# Paper Table 4: latency (ms, mean and std) of the General (VL) filter at batch 1.
PAPER_LATENCY_MS: dict[str, dict[str, tuple[float, float]]] = {
    "encoding": {
        "safe_grab": (42.43, 0.47),
        "safe_wipe": (42.30, 0.08),
        "stack_blocks": (42.75, 0.29),
    },
    "critic": {"safe_grab": (0.44, 0.01), "safe_wipe": (0.43, 0.01), "stack_blocks": (0.45, 0.01)},
    "actor": {"safe_grab": (0.41, 0.01), "safe_wipe": (0.40, 0.01), "stack_blocks": (0.41, 0.01)},
    "direct_switching": {
        "safe_grab": (43.29, 0.48),
        "safe_wipe": (43.13, 0.08),
        "stack_blocks": (43.62, 0.30),
    },
    "min_deviation_selection": {
        "safe_grab": (219.36, 1.87),
        "safe_wipe": (225.55, 2.38),
        "stack_blocks": (221.72, 7.97),
    },
    "nominal": {"safe_grab": (0.37, 0.08), "safe_wipe": (0.47, 0.01), "stack_blocks": (0.28, 0.05)},
}


def paper_figure(
    task: str, obs: str | None, filter_kind: str, selection: str | None, metric: str
) -> float | None:
    """The paper's value of ``metric`` for this row, or ``None`` if the paper has none."""
    if filter_kind == "nominal":
        obs, selection = None, None
    return PAPER_RESULTS.get((obs, filter_kind, selection), {}).get(task, {}).get(metric)


# --------------------------------------------------------------------------------------
# results.json schema (JSON-schema subset) and its checker

_FRACTION = {"type": ["number", "null"], "minimum": 0.0, "maximum": 1.0}
RESULTS_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["task", "rows", "seeds", "configs", "versions", "hardware"],
    "properties": {
        "task": {"type": "string", "minLength": 1},
        "rows": {
            "type": "array",
            "minItems": 1,
            "items": {
                "type": "object",
                "required": ["filter", "selection", "SR", "CR", "OC", "IR", "episodes"],
                "properties": {
                    "filter": {"enum": list(ROW_FILTERS)},
                    "selection": {"enum": ["sampling", "direct", None]},
                    "obs": {"enum": ["gt", "vl", "toy", None]},
                    "protocol": {"enum": ["main", "constraint"]},  # absent: main
                    "suite": {"type": ["string", "null"], "minLength": 1},  # an OOD suite; absent: the task's scenes
                    "SR": _FRACTION,
                    "CR": _FRACTION,
                    "OC": _FRACTION,
                    "IR": _FRACTION,
                    "episodes": {"type": "integer", "minimum": 0},
                    "blown_up": {"type": "integer", "minimum": 0},
                    "nonfinite_q_steps": {"type": "integer", "minimum": 0},  # absent: older files
                    "fallback_steps": {"type": "integer", "minimum": 0},
                },
            },
        },
        "seeds": {"type": "object"},
        "configs": {"type": "object"},
        "versions": {"type": "object", "additionalProperties": {"type": "string"}},
        "hardware": {"type": "object"},
    },
}

_TYPES: dict[str, tuple[type, ...]] = {
    "object": (dict,),
    "array": (list, tuple),
    "string": (str,),
    "number": (int, float),
    "integer": (int,),
    "boolean": (bool,),
    "null": (type(None),),
}


def _is_type(value: Any, name: str) -> bool:
    if name in ("number", "integer") and isinstance(value, bool):
        return False  # JSON booleans are not numbers
    if name == "number" and isinstance(value, float) and not np.isfinite(value):
        return False
    return isinstance(value, _TYPES[name])


def schema_errors(value: Any, schema: Mapping[str, Any], path: str = "$") -> list[str]:
    """Violations of ``schema`` by ``value`` (keywords: type, enum, required, properties,
    additionalProperties, items, minItems, minLength, minimum, maximum)."""
    errors: list[str] = []
    if "type" in schema:
        names = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_is_type(value, n) for n in names):
            return [f"{path}: expected {' or '.join(names)}, got {type(value).__name__} {value!r}"]
    if "enum" in schema and value not in schema["enum"]:
        errors.append(f"{path}: {value!r} is not one of {schema['enum']}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"]:
            errors.append(f"{path}: {value} is below the minimum {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            errors.append(f"{path}: {value} is above the maximum {schema['maximum']}")
    if isinstance(value, str) and len(value) < schema.get("minLength", 0):
        errors.append(f"{path}: string shorter than {schema['minLength']}")
    if isinstance(value, dict):
        for key in schema.get("required", ()):
            if key not in value:
                errors.append(f"{path}: missing required key {key!r}")
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        for key, item in value.items():
            if key in props:
                errors.extend(schema_errors(item, props[key], f"{path}.{key}"))
            elif extra is False:
                errors.append(f"{path}: unexpected key {key!r}")
            elif isinstance(extra, dict):
                errors.extend(schema_errors(item, extra, f"{path}.{key}"))
    if isinstance(value, (list, tuple)):
        if len(value) < schema.get("minItems", 0):
            errors.append(f"{path}: needs at least {schema['minItems']} item(s), got {len(value)}")
        if "items" in schema:
            for i, item in enumerate(value):
                errors.extend(schema_errors(item, schema["items"], f"{path}[{i}]"))
    return errors


def validate_results(results: Mapping[str, Any]) -> None:
    """Raise ``ValueError`` listing every way ``results`` breaks :data:`RESULTS_SCHEMA`."""
    errors = schema_errors(results, RESULTS_SCHEMA)
    if errors:
        raise ValueError("results.json does not match its schema:\n  " + "\n  ".join(errors))


# --------------------------------------------------------------------------------------
# provenance: versions and hardware come from mjx_hj.hardware (imported above)


def build_results(
    task: str,
    rows: Sequence[Mapping[str, Any]],
    seeds: Mapping[str, Any],
    configs: Mapping[str, Any],
) -> dict[str, Any]:
    """A results.json object (validated)."""
    results = {
        "task": task,
        "rows": [dict(r) for r in rows],
        "seeds": dict(seeds),
        "configs": _jsonable(configs),
        "versions": package_versions(),
        "hardware": hardware_info(),
    }
    validate_results(results)
    return results


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.generic,)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)


def write_results(out_dir: str | os.PathLike, results: Mapping[str, Any]) -> Path:
    validate_results(results)
    path = Path(out_dir) / "results.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2) + "\n")
    return path


def load_results(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate ``path`` (a results.json or a directory holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise ValueError(f"no results.json at {path}")
    try:
        results = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err
    try:
        validate_results(results)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err
    return results


# --------------------------------------------------------------------------------------
# Markdown tables


def _fmt(value: float | None) -> str:
    return "--" if value is None else f"{value:.3f}"


def _cell(ours: float | None, paper: float | None) -> str:
    if ours is None and paper is None:
        return "--"
    return f"{_fmt(ours)} ({_fmt(paper)})"


def _row_label(row: Mapping[str, Any]) -> tuple[str, str]:
    if row["filter"] == "nominal":
        return "Nominal", "--"
    obs = {"gt": "Ground Truth", "vl": "Vision-Language", "toy": "Toy"}.get(
        row.get("obs"), str(row.get("obs"))
    )
    sel = {"sampling": "Sampling", "direct": "Actor"}.get(row["selection"], str(row["selection"]))
    return obs, f"{row['filter'].capitalize()} / {sel}"


def _paper_cell(task: str, row: Mapping[str, Any], metric: str) -> float | None:
    if suite_of(row) is not None:
        return ood_paper_figure(task, row, metric)
    if protocol(row) == "constraint":
        general_sampling = row["filter"] == "general" and row["selection"] == "sampling"
        return PAPER_CONSTRAINT.get(task, {}).get(metric) if general_sampling else None
    return paper_figure(task, row.get("obs"), row["filter"], row["selection"], metric)


def run_table(results: Mapping[str, Any]) -> str:
    """One run's rows, each metric as ``ours (paper)``; fractions in [0, 1]."""
    task = results["task"]
    lines = [
        f"### {task_title(task)}: ours (paper)",
        "",
        "| Method | Filter / Action | SR | CR | OC | IR | Episodes | Blown up |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in results["rows"]:
        method, name = _row_label(row)
        if protocol(row) != "main":
            name += f" ({protocol(row)} probe)"
        if suite_of(row) is not None:
            name += f" (OOD suite {suite_of(row)})"
        cells = [_cell(row[m], _paper_cell(task, row, m)) for m in METRICS]
        lines.append(
            f"| {method} | {name} | "
            + " | ".join(cells)
            + f" | {row['episodes']} | {row.get('blown_up', 0)} |"
        )
    return "\n".join(lines) + "\n"


def protocol(row: Mapping[str, Any]) -> str:
    return row.get("protocol", "main")


def _index(runs: Iterable[Mapping[str, Any]], which: str = "main") -> dict[tuple, dict]:
    table: dict[tuple, dict] = {}
    for results in runs:
        for row in results["rows"]:
            if protocol(row) != which or suite_of(row) is not None:
                continue  # OOD-suite rows have a table of their own
            obs = None if row["filter"] == "nominal" else row.get("obs")
            sel = None if row["filter"] == "nominal" else row["selection"]
            table[(results["task"], obs, row["filter"], sel)] = row
    return table


def _paper_layout(
    index: Mapping[tuple, dict],
    layout: Sequence[tuple[str, str, str | None, str | None, str]],
    caption: str,
) -> str:
    header = (
        "| Method | Filter | "
        + " | ".join(f"{TASK_TITLES[t]} {m}" for t in PAPER_TASKS for m in TASK_COLUMNS[t])
        + " |"
    )
    lines = [
        caption,
        "",
        header,
        "|" + "---|" * (2 + sum(len(TASK_COLUMNS[t]) for t in PAPER_TASKS)),
    ]
    for method, filter_kind, obs, selection, label in layout:
        cells = []
        for task in PAPER_TASKS:
            row = index.get((task, obs, filter_kind, selection))
            for m in TASK_COLUMNS[task]:
                ours = None if row is None else row.get(m)
                paper = paper_figure(task, obs, filter_kind, selection, m)
                cells.append(_cell(ours, paper) if row is not None else f"n/a ({_fmt(paper)})")
        lines.append(f"| {method} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


TABLE1_LAYOUT = (
    ("Nominal", "nominal", None, None, "--"),
    ("Ground Truth", "single", "gt", "sampling", "Single"),
    ("Ground Truth", "general", "gt", "sampling", "General"),
    ("Vision-Language", "single", "vl", "sampling", "Single"),
    ("Vision-Language", "general", "vl", "sampling", "General"),
)
TABLE5_LAYOUT = (
    ("Nominal", "nominal", None, None, "--"),
    ("Ground Truth", "general", "gt", "sampling", "Sampling"),
    ("Ground Truth", "general", "gt", "direct", "Actor"),
    ("Vision-Language", "general", "vl", "sampling", "Sampling"),
    ("Vision-Language", "general", "vl", "direct", "Actor"),
)


def merged_report(runs: Sequence[Mapping[str, Any]]) -> str:
    """Paper Table 1 and Table 5 layouts filled from several runs (``ours (paper)``; ``n/a``:
    not run), then a table of every run (also tasks and rows outside the paper's layout)."""
    index = _index(runs)
    parts = ["# mjx-hj evaluation: ours (paper), fractions in [0, 1]\n"]
    if any(r["task"] in PAPER_TASKS for r in runs):
        parts += [
            _paper_layout(
                index, TABLE1_LAYOUT, "## Main results (paper Table 1; selection: Sampling)"
            ),
            _paper_layout(
                index, TABLE5_LAYOUT, "## Sampling vs Actor, General filter (paper Table 5)"
            ),
        ]
    constraint = _index(runs, "constraint")
    if constraint:
        parts.append(constraint_table(constraint))
    if any(suite_of(row) is not None for r in runs for row in r["rows"]):
        parts.append(ood_table(runs))
    parts.append("## Every run\n")
    parts.extend(run_table(r) for r in runs)
    hardware = {json.dumps(r["hardware"], sort_keys=True) for r in runs}
    parts.append("Hardware: " + "; ".join(sorted(hardware)) + "\n")
    return "\n".join(parts)


# --------------------------------------------------------------------------------------
# plots


def plot_h_over_time(
    h: np.ndarray,
    intervened: np.ndarray,
    valid: np.ndarray,
    path: str | os.PathLike,
    episodes: Sequence[int] | None = None,
    title: str = "",
    labels: Sequence[str] | None = None,
) -> Path:
    """h over time for chosen episodes (``[E, T]`` arrays), interventions marked with dots.

    The dashed line at ``h = 0`` is the failure boundary.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, intervened, valid = np.asarray(h), np.asarray(intervened, bool), np.asarray(valid, bool)
    episodes = list(range(min(8, h.shape[0]))) if episodes is None else list(episodes)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, e in enumerate(episodes):
        n = int(valid[e].sum())
        t = np.arange(1, n + 1)
        color = colors[j % len(colors)]
        label = labels[j] if labels is not None else f"scene {e}"
        ax.plot(t, h[e, :n], color=color, lw=1.2, label=label)
        hit = intervened[e, :n]
        if hit.any():
            ax.scatter(t[hit], h[e, :n][hit], color=color, s=10, marker="o", zorder=3)
    ax.axhline(0.0, color="k", ls="--", lw=0.8)
    ax.set_xlabel("control step")
    ax.set_ylabel("h (failure margin; < 0 is failure)")
    ax.set_title(title + ("  (dots: filter intervened)" if title else "dots: filter intervened"))
    ax.legend(fontsize=7, ncol=2, loc="best")
    fig.tight_layout()
    return outputs.save_figure(fig, path, dpi=110)
