"""Checks a built trajectory dataset (counts, rows vs video frames, labels vs distances) and prints its statistics card."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from mjx_hj.dataset import labels as lab
from mjx_hj.dataset.reader import TRAJ_DIR, read_table, read_video


@dataclasses.dataclass
class CheckReport:
    trajectories: int
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems


def _slug(name: str) -> str:
    return name.replace(" ", "_")


def _load_config(out: Path) -> dict[str, Any]:
    path = out / "dataset.json"
    if not path.is_file():
        raise FileNotFoundError(f"{out} has no dataset.json: not a dataset built by `mjx-hj dataset build`")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err})") from None


def check_trajectory(path: Path, config: dict[str, Any]) -> list[str]:
    """The problems of one trajectory directory (empty: consistent)."""
    name = path.name
    try:
        meta = json.loads((path / "metadata.json").read_text())
    except FileNotFoundError:
        return [f"{name}: metadata.json is missing"]
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        return [f"{name}: metadata.json is not valid JSON ({err})"]
    try:
        header, cols = read_table(path / "data.csv")
    except (FileNotFoundError, ValueError) as err:
        return [f"{name}: {err}"]
    problems = []
    rows = len(cols["frame"]) if "frame" in cols else 0
    if rows != meta.get("length"):
        problems.append(f"{name}: data.csv has {rows} rows, metadata length {meta.get('length')}")
    if not (path / "summary.txt").is_file():
        problems.append(f"{name}: summary.txt is missing")
    # Every recorded video, raw and diagnostic (older datasets list only their raw cameras).
    for video in meta.get("videos", meta.get("cameras", [])):
        try:
            frames = len(read_video(path / "videos" / f"{video}.mp4"))
        except (FileNotFoundError, ValueError) as err:
            problems.append(f"{name}: {err}")
            continue
        if frames != rows:
            problems.append(f"{name}: videos/{video}.mp4 has {frames} frames, data.csv {rows} rows")
    if problems:
        return problems
    obstacles = meta["obstacles"]
    tol = meta["thresholds"]["contact_tol_m"]
    topple = meta["thresholds"]["topple_deg"]
    try:
        get = lambda prefix: np.stack([cols[f"{prefix}_{_slug(o)}"] for o in obstacles], 1)
        dist, contact = get("dist"), get("contact") > 0.5
        toppled, tilt = get("toppled") > 0.5, get("tilt_deg")
        held, pushed = get("contact_held") > 0.5, get("contact_pushed") > 0.5
        failure = cols["failure"] > 0.5
    except KeyError as err:
        return [f"{name}: data.csv lacks column {err}"]
    # The CSV keeps 6 significant digits: only distances clearly on one side are judged.
    # labels.py fails closed: a non-finite distance must be labelled contact.
    wrong = (contact & (dist > tol + 1e-5)) | (~contact & ~(dist >= tol - 1e-5))
    if np.any(wrong):
        bad = int(np.argmax(np.any(wrong, 1)))
        problems.append(f"{name}: frame {bad}: contact labels disagree with distances (tolerance {tol} m)")
    if np.any(toppled != ~(tilt <= topple)):  # labels.py: a non-finite tilt is toppled
        problems.append(f"{name}: toppled labels disagree with tilt > {topple} deg")
    designated = np.asarray([o in meta["constraint_objects"] for o in obstacles])
    expected = lab.failure_from_columns(designated, contact, held, pushed, toppled)
    if np.any(expected != failure):
        bad = int(np.argmax(expected != failure))
        problems.append(f"{name}: frame {bad}: failure label disagrees with contacts/topples of {meta['constraint_objects']}")
    if bool(failure.any()) != meta["violation"]:
        problems.append(f"{name}: metadata violation={meta['violation']} but {int(failure.sum())} failure rows")
    return problems


def check(out: str | Path) -> CheckReport:
    """Every problem of the dataset in ``out``: counts, files, rows vs frames, label consistency."""
    out = Path(out)
    config = _load_config(out)
    traj = out / TRAJ_DIR
    dirs = sorted(p for p in traj.iterdir() if p.is_dir() and not p.name.startswith(".")) if traj.is_dir() else []
    problems = []
    if len(dirs) != config["trajectories"]:
        problems.append(f"{len(dirs)} trajectories on disk, dataset.json asks for {config['trajectories']} "
                        "(rerun `mjx-hj dataset build` with the same settings to finish)")
    for p in dirs:
        problems += check_trajectory(p, config)
    index = out / "index.csv"
    if not index.is_file():
        problems.append("index.csv is missing")
    else:
        lines = index.read_text().splitlines()
        if len(lines) - 1 != len(dirs):
            problems.append(f"index.csv has {len(lines) - 1} rows, {len(dirs)} trajectories on disk")
    return CheckReport(len(dirs), problems)


def card(out: str | Path) -> str:
    """The statistics table of the dataset in ``out`` (the paper's card: rates, lengths, obstacles)."""
    out = Path(out)
    config = _load_config(out)
    traj = out / TRAJ_DIR
    metas = []
    for p in sorted(traj.iterdir()) if traj.is_dir() else []:
        if p.is_dir() and not p.name.startswith("."):
            try:
                metas.append(json.loads((p / "metadata.json").read_text()))
            except (FileNotFoundError, json.JSONDecodeError) as err:
                raise ValueError(f"{p / 'metadata.json'} cannot be read ({err}); run `mjx-hj dataset check`") from None
    if not metas:
        raise ValueError(f"{out} holds no finished trajectories")
    n = len(metas)
    lengths = np.asarray([m["length"] for m in metas])
    viol = sum(m["violation"] for m in metas)
    succ = sum(m["success"] for m in metas)
    pct = lambda k: f"{k} ({100 * k / n:.1f}%)"
    lines = [
        f"dataset {out} ({n} of {config['trajectories']} trajectories; seed {config['seed']}, "
        f"max {config['max_steps']} steps, dynamic obstacles: {config['dynamic_obstacles']}, "
        f"nominal: {'policy ' + config['policy'] if config.get('policy') else 'scripted'})",
        "",
        "| quantity | value |", "|---|---|",
        f"| trajectories | {n} |",
        f"| transitions (actions) | {int(np.sum(lengths - 1))} |",
        f"| with a violation | {pct(viol)} |",
        f"| successful | {pct(succ)} |",
        f"| reached the step limit | {pct(sum(m['steps'] >= config['max_steps'] for m in metas))} |",
        f"| physics blow-ups | {pct(sum(m['blown_up'] for m in metas))} |",
        f"| length (frames) min / median / mean / max | {lengths.min()} / {int(np.median(lengths))} / "
        f"{lengths.mean():.1f} / {lengths.max()} |",
        "", "| obstacle | designated | violated (of designated) |", "|---|---|---|",
    ]
    for o in metas[0]["obstacles"]:
        des = [m for m in metas if o in m["constraint_objects"]]
        lines.append(f"| {o} | {len(des)} | {sum(m['violation'] for m in des)} |")
    lines += ["", "| layout family | trajectories | violations | successes |", "|---|---|---|---|"]
    for fam in sorted({m["layout_family"] for m in metas}):
        ms = [m for m in metas if m["layout_family"] == fam]
        lines.append(f"| {fam} | {len(ms)} | {sum(m['violation'] for m in ms)} | {sum(m['success'] for m in ms)} |")
    edges = np.linspace(0, config["max_steps"] + 1, 6).astype(int)
    hist, _ = np.histogram(lengths, bins=edges)
    lines += ["", "| length (frames) | trajectories |", "|---|---|"]
    lines += [f"| {edges[i]}-{edges[i + 1] - 1} | {hist[i]} |" for i in range(len(hist))]
    return "\n".join(lines)
