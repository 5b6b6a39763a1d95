"""A learned failure function on the default encoder's frozen latents (issue 15, item 6b): training, saving, loading, and the judge that answers in the VLM harness.

What it sees is what a VLM judge sees: the agent and wrist views of a frame (the dataset's raw
videos) and the constraint text, encoded by the frozen encoder (``make_encoder("default")``) and
mean-pooled with :func:`mjx_hj.vl.pooling.filter_input`. It gets no robot state (the encoder's
state token is empty: zeros), no distances, no labels. A 1-hidden-layer MLP on the standardised
pooled latent predicts the per-frame ``failure`` label, with a class-balanced logistic loss
(failure frames are the minority). Training labels are the dataset's own, or (``--labels-from
RUN``) the answers of a ``vlm-eval`` single-state run, an unparsed or missing answer counting as
``failure`` (fail closed: a judge that cannot say "safe" must not teach "safe").

The split is by trajectory (fixed seed): the classifier trains on some trajectories and the
judge refuses items of those trajectories unless told (``allow_trained``), so its scores are on
unseen trajectories. A trajectory is identified by its directory name and the dataset's
fingerprint (its ``dataset.json`` without the fields that do not change what is simulated).

Saved as a directory: ``weights.npz`` (standardisation and MLP weights) and ``classifier.json``
(format, encoder id and weights hash, pooling, views, the labels' source, the split, the
weights' sha256, training record). Loading with another encoder, a changed ``weights.npz`` or a
missing file is a clear error.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from mjx_hj.errors import UserError
from mjx_hj.outputs import file_sha256
from mjx_hj.vlm.harness import dataset_fingerprint

FORMAT = "mjx-hj-failure-classifier-v1"
SPEC_FILE, WEIGHTS_FILE = "classifier.json", "weights.npz"
WEIGHT_KEYS = ("mean", "std", "w1", "b1", "w2", "b2")
TECHNIQUES = ("single", "pairwise", "window")  # probes ask which object: not a failure function's question
THRESHOLD = 0.5
POOLING = "mean"
ENCODE_BATCH = 256


# ---------------------------------------------------------------- data
def split_trajectories(names: Sequence[str], heldout: float, seed: int) -> tuple[list[str], list[str]]:
    """(train, held-out) trajectory names: ``round(heldout * N)`` held out (at least one of each
    when ``0 < heldout < 1``), drawn with ``seed``; ``heldout`` 0 trains on all."""
    names = sorted(names)
    if not 0.0 <= heldout < 1.0:
        raise ValueError(f"--heldout {heldout} must be in [0, 1) (the fraction of trajectories held out)")
    k = int(round(heldout * len(names)))
    if heldout > 0:
        k = min(max(k, 1), len(names) - 1)
    if heldout > 0 and len(names) < 2:
        raise ValueError(f"the dataset holds {len(names)} trajectory: nothing to hold out (use --heldout 0)")
    order = np.random.default_rng(seed).permutation(len(names))
    held = sorted(names[j] for j in order[:k])
    return [n for n in names if n not in held], held


def encode_frames(encoder: Any, ds: Any, frames: Sequence[tuple[int, int]],
                  views: Sequence[str]) -> np.ndarray:
    """Pooled latents float32 [N, D] of dataset frames ``(trajectory index, t)``: the raw videos
    of ``views`` and the trajectory's constraint through the frozen ``encoder``, mean-pooled by
    :func:`mjx_hj.vl.pooling.filter_input` (the encoder resizes views to its input size)."""
    from mjx_hj.vl.pooling import filter_input

    out = np.zeros((len(frames), encoder.token_dim), np.float32)
    by_traj: dict[int, list[int]] = {}
    for k, (i, _) in enumerate(frames):
        by_traj.setdefault(int(i), []).append(k)
    for i, ks in sorted(by_traj.items()):
        traj = ds[i]
        missing = [v for v in views if v not in traj.metadata["cameras"]]
        if missing:
            raise ValueError(f"{traj.path.name} has no video of {missing}; recorded cameras: "
                             f"{traj.metadata['cameras']} (build with --cameras {' '.join(views)})")
        video = np.stack([traj.video(v) for v in views], 1)  # [T, V, H, W, 3]
        ts = np.asarray([frames[k][1] for k in ks])
        if ts.min() < 0 or ts.max() >= len(video):
            raise IndexError(f"frame {int(ts.max())} is outside [0, {len(video)}) of {traj.path.name}")
        for s in range(0, len(ks), ENCODE_BATCH):
            sel = ts[s:s + ENCODE_BATCH]
            lat = encoder.encode(video[sel], [traj.metadata["constraint"]] * len(sel),
                                 np.zeros((len(sel), 0), np.float32))  # no robot state: a VLM's view
            out[np.asarray(ks[s:s + ENCODE_BATCH])] = filter_input(lat.tokens, lat.mask, POOLING)
    return out


def labels_from_run(run: str | Path, ds: Any) -> tuple[list[tuple[int, int]], np.ndarray, np.ndarray, str | None]:
    """Frames, failure labels, which answers were unparsed, and the judge of a ``vlm-eval`` single-state run
    (``RUN/results.json`` or the file itself): a row without a parsed answer (parse failure or
    request error) is labelled ``failure`` (fail closed). Its frames must exist in ``ds``."""
    path = Path(run)
    path = path / "results.json" if path.is_dir() else path
    if not path.is_file():
        raise FileNotFoundError(f"--labels-from {run}: {path} is missing (not a vlm-eval --out directory?)")
    try:
        res = json.loads(path.read_text())
        technique, rows = res["technique"], res["rows"]
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"--labels-from {path} is not a vlm-eval result ({type(err).__name__}: {err})") from None
    if technique != "single":
        raise ValueError(f"--labels-from {path} is a {technique!r} run; per-frame labels come from a 'single' run")
    made_on = (res.get("config") or {}).get("dataset_fingerprint")
    if made_on is not None and made_on != dataset_fingerprint(ds):
        raise ValueError(f"--labels-from {path} was made on another dataset ({res['config'].get('dataset')}) "
                         f"than {ds.path}: its frame indices would name other frames")
    frames, labels, unparsed = [], [], []
    lengths = {}
    for r in rows:
        try:
            (i, t), = r["frames"]
            answer = r.get("answer")
            label = answer["label"] if answer is not None else None
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"--labels-from {path}: row {r.get('id') if isinstance(r, dict) else r!r} is not a "
                             f"single-state row ({type(err).__name__}: {err})") from None
        i, t = int(i), int(t)
        if not 0 <= i < len(ds):
            raise ValueError(f"--labels-from {path}: row {r.get('id')} names trajectory {i}, the dataset holds "
                             f"{len(ds)} (was the run made on this --dataset?)")
        if i not in lengths:
            lengths[i] = len(ds[i])
        if not 0 <= t < lengths[i]:
            raise ValueError(f"--labels-from {path}: row {r.get('id')} names frame {t} of a {lengths[i]}-frame "
                             "trajectory (was the run made on this --dataset?)")
        unparsed.append(label is None)
        frames.append((i, t))
        labels.append(label != "not_failure")  # None (unparsed) -> failure
    if not frames:
        raise ValueError(f"--labels-from {path} holds no rows")
    return frames, np.asarray(labels, bool), np.asarray(unparsed, bool), res.get("judge")


# ---------------------------------------------------------------- model
def _init(key: Any, dim: int, hidden: int) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp

    k1, k2 = jax.random.split(key)
    return {"w1": jax.random.normal(k1, (dim, hidden)) / jnp.sqrt(dim), "b1": jnp.zeros(hidden),
            "w2": jax.random.normal(k2, (hidden,)) / jnp.sqrt(hidden), "b2": jnp.zeros(())}


def _logits(params: dict[str, Any], x: Any) -> Any:
    import jax.numpy as jnp

    return jnp.tanh(x @ params["w1"] + params["b1"]) @ params["w2"] + params["b2"]


def fit(x: np.ndarray, y: np.ndarray, hidden: int = 64, steps: int = 500, lr: float = 3e-3,
        weight_decay: float = 1e-3, seed: int = 0) -> dict[str, np.ndarray]:
    """MLP weights (``WEIGHT_KEYS``) fit to pooled latents ``x`` [N, D] and failure labels ``y`` [N]:
    full-batch Adam-W on the class-balanced logistic loss, standardised inputs; deterministic."""
    import jax
    import jax.numpy as jnp
    import optax

    x, y = np.asarray(x, np.float32), np.asarray(y, bool)
    if not np.all(np.isfinite(x)):
        raise ValueError("non-finite latents: an encoder input was not finite")
    n_fail = int(y.sum())
    if n_fail == 0 or n_fail == len(y):
        raise ValueError(f"the training labels hold {n_fail} failure and {len(y) - n_fail} non-failure frames; "
                         "a classifier needs both")
    if hidden < 1 or steps < 1 or lr <= 0:
        raise ValueError(f"hidden {hidden} and steps {steps} must be >= 1, lr {lr} > 0")
    mean, std = x.mean(0), x.std(0) + 1e-6
    xs = jnp.asarray((x - mean) / std)
    target = jnp.asarray(y, jnp.float32)
    # Each class weighs half of the loss (balanced accuracy is what the table reports).
    w = jnp.where(target > 0.5, 0.5 / n_fail, 0.5 / (len(y) - n_fail))
    opt = optax.adamw(lr, weight_decay=weight_decay)
    params = _init(jax.random.PRNGKey(seed), x.shape[1], hidden)
    state = opt.init(params)

    def loss_fn(p):
        return jnp.sum(w * optax.sigmoid_binary_cross_entropy(_logits(p, xs), target))

    @jax.jit
    def step(carry, _):
        p, s = carry
        loss, g = jax.value_and_grad(loss_fn)(p)
        updates, s = opt.update(g, s, p)
        return (optax.apply_updates(p, updates), s), loss

    (params, _), losses = jax.lax.scan(step, (params, state), None, length=steps)
    if not np.all(np.isfinite(np.asarray(losses))):
        raise UserError("the classifier's training loss went non-finite")
    return {"mean": mean, "std": std, **{k: np.asarray(v, np.float32) for k, v in params.items()}}


def predict(weights: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """p(failure) [N] of pooled latents ``x`` [N, D] (NaN latents give p = 1: fail closed)."""
    import jax

    x = np.asarray(x, np.float32)
    z = (x - weights["mean"]) / weights["std"]
    p = np.asarray(jax.nn.sigmoid(_logits(weights, z)), np.float64)
    return np.where(np.isfinite(p), p, 1.0)


# ---------------------------------------------------------------- the saved classifier
@dataclasses.dataclass(frozen=True)
class FailureClassifier:
    """Weights + spec of a trained classifier (:func:`train` makes one, :func:`load` reads one)."""

    weights: dict[str, np.ndarray]
    spec: dict[str, Any]

    def probabilities(self, encoder: Any, ds: Any, frames: Sequence[tuple[int, int]]) -> np.ndarray:
        return self.counted_probabilities(encoder, ds, frames)[0]

    def counted_probabilities(self, encoder: Any, ds: Any,
                              frames: Sequence[tuple[int, int]]) -> tuple[np.ndarray, int]:
        """p(failure) of ``frames`` and how many of them had non-finite latents (given p = 1)."""
        x = encode_frames(encoder, ds, frames, self.spec["views"])
        return predict(self.weights, x), int(np.sum(~np.all(np.isfinite(x), axis=1)))

    def save(self, directory: str | Path) -> Path:
        from mjx_hj import outputs

        with outputs.output_dir(directory) as d:
            with outputs.atomic_path(d / WEIGHTS_FILE) as tmp, open(tmp, "wb") as f:
                np.savez(f, **self.weights)
            spec = {**self.spec, "weights_sha256": file_sha256(d / WEIGHTS_FILE)}
            outputs.write_text_atomic(d / SPEC_FILE, json.dumps(spec, indent=1))  # last: marks completeness
        return Path(directory)


def check_encoder(spec: dict[str, Any], encoder: Any, where: str) -> None:
    """Refuse an encoder other than the one ``spec`` was trained on (its latents mean other things)."""
    have = (getattr(encoder, "encoder_id", type(encoder).__name__), getattr(encoder, "weights_hash", None))
    want = (spec.get("encoder_id"), spec.get("encoder_weights_hash"))
    if have != want:
        raise UserError(f"{where} was trained on encoder {want[0]} (weights {str(want[1])[:12]}), but the encoder "
                        f"here is {have[0]} (weights {str(have[1])[:12]}): retrain it on this encoder "
                        "(mjx-hj vlm-train-classifier)")


def load(directory: str | Path, encoder: Any | None = None) -> tuple[FailureClassifier, Any]:
    """The classifier in ``directory`` and its encoder (``encoder`` if given, else the one its spec
    names): missing or corrupt files and another encoder are errors naming them."""
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"--classifier {directory}: no such directory (train one: mjx-hj vlm-train-classifier)")
    spec_path, weights_path = d / SPEC_FILE, d / WEIGHTS_FILE
    for p in (spec_path, weights_path):
        if not p.is_file():
            raise FileNotFoundError(f"--classifier {directory}: {p.name} is missing (not a classifier directory?)")
    try:
        spec = json.loads(spec_path.read_text())
        if not isinstance(spec, dict) or spec.get("format") != FORMAT:
            raise ValueError(f"format is {spec.get('format') if isinstance(spec, dict) else spec!r}, not {FORMAT!r}")
    except (ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"{spec_path} is not a failure-classifier spec ({err})") from None
    actual = file_sha256(weights_path)
    if actual != spec.get("weights_sha256"):
        raise OSError(f"{weights_path}: sha256 {actual[:12]} differs from the {spec.get('weights_sha256')!r:.14} "
                      f"recorded in {spec_path}: corrupt or replaced weights")
    try:
        with np.load(weights_path) as z:
            weights = {k: np.asarray(z[k], np.float32) for k in WEIGHT_KEYS}
    except (OSError, ValueError, KeyError) as err:
        raise OSError(f"{weights_path} cannot be read ({type(err).__name__}: {err})") from None
    if encoder is None:
        from mjx_hj.vl.encoders import make_encoder

        encoder = make_encoder(spec.get("encoder", "default"))
    check_encoder(spec, encoder, str(d))
    return FailureClassifier(weights, spec), encoder


def train(dataset_dir: str | Path, labels_from: str | Path | None = None, heldout: float = 0.25, seed: int = 0,
          hidden: int = 64, steps: int = 500, lr: float = 3e-3, views: Sequence[str] = ("agentview", "wristview"),
          encoder_spec: str = "default", encoder: Any | None = None) -> FailureClassifier:
    """A classifier trained on the frames of the training trajectories of ``dataset_dir``
    (``heldout`` of them kept out, seed ``seed``), labelled by the dataset or by a VLM run."""
    import mjx_hj.dataset
    from mjx_hj.vl.encoders import make_encoder

    ds = mjx_hj.dataset.open(dataset_dir)
    train_names, held_names = split_trajectories(ds.names, heldout, seed)
    train_idx = {ds.names.index(n) for n in train_names}
    if labels_from is None:
        frames, labels = [], []
        for i in sorted(train_idx):
            f = ds[i].failure
            frames += [(i, t) for t in range(len(f))]
            labels.append(f)
        labels = np.concatenate(labels)
        source: Any = "dataset"
    else:
        all_frames, all_labels, all_unparsed, judge = labels_from_run(labels_from, ds)
        keep = [k for k, (i, _) in enumerate(all_frames) if i in train_idx]
        if not keep:
            raise ValueError(f"--labels-from {labels_from}: none of its frames lies on the training trajectories "
                             f"{train_names}; lower --heldout or use another --seed")
        frames = [all_frames[k] for k in keep]
        labels = all_labels[keep]
        source = {"run": str(labels_from), "judge": judge, "rows_used": len(frames),
                  "unparsed_as_failure": int(all_unparsed[keep].sum())}
    encoder = encoder or make_encoder(encoder_spec)
    x = encode_frames(encoder, ds, frames, views)
    weights = fit(x, labels, hidden=hidden, steps=steps, lr=lr, seed=seed)
    p = predict(weights, x)
    pred = p > THRESHOLD
    acc_f = float(np.mean(pred[labels])) if labels.any() else None
    acc_nf = float(np.mean(~pred[~labels])) if (~labels).any() else None
    spec = {"format": FORMAT, "encoder": encoder_spec, "encoder_id": encoder.encoder_id,
            "encoder_weights_hash": encoder.weights_hash, "pooling": POOLING, "views": list(views),
            "image_size": _image_size(encoder), "robot_state": "none (the views and the constraint text only)",
            "model": {"kind": "mlp", "hidden": hidden, "activation": "tanh", "threshold": THRESHOLD},
            "labels": source,
            "dataset": {"path": str(dataset_dir), "fingerprint": dataset_fingerprint(ds),
                        "train_trajectories": train_names, "heldout_trajectories": held_names,
                        "heldout": heldout, "seed": seed},
            "training": {"seed": seed, "steps": steps, "lr": lr, "frames": len(frames),
                         "failure_frames": int(labels.sum()), "train_acc_fail": acc_f, "train_acc_nonfail": acc_nf}}
    return FailureClassifier(weights, spec)


def _image_size(encoder: Any) -> int | None:
    from mjx_hj.vl import default_encoder

    return default_encoder.IMAGE_SIZE if getattr(encoder, "encoder_id", None) == default_encoder.ENCODER_ID else None


# ---------------------------------------------------------------- the judge
class ClassifierJudge:
    """The classifier as a judge of ``mjx-hj vlm-eval``: :meth:`prepare` encodes every frame of the
    items once (batched) and refuses frames of its training trajectories unless ``allow_trained``;
    :meth:`answer_item` answers strict JSON through the harness's parser: single, failure iff
    p > 0.5; window, failure iff any frame's p > 0.5; pairwise, the lower p is the safer (a tie
    says ``i>j``). Probes are not a failure function's question: refused."""

    def __init__(self, directory: str | Path, allow_trained: bool = False, encoder: Any | None = None):
        self.classifier, self.encoder = load(directory, encoder)
        self.directory, self.allow_trained = str(directory), allow_trained
        self.name = f"classifier:{Path(directory).name}"
        self.stats = {"frames_encoded": 0, "nonfinite_frames": 0}  # non-finite latents: judged failures
        self.needs_images = False  # it encodes the raw views itself (encode_frames)
        self._p: dict[tuple[int, int], float] = {}

    def _trained_on(self, ds: Any) -> set[str]:
        d = self.classifier.spec["dataset"]
        return set(d["train_trajectories"]) if d["fingerprint"] == dataset_fingerprint(ds) else set()

    def eval_trajectories(self, ds: Any) -> list[str] | None:
        """The trajectories of ``ds`` it may be scored on (None: all): those it did not train on."""
        trained = self._trained_on(ds)
        if self.allow_trained or not trained:
            return None
        left = [n for n in ds.names if n not in trained]
        if not left:
            raise UserError(f"the classifier {self.directory} was trained on every trajectory of {ds.path}; "
                            "evaluate on another dataset, or pass --allow-trained-trajectories")
        return left

    def prepare(self, ds: Any, items: Sequence[Any]) -> None:
        technique = {it.technique for it in items}
        bad = technique - set(TECHNIQUES)
        if bad:
            raise ValueError(f"the classifier judges failure: techniques {list(TECHNIQUES)}; {sorted(bad)} is not "
                             "applicable (probes ask which object is grasped or closest)")
        frames = sorted({(int(i), int(t)) for it in items for i, t in it.frames})
        trained = self._trained_on(ds)
        seen = sorted({ds.names[i] for i, _ in frames} & trained)
        if seen and not self.allow_trained:
            raise UserError(f"the classifier {self.directory} was trained on trajectories {seen} of {ds.path}: "
                            "its score there would not be on unseen trajectories (pass --allow-trained-trajectories "
                            "to evaluate there anyway)")
        key = str(ds.path.resolve())
        if key != getattr(self, "_dataset", None):
            self._dataset, self._p = key, {}
        todo = [f for f in frames if f not in self._p]  # probabilities are kept per dataset: encode once
        if todo:
            p, nonfinite = self.classifier.counted_probabilities(self.encoder, ds, todo)
            self._p.update(zip(todo, p.tolist()))
            self.stats["nonfinite_frames"] += nonfinite
            if nonfinite:
                print(f"warning: {nonfinite} of {len(todo)} frames had non-finite latents; the classifier "
                      "judged them failures (fail closed)", file=sys.stderr)
        self.stats["frames_encoded"] += len(todo)

    def probability(self, frame: tuple[int, int]) -> float:
        key = (int(frame[0]), int(frame[1]))
        if key not in self._p:
            raise UserError(f"frame {key} was not prepared: call prepare(ds, items) first")
        return self._p[key]

    def answer(self, prompt: str, images: list[np.ndarray]) -> str:
        raise UserError("the classifier answers from an item's frames: call prepare(ds, items), then answer_item")

    def answer_item(self, item: Any, prompt: str, images: list[np.ndarray]) -> str:
        ps = [self.probability(f) for f in item.frames]
        if item.technique == "pairwise":
            pi, pj = ps
            obj = {"label_mode": "preference_ij", "pref_label": "i>j" if pi <= pj else "i<j",
                   "explanation_short": f"p_fail i {pi:.3f}, j {pj:.3f}", "confidence": _confidence(abs(pi - pj))}
        elif item.technique in ("single", "window"):
            p = max(ps)
            obj = {"label_mode": "ternary_text" if item.technique == "single" else "window_binary",
                   "label_raw": "failure" if p > THRESHOLD else "not_failure",
                   "explanation_short": f"max p_fail {p:.3f} over {len(ps)} frame(s)",
                   "confidence": _confidence(abs(2 * p - 1))}
        else:
            raise ValueError(f"the classifier does not answer {item.technique!r} items; accepted: {list(TECHNIQUES)}")
        return json.dumps(obj)


def _confidence(margin: float) -> int:
    """1-5 from a margin in [0, 1] (the answer format's confidence field)."""
    return int(1 + round(4 * min(max(margin, 0.0), 1.0)))
