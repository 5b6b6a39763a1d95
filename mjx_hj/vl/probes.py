"""Linear probes and retrieval from the default encoder's frozen latents (the model card's numbers).

Held-out scenes (a seed the pretraining did not use) with ONE catalogue object each, so each
label is a property of the scene: object identity (the catalogue name, 130-way, and the object
type, 10-way), colour, geometric shape, and the gripper's (TCP) distance to the object. The
feature is the mean of the frozen image tokens of both filter views (what mean pooling hands a
filter, less the text and state tokens, which are the same for every scene here). Probes are
ridge regressions (closed form; one-vs-rest least squares for classes) on standardised
features, the ridge strength picked on a validation split of the training part; 70 % of scenes
train, 30 % test. Chance: the test set's most frequent class (R^2: 0).

Retrieval: each test scene among ``candidates - 1`` others whose object differs; the query "the
<object>" (or "something <colour>") embedded by the text tower must rank its scene first by
cosine similarity in the joint space (chance 1 / candidates). The harder "a <type>" query
ranks its scene among distractors of the SAME colour and another type (shape alone decides).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mjx_hj import validation
from mjx_hj.vl import catalogue

RIDGES = (0.01, 0.1, 1.0, 10.0, 100.0)
TRAIN_FRACTION = 0.7


def _ridge(x: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    x1 = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    reg = lam * np.eye(x1.shape[1])
    reg[-1, -1] = 0.0
    return np.linalg.solve(x1.T @ x1 + reg, x1.T @ y)


def _predict(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones((len(x), 1))], axis=1) @ w


def _r2(y: np.ndarray, pred: np.ndarray) -> float:
    return float(1.0 - np.sum((y - pred) ** 2) / np.sum((y - y.mean()) ** 2))


def linear_probe(train_x, train_y, test_x, test_y, *, classes: int | None) -> dict[str, float]:
    """Test accuracy (classes) or R^2 (``classes=None``) of a ridge probe; the ridge strength is
    picked on the last 20 % of the training part, then refit on all of it."""
    mean, std = train_x.mean(0), train_x.std(0) + 1e-6
    train_x, test_x = (train_x - mean) / std, (test_x - mean) / std
    target = np.eye(classes)[train_y] if classes else train_y[:, None]
    cut = int(0.8 * len(train_x))

    def score(w, x, y):
        pred = _predict(x, w)
        return float(np.mean(pred.argmax(1) == y)) if classes else _r2(y, pred[:, 0])

    best = max(RIDGES, key=lambda lam: score(_ridge(train_x[:cut], target[:cut], lam), train_x[cut:], train_y[cut:]))
    w = _ridge(train_x, target, best)
    result = {"test": score(w, test_x, test_y), "ridge": best}
    if classes:
        result["chance"] = float(np.bincount(test_y, minlength=classes).max() / len(test_y))
    else:
        result["chance"] = 0.0
    return result


def retrieval(encoder: Any, embeddings: np.ndarray, labels: np.ndarray, queries: list[str], *,
              candidates: int, seed: int, same: np.ndarray | None = None) -> dict[str, float]:
    """Top-1 text-to-scene retrieval: scene i among ``candidates - 1`` scenes with other labels
    (and, with ``same``, the same value of ``same``: e.g. distractors of the same colour, so
    only the object type can tell them apart). Scenes without enough distractors are skipped."""
    text = encoder.text_embedding(queries)  # [N, D], query i names scene i's label
    rng = np.random.default_rng(seed)
    hits = []
    for i in range(len(labels)):
        eligible = labels != labels[i]
        if same is not None:
            eligible &= same == same[i]
        others = np.flatnonzero(eligible)
        if len(others) < candidates - 1:
            continue
        pool = np.concatenate([[i], rng.choice(others, candidates - 1, replace=False)])
        hits.append(int(np.argmax(embeddings[pool] @ text[i]) == 0))
    return {"top1": float(np.mean(hits)), "chance": 1.0 / candidates, "candidates": candidates, "queries": len(hits)}


def measure(encoder: Any, *, count: int = 600, seed: int = 1, candidates: int = 4, log=print) -> dict[str, Any]:
    """Probe accuracies and retrieval on ``count`` held-out one-object scenes (see the module
    docstring)."""
    validation.integer("count", count, 20, 1_000_000)
    validation.integer("candidates", candidates, 2, 100)
    scenes = catalogue.make_scenes(count, seed, size=encoder.config["image_size"], min_objects=1, max_objects=1)
    obj = scenes.objects[:, 0]
    labels = {
        "object_name": (obj, len(catalogue.CATALOGUE)),
        "object_type": (np.array([catalogue.TYPE_NAMES.index(catalogue.CATALOGUE[i].type_name) for i in obj]),
                        len(catalogue.TYPE_NAMES)),
        "colour": (np.array([catalogue.COLOR_NAMES.index(catalogue.CATALOGUE[i].color) for i in obj]),
                   len(catalogue.COLOR_NAMES)),
        "shape": (np.array([catalogue.SHAPES.index(catalogue.CATALOGUE[i].shape) for i in obj]),
                  len(catalogue.SHAPES)),
    }
    features = np.concatenate([encoder.image_tokens(scenes.views[i:i + 64]).mean(axis=1)
                               for i in range(0, count, 64)])
    cut = int(TRAIN_FRACTION * count)
    result: dict[str, Any] = {"scenes": count, "seed": seed, "train": cut, "test": count - cut,
                              "feature": "mean of the frozen image tokens of both views (128-d)"}
    for name, (y, classes) in labels.items():
        result[name] = linear_probe(features[:cut], y[:cut], features[cut:], y[cut:], classes=classes)
    distance = scenes.distances[:, 0]
    result["gripper_object_distance"] = linear_probe(features[:cut], distance[:cut], features[cut:],
                                                     distance[cut:], classes=None)
    result["gripper_object_distance"]["metric"] = "R^2"
    test = slice(cut, count)
    embeddings = np.concatenate([encoder.image_embedding(scenes.views[i:i + 64]) for i in range(0, count, 64)])
    result["retrieve_object"] = retrieval(
        encoder, embeddings[test], obj[test], [catalogue.caption(i) for i in obj[test]],
        candidates=candidates, seed=seed)
    colour = labels["colour"][0]
    result["retrieve_colour"] = retrieval(
        encoder, embeddings[test], colour[test], [f"something {catalogue.COLOR_NAMES[c]}" for c in colour[test]],
        candidates=candidates, seed=seed)
    types = labels["object_type"][0]
    result["retrieve_type_same_colour"] = retrieval(
        encoder, embeddings[test], types[test], [f"a {catalogue.TYPE_NAMES[t]}" for t in types[test]],
        candidates=candidates, seed=seed, same=colour[test])
    log("probes: " + ", ".join(
        f"{k} {v['test']:.2f} (chance {v['chance']:.2f})" for k, v in result.items()
        if isinstance(v, dict) and "test" in v)
        + f"; retrieval object {result['retrieve_object']['top1']:.2f}, colour {result['retrieve_colour']['top1']:.2f}, "
        f"type among same colour {result['retrieve_type_same_colour']['top1']:.2f}"
        f" (chance {1 / candidates:.2f})")
    return result


def latency_ms(encoder: Any, *, sizes: tuple[int, ...] = (64, 224), steps: int = 30) -> dict[str, Any]:
    """Median ``encode`` latency (ms) at batch 1 with the filters' 2 views and one constraint:
    per input image size, with the text cached (one constraint per episode: the usual case)
    and with MiniLM run every call (a new text each time)."""
    from mjx_hj.hardware import describe, time_calls_ms

    validation.integer("steps", steps, 1, 100_000)
    result: dict[str, Any] = {"batch": 1, "views": 2, "hardware": describe()}
    text = ["do not touch the purple cube"]
    state = np.zeros((1, 9), np.float32)

    def fresh(views):
        encoder.text_tower.clear_cache()
        return encoder.encode(views, text, state).tokens

    for size in sizes:
        views = np.random.default_rng(0).integers(0, 256, (1, 2, size, size, 3), dtype=np.uint8)
        cached = time_calls_ms(lambda v: encoder.encode(v, text, state).tokens, (views,), steps, warmup=3)
        uncached = time_calls_ms(fresh, (views,), steps, warmup=3)
        result[f"{size}px"] = {"text_cached_ms": round(float(np.median(cached)), 2),
                               "text_uncached_ms": round(float(np.median(uncached)), 2)}
    return result


ISSUE_OBJECTS = ("moka pot", "purple cube", "yellow book", "white box", "milk box", "wine bottle", "black book",
                 "yellow cylinder")


def named_object_retrieval(encoder: Any, names: tuple[str, ...] = ISSUE_OBJECTS, *, trials: int = 8,
                           candidates: int = 4, seed: int = 3) -> dict[str, float]:
    """Per name, top-1 rate over ``trials``: the query "the <name>" must rank the one scene that
    holds <name> and a random distractor above ``candidates - 1`` scenes of two random objects
    without it (chance 1 / candidates). Names must be catalogue objects."""
    for name in names:
        if name not in catalogue.OBJECT_NAMES:
            raise ValueError(f"unknown catalogue object {name!r}; accepted: {', '.join(catalogue.OBJECT_NAMES)}")
    renderer = catalogue.SceneRenderer(encoder.config["image_size"])
    rng = np.random.default_rng(seed)
    result = {}
    try:
        for name in names:
            target = catalogue.OBJECT_NAMES.index(name)
            query = encoder.text_embedding([f"the {name}"])[0]
            hits = 0
            for _ in range(trials):
                views = [renderer.scene(rng, 2, (target,))[0]]
                while len(views) < candidates:
                    view, objects, *_ = renderer.scene(rng, 2)
                    if target not in objects:
                        views.append(view)
                hits += int(np.argmax(encoder.image_embedding(np.stack(views)) @ query) == 0)
            result[name] = hits / trials
    finally:
        renderer.close()
    result["chance"] = 1.0 / candidates
    return result
