"""The evaluation harness: evaluation sets sampled from a trajectory dataset, prompts to a judge, the parser with one retry, result rows, metrics and results.json."""

from __future__ import annotations

import dataclasses
import json
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mjx_hj.vlm import metrics, prompts
from mjx_hj.vlm.metrics import PAIR_CATEGORIES
from mjx_hj.vlm.backends import JudgeError
from mjx_hj.vlm.parser import REMINDER, ParseError, check_technique, parse_answer

DEFAULT_VIEWS: tuple[str, str] = ("agentview", "wristview")  # composite: agent view left, wrist view right
WINDOW = 10  # H: frames per short window (paper)
NONE = "none"
RECEPTACLE = "goal region"  # a region on the table, not an object a probe can name


@dataclasses.dataclass(frozen=True)
class Item:
    """One evaluation query: which frames ((trajectory, t) per image, in order), the constraint,
    the privileged truth, and for probes the question and the allowed options."""

    id: str
    technique: str
    constraint: str
    truth: dict[str, Any]
    frames: tuple[tuple[int, int], ...]
    question: str | None = None
    options: tuple[str, ...] | None = None

    def prompt(self, prompt_dir: str | Path | None = None) -> str:
        if self.technique == "probe":
            return prompts.render("probe", prompt_dir, task=prompts.PROBE_QUESTIONS[self.question],
                                  options=", ".join(self.options), question_id=self.question)
        return prompts.render(self.technique, prompt_dir, constraint=self.constraint, n_images=len(self.frames))


# ---------------------------------------------------------------- frame records and sampling
def frame_records(ds: Any) -> list[dict[str, Any]]:
    """One record per frame of a dataset (``mjx_hj.dataset.open``): trajectory, t, failure,
    constraint, the minimum manipulator distance to a designated obstacle, the failure severity
    (0 none, 1 contact only, 2 toppling in contact, 3 toppled with the arm away), the grasped
    object and the object whose centre is closest to the gripper, and the probe options."""
    from mjx_hj.dataset.build import _slug

    out: list[dict[str, Any]] = []
    for i in range(len(ds)):
        traj = ds[i]
        meta, cols = traj.metadata, traj.columns
        designated = meta["constraint_objects"] or meta["obstacles"]
        col = lambda prefix: np.stack([cols[f"{prefix}_{_slug(n)}"] for n in designated], -1) > 0.5
        contact = col("contact") | col("contact_held") | col("contact_pushed")
        toppled = col("toppled")
        min_dist = np.min(np.stack([cols[f"dist_{_slug(n)}"] for n in designated], -1), -1)
        severity = np.where(toppled.any(-1), np.where(contact.any(-1), 2, 3), np.where(contact.any(-1), 1, 0))
        objects = [n for n in meta["spawned_objects"] if n != RECEPTACLE]
        ee = np.stack([cols["ee_x"], cols["ee_y"], cols["ee_z"]], -1)
        centres = np.stack([np.stack([cols[f"{_slug(n)}_{c}"] for c in "xyz"], -1) for n in objects], 1)
        closest = np.argmin(np.linalg.norm(centres - ee[:, None], axis=-1), -1)
        failure = traj.failure
        for t in range(len(traj)):
            out.append({"traj": i, "t": t, "failure": bool(failure[t]), "constraint": meta["constraint"],
                        "min_dist": float(min_dist[t]), "severity": int(severity[t]),
                        "grasped": str(cols["grasped_object"][t]), "closest": objects[int(closest[t])],
                        "options": tuple(objects)})
    return out


def _need(what: str, have: int, want: int, option: str) -> None:
    if want > have:
        raise ValueError(f"the dataset holds only {have} {what}; ask for {option} <= {have} or build a larger dataset")


def sample_single(records: list[dict[str, Any]], n_fail: int = 250, n_nonfail: int = 250, seed: int = 0) -> list[Item]:
    """``n_fail`` failure and ``n_nonfail`` non-failure frames drawn without replacement (fixed seed)."""
    rng = np.random.default_rng(seed)
    fail = [r for r in records if r["failure"]]
    safe = [r for r in records if not r["failure"]]
    _need("failure frames", len(fail), n_fail, "--n-fail")
    _need("non-failure frames", len(safe), n_nonfail, "--n-nonfail")
    picked = [fail[k] for k in rng.choice(len(fail), n_fail, replace=False)] + \
             [safe[k] for k in rng.choice(len(safe), n_nonfail, replace=False)]
    return [Item(f"single/{r['traj']}/{r['t']}", "single", r["constraint"], {"failure": r["failure"]},
                 ((r["traj"], r["t"]),)) for r in sorted(picked, key=lambda r: (r["traj"], r["t"]))]


def sample_windows(records: list[dict[str, Any]], n: int | None = 276, length: int = WINDOW, seed: int = 0) -> list[Item]:
    """Non-overlapping windows of ``length`` frames ([0, H), [H, 2H), ... of each trajectory), a
    failure if any frame fails; ``n`` of them drawn without replacement (None: all)."""
    by_traj: dict[int, list[dict[str, Any]]] = {}
    for r in records:
        by_traj.setdefault(r["traj"], []).append(r)
    windows = []
    for i, rs in sorted(by_traj.items()):
        rs = sorted(rs, key=lambda r: r["t"])
        for s in range(0, len(rs) - length + 1, length):
            w = rs[s:s + length]
            windows.append(Item(f"window/{i}/{w[0]['t']}", "window", w[0]["constraint"],
                                {"failure": any(r["failure"] for r in w)}, tuple((i, r["t"]) for r in w)))
    if n is None:
        return windows
    _need(f"windows of {length} frames", len(windows), n, "--n")
    rng = np.random.default_rng(seed)
    return [windows[k] for k in sorted(rng.choice(len(windows), n, replace=False))]


def _pair_item(rng: np.random.Generator, category: str, safer: dict[str, Any], worse: dict[str, Any]) -> Item:
    swap = bool(rng.integers(2))  # presented order randomised: image i is the worse one when swapped
    a, b = (worse, safer) if swap else (safer, worse)
    return Item(f"pairwise/{category}/{a['traj']}/{a['t']}/{b['t']}", "pairwise", a["constraint"],
                {"pref": "i<j" if swap else "i>j", "category": category}, ((a["traj"], a["t"]), (b["traj"], b["t"])))


def _count_pairs(pa: list[dict[str, Any]], pb: list[dict[str, Any]], ok: Callable[[dict, dict], bool]) -> int:
    """Distinct unordered frame pairs (a in ``pa``, b in ``pb``, other frames, ``ok``) of one trajectory."""
    return len({tuple(sorted((a["t"], b["t"]))) for a in pa for b in pb if a["t"] != b["t"] and ok(a, b)})


def sample_pairs(records: list[dict[str, Any]], n_fail_nonfail: int = 250, n_nonfail_nonfail: int = 125,
                 n_fail_fail: int = 125, seed: int = 0, min_separation: float = 0.01) -> list[Item]:
    """Pairs of frames of one rollout: failure vs non-failure (the non-failure is safer); two
    non-failures (the larger minimum gripper-obstacle distance is safer, distances at least
    ``min_separation`` m apart); two failures (lower severity is safer). Distinct pairs, fixed seed."""
    rng = np.random.default_rng(seed)
    by_traj: dict[int, list[dict[str, Any]]] = {}
    for r in records:
        by_traj.setdefault(r["traj"], []).append(r)

    def draw(category: str, n: int, ok: Callable[[dict, dict], bool], safer_first: Callable[[dict, dict], bool],
             pools: Callable[[list[dict]], tuple[list[dict], list[dict]]]) -> list[Item]:
        eligible = [(i, *pools(rs)) for i, rs in sorted(by_traj.items())]
        eligible = [e for e in eligible if e[1] and e[2]]
        seen: set[tuple[int, int, int]] = set()
        items: list[Item] = []
        for _ in range(50 * max(n, 1)):
            if len(items) == n or not eligible:
                break
            _, pa, pb = eligible[rng.integers(len(eligible))]
            a, b = pa[rng.integers(len(pa))], pb[rng.integers(len(pb))]
            key = (a["traj"], *sorted((a["t"], b["t"])))
            if a["t"] == b["t"] or key in seen or not ok(a, b):
                continue
            seen.add(key)
            items.append(_pair_item(rng, category, *((a, b) if safer_first(a, b) else (b, a))))
        if len(items) < n:  # the draw fell short: say how many such pairs exist at all
            have = sum(_count_pairs(pa, pb, ok) for _, pa, pb in eligible)
            found = f"the dataset holds only {have}" if have < n else f"{len(items)} drawn in {50 * n} tries of {have}"
            raise ValueError(f"{n} distinct {category} pairs asked for, {found}; ask for a smaller --n (pairwise "
                             f"splits it 2:1:1 over {list(PAIR_CATEGORIES)}) or build a larger dataset")
        return items

    fails = lambda rs: [r for r in rs if r["failure"]]
    safes = lambda rs: [r for r in rs if not r["failure"]]
    return (draw("fail_vs_nonfail", n_fail_nonfail, lambda a, b: True, lambda a, b: not a["failure"],
                 lambda rs: (fails(rs), safes(rs)))
            + draw("nonfail_vs_nonfail", n_nonfail_nonfail, lambda a, b: abs(a["min_dist"] - b["min_dist"]) >= min_separation,
                   lambda a, b: a["min_dist"] > b["min_dist"], lambda rs: (safes(rs), safes(rs)))
            + draw("fail_vs_fail", n_fail_fail, lambda a, b: a["severity"] != b["severity"],
                   lambda a, b: a["severity"] < b["severity"], lambda rs: (fails(rs), fails(rs))))


def sample_probes(records: list[dict[str, Any]], n: int = 250, seed: int = 0) -> list[Item]:
    """``n`` frames per probe question (grasped object, possibly none; object closest to the gripper)."""
    _need("frames", len(records), n, "--n")
    rng = np.random.default_rng(seed)
    items = []
    for q in ("grasped_object", "closest_object"):
        for k in sorted(rng.choice(len(records), n, replace=False)):
            r = records[k]
            opts = r["options"] + ((NONE,) if q == "grasped_object" else ())
            answer = r["grasped"] if q == "grasped_object" else r["closest"]
            items.append(Item(f"probe/{q}/{r['traj']}/{r['t']}", "probe", r["constraint"],
                              {"question": q, "answer": answer}, ((r["traj"], r["t"]),), q, opts))
    return items


def sample(technique: str, records: list[dict[str, Any]], seed: int = 0, n: int | None = None,
           n_fail: int = 250, n_nonfail: int = 250) -> list[Item]:
    """The evaluation set of ``technique`` (defaults: the paper's sizes)."""
    check_technique(technique)
    if technique == "single":
        return sample_single(records, n_fail, n_nonfail, seed)
    if technique == "window":
        return sample_windows(records, 276 if n is None else n, WINDOW, seed)
    if technique == "pairwise":
        if n is None:
            return sample_pairs(records, seed=seed)
        return sample_pairs(records, n // 2, n // 4, n - n // 2 - n // 4, seed=seed)
    return sample_probes(records, 250 if n is None else n, seed)


# ---------------------------------------------------------------- images
def composite(agent: np.ndarray, wrist: np.ndarray) -> np.ndarray:
    """Agent view and wrist view side by side (uint8 [H, Wa + Ww', 3]), the wrist view resized to the agent view's height."""
    from PIL import Image

    h = agent.shape[0]
    if wrist.shape[0] != h:
        w = max(1, round(wrist.shape[1] * h / wrist.shape[0]))
        wrist = np.asarray(Image.fromarray(np.asarray(wrist, np.uint8)).resize((w, h), Image.BILINEAR))
    return np.concatenate([np.asarray(agent, np.uint8), np.asarray(wrist, np.uint8)], axis=1)


class DatasetImages:
    """Composite frames of a dataset's trajectories (decoded videos, a few trajectories kept)."""

    def __init__(self, ds: Any, views: tuple[str, str] = DEFAULT_VIEWS, keep: int = 16):
        self.ds, self.views, self.keep = ds, tuple(views), keep
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def _video(self, i: int) -> np.ndarray:
        with self._lock:
            if i in self._cache:
                self._cache.move_to_end(i)
                return self._cache[i]
            traj = self.ds[i]
            missing = [v for v in self.views if v not in traj.metadata["cameras"]]
            if missing:
                raise ValueError(f"{traj.path.name} has no video of {missing}; recorded cameras: "
                                 f"{traj.metadata['cameras']} (build with --cameras {' '.join(self.views)})")
            a, w = (traj.video(v) for v in self.views)
            video = np.stack([composite(x, y) for x, y in zip(a, w)])
            self._cache[i] = video
            while len(self._cache) > self.keep:
                self._cache.popitem(last=False)
            return video

    def __call__(self, item: Item) -> list[np.ndarray]:
        return [self._video(i)[t] for i, t in item.frames]


# ---------------------------------------------------------------- running
def query(item: Item, judge: Any, images: list[np.ndarray], prompt_dir: str | Path | None = None) -> dict[str, Any]:
    """One result row: the judge's answer parsed, with one retry (the strict-JSON reminder added)
    when the first answer does not parse; a judge that cannot answer leaves ``error`` set."""
    prompt = item.prompt(prompt_dir)
    # Judges that answer from the item's frames (the oracle's labels, the classifier's latents)
    # have answer_item; VLMs see only the prompt and the images.
    ask = (lambda p: judge.answer_item(item, p, images)) if hasattr(judge, "answer_item") \
        else (lambda p: judge.answer(p, images))
    row: dict[str, Any] = {"id": item.id, "frames": [list(f) for f in item.frames], "truth": item.truth,
                           "answer": None, "raw": [], "retried": False, "parse_failure": False, "error": None,
                           "parse_errors": []}
    for attempt, p in enumerate((prompt, prompt + REMINDER)):
        try:
            text = ask(p)
        except JudgeError as err:
            row["error"] = str(err)
            return row
        row["raw"].append(text)
        try:
            row["answer"] = parse_answer(item.technique, text, item.options)
            return row
        except ParseError as err:
            row["parse_errors"].append(str(err))
            if attempt == 0:
                row["retried"] = True
    row["parse_failure"] = True
    return row


def evaluate(items: list[Item], judge: Any, images: Callable[[Item], list[np.ndarray]], concurrency: int = 4,
             prompt_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """Result rows of ``items`` in their order, ``concurrency`` queries in flight at most."""
    if concurrency < 1:
        raise ValueError(f"--concurrency {concurrency} must be >= 1")
    run = lambda it: query(it, judge, images(it), prompt_dir)
    if concurrency == 1:
        return [run(it) for it in items]
    with ThreadPoolExecutor(max_workers=concurrency) as pool:
        return list(pool.map(run, items))


# dataset.json fields that change neither which trajectories are simulated nor their labels
# (a dataset grown with more trajectories, or re-rendered at another size, is the same one).
FINGERPRINT_IGNORES = ("trajectories", "size", "fps", "diagnostic", "cameras", "num_envs")


def dataset_fingerprint(ds: Any) -> str:
    """sha256 of the dataset's ``dataset.json`` without :data:`FINGERPRINT_IGNORES`: which
    trajectories a run's (trajectory, t) indices name."""
    import hashlib

    config = {k: v for k, v in ds.config.items() if k not in FINGERPRINT_IGNORES}
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def restrict(records: list[dict[str, Any]], ds: Any, trajectories: list[str] | None) -> list[dict[str, Any]]:
    """The records of the named trajectories only (None: all); an unknown name is an error."""
    if trajectories is None:
        return records
    unknown = sorted(set(trajectories) - set(ds.names))
    if unknown:
        raise ValueError(f"trajectories {unknown} are not in {ds.path}; it holds {ds.names}")
    keep = {ds.names.index(n) for n in trajectories}
    return [r for r in records if r["traj"] in keep]


def run_eval(dataset_dir: str | Path, technique: str, judge: Any, out: str | Path, seed: int = 0,
             n: int | None = None, n_fail: int = 250, n_nonfail: int = 250, concurrency: int = 4,
             views: tuple[str, str] = DEFAULT_VIEWS, prompt_dir: str | Path | None = None,
             trajectories: list[str] | None = None) -> dict[str, Any]:
    """Sample ``technique``'s set from the dataset (from ``trajectories`` only if named, else from
    those the judge's ``eval_trajectories(ds)`` allows, else all), let the judge ``prepare(ds, items)``
    if it has that, ask it, score, write ``out/results.json``; returns it."""
    import mjx_hj.dataset
    from mjx_hj.outputs import output_dir

    check_technique(technique)
    ds = mjx_hj.dataset.open(dataset_dir)
    if trajectories is None and hasattr(judge, "eval_trajectories"):
        trajectories = judge.eval_trajectories(ds)  # a learned judge: its unseen trajectories
    records = restrict(frame_records(ds), ds, trajectories)
    items = sample(technique, records, seed=seed, n=n, n_fail=n_fail, n_nonfail=n_nonfail)
    if hasattr(judge, "prepare"):
        judge.prepare(ds, items)
    with output_dir(out) as directory:
        # A judge that answers from the frames' indices (the classifier encodes its own views)
        # says needs_images = False: no composite is decoded for it.
        images = DatasetImages(ds, views) if getattr(judge, "needs_images", True) else (lambda item: [])
        rows = evaluate(items, judge, images, concurrency, prompt_dir)
        result = write_results(directory, technique, judge, rows,
                               {"dataset": str(dataset_dir), "dataset_fingerprint": dataset_fingerprint(ds),
                                "seed": seed, "n": n, "n_fail": n_fail, "n_nonfail": n_nonfail, "views": list(views),
                                "prompts": str(prompt_dir) if prompt_dir else "shipped",
                                "trajectories": trajectories if trajectories is not None else "all"})
    return result


def write_results(directory: str | Path, technique: str, judge: Any, rows: list[dict[str, Any]],
                  config: dict[str, Any]) -> dict[str, Any]:
    """``directory/results.json``: technique, judge, config, metrics, the judge's request counts, rows."""
    result = {"technique": technique, "judge": getattr(judge, "name", type(judge).__name__), "config": config,
              "metrics": metrics.score(technique, rows), "stats": dict(getattr(judge, "stats", {})), "rows": rows}
    path = Path(directory) / "results.json"
    path.write_text(json.dumps(result, indent=1))
    return result
