"""The VLM harness on real frames: the oracle on the shipped dataset sample (docs/dataset_sample) for
every technique, and the learned failure classifier on the default encoder's frozen latents
(mjx_hj.vlm.classifier): it beats chance on trajectories it never saw, learns a VLM run's labels
with --labels-from (an unparsed answer counted as failure), and refuses another encoder, a
corrupt directory and its own training trajectories. Real MiniLM + default encoder, no rollout."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import mjx_hj  # noqa: F401  (XLA flags before jax)
from mjx_hj import dataset
from mjx_hj.cli import main
from mjx_hj.errors import UserError
from mjx_hj.vlm import classifier, harness, report
from mjx_hj.vlm.backends import OracleJudge
from mjx_hj.vlm.harness import Item

SAMPLE = Path(__file__).resolve().parents[1] / "docs" / "dataset_sample"
# Sizes the 8-trajectory sample fills (it holds 433 failure / 897 non-failure frames, 131 windows).
ORACLE_SIZES = {"single": {"n_fail": 40, "n_nonfail": 40}, "pairwise": {"n": 40}, "window": {"n": 30}, "probe": {"n": 20}}


def test_oracle_scores_one_on_the_shipped_sample_for_every_technique(tmp_path):
    """Single-state through run_eval (what vlm-eval calls); the other techniques through the same
    pieces (records, sampling, composites of the decoded videos, prompts, parser, metrics) with one
    shared video cache, so the sample's videos are decoded once."""
    judge = OracleJudge()
    ds = dataset.open(SAMPLE)
    records, images = harness.frame_records(ds), harness.DatasetImages(ds, keep=len(ds))
    for technique, sizes in ORACLE_SIZES.items():
        if technique == "single":
            res = harness.run_eval(SAMPLE, technique, judge, tmp_path / technique, **sizes)
        else:
            (tmp_path / technique).mkdir()
            items = harness.sample(technique, records, **sizes)
            res = harness.write_results(tmp_path / technique, technique, judge,
                                        harness.evaluate(items, judge, images), {})
        assert technique == "single" or len(images(items[0])) == len(items[0].frames)
        m = res["metrics"]
        assert m["acc"] == 1.0 and m["parse_failures"] == 0 and m["retries"] == 0 and m["request_errors"] == 0, technique
        assert m["n"] == (80 if technique == "single" else 40 if technique == "probe" else sizes["n"])
        if technique == "pairwise":
            assert all(v == 1.0 for v in m["per_category"].values()), m["per_category"]
    ours = next(line for line in report.table([tmp_path / t for t in ORACLE_SIZES]).splitlines()
                if line.startswith("oracle "))
    assert ours.split()[1:] == ["1.000"] * 9
    # The confusion matrices: one panel per binary technique (single, window), a PNG that opens.
    png = report.confusion_plot([tmp_path / t for t in ORACLE_SIZES], tmp_path / "plots" / "confusion.png")
    import matplotlib.image

    assert matplotlib.image.imread(png).shape[:2] == (320, 640)
    with pytest.raises(ValueError, match="no single or window runs among"):
        report.confusion_plot([tmp_path / "pairwise"], tmp_path / "none.png")
    # What the sample cannot fill is an error naming what it holds.
    with pytest.raises(ValueError, match=r"holds only 131 windows of 10 frames; ask for --n <= 131"):
        harness.run_eval(SAMPLE, "window", judge, tmp_path / "too_many")  # the paper's 276
    with pytest.raises(ValueError, match=r"holds only 433 failure frames; ask for --n-fail <= 433"):
        harness.run_eval(SAMPLE, "single", judge, tmp_path / "too_many", n_fail=500, n_nonfail=10)
    with pytest.raises(ValueError, match=r"5000 distinct fail_vs_fail pairs asked for, the dataset holds only 3795; "
                                         r"ask for a smaller --n"):
        harness.sample_pairs(records, 10, 10, 5000)
    assert not (tmp_path / "too_many").exists()


# ---------------------------------------------------------------- the learned classifier
@pytest.fixture(scope="module")
def encoder():
    from mjx_hj.vl.encoders import make_encoder

    return make_encoder("default")


@pytest.fixture(scope="module")
def trained(encoder, tmp_path_factory):
    """Trained on 6 of the sample's 8 trajectories (seed 0 holds out 2), saved."""
    clf = classifier.train(SAMPLE, heldout=0.25, seed=0, steps=300, encoder=encoder)
    return clf, clf.save(tmp_path_factory.mktemp("clf") / "clf")


def test_classifier_beats_chance_on_trajectories_it_never_saw(trained, encoder, tmp_path):
    """Balanced single-state accuracy > 0.5 on the 2 held-out trajectories (336 frames; a
    constant or random answer scores 0.5). Eight trajectories are few: this claims better than
    chance on unseen trajectories of the same scenes, not a figure for the table (RESULTS.md's
    comes from a 40-trajectory build)."""
    clf, directory = trained
    held = clf.spec["dataset"]["heldout_trajectories"]
    assert len(held) == 2 and not set(held) & set(clf.spec["dataset"]["train_trajectories"])
    judge = classifier.ClassifierJudge(directory, encoder=encoder)
    res = harness.run_eval(SAMPLE, "single", judge, tmp_path / "single", n_fail=100, n_nonfail=100)
    m = res["metrics"]
    assert res["config"]["trajectories"] == held  # sampled from the unseen ones only
    ds = dataset.open(SAMPLE)
    assert {ds.names[f[0]] for r in res["rows"] for f in r["frames"]} <= set(held)
    assert m["n_fail"] == m["n_nonfail"] == 100 and m["parse_failures"] == 0
    assert m["acc"] > 0.5, m  # balanced set: acc is balanced accuracy
    assert m["acc_fail"] > 0 and m["acc_nonfail"] > 0
    for technique, sizes in (("pairwise", {"n": 20}), ("window", {"n": 20})):
        r = harness.run_eval(SAMPLE, technique, judge, tmp_path / technique, **sizes)
        assert r["metrics"]["n"] == 20 and r["metrics"]["parse_failures"] == 0
    line = next(x for x in report.table([tmp_path / t for t in ("single", "pairwise", "window")]).splitlines()
                if x.startswith("classifier:clf "))
    assert line.split()[1] == f"{m['acc']:.3f}" and line.split()[-2:] == ["-", "-"]  # no probes


class _NaNLatents:
    """The real default encoder whose tokens come back NaN (a fault in the encoder's input)."""

    def __init__(self, encoder):
        self._encoder = encoder

    def __getattr__(self, name):
        return getattr(self._encoder, name)

    def encode(self, *args, **kwargs):
        from mjx_hj.vl.encoders import TokenLatents

        lat = self._encoder.encode(*args, **kwargs)
        return TokenLatents(np.full_like(lat.tokens, np.nan), lat.mask)


def test_frames_with_nonfinite_latents_are_judged_failures_and_counted(trained, encoder, tmp_path, capsys):
    """Fail closed, loudly: a frame whose latents are not finite is answered "failure", counted in
    the run's stats and warned about on stderr."""
    _, directory = trained
    judge = classifier.ClassifierJudge(directory, encoder=_NaNLatents(encoder))
    res = harness.run_eval(SAMPLE, "single", judge, tmp_path / "single", n_fail=5, n_nonfail=5)
    assert res["stats"]["nonfinite_frames"] == res["stats"]["frames_encoded"] == 10
    assert res["metrics"]["acc_fail"] == 1.0 and res["metrics"]["acc_nonfail"] == 0.0
    assert "10 of 10 frames had non-finite latents" in capsys.readouterr().err


def test_classifier_refuses_its_training_trajectories_and_probes(trained, encoder, tmp_path):
    clf, directory = trained
    ds = dataset.open(SAMPLE)
    seen = clf.spec["dataset"]["train_trajectories"][0]
    item = Item("single/x", "single", "avoid the milk box", {"failure": False}, ((ds.names.index(seen), 3),))
    judge = classifier.ClassifierJudge(directory, encoder=encoder)
    with pytest.raises(UserError, match=rf"trained on trajectories \['{seen}'\].*--allow-trained-trajectories"):
        judge.prepare(ds, [item])
    with pytest.raises(UserError, match="trained on trajectories"):
        harness.run_eval(SAMPLE, "single", judge, tmp_path / "seen", n_fail=1, n_nonfail=1, trajectories=[seen])
    told = classifier.ClassifierJudge(directory, allow_trained=True, encoder=encoder)
    assert told.eval_trajectories(ds) is None
    told.prepare(ds, [item])
    assert 0.0 <= told.probability(item.frames[0]) <= 1.0
    probe = Item("probe/x", "probe", "c", {}, item.frames, "grasped_object", ("red block", "none"))
    with pytest.raises(ValueError, match=r"techniques \['single', 'pairwise', 'window'\]; \['probe'\] is not applicable"):
        told.prepare(ds, [probe])
    assert main(["vlm-eval", "--dataset", str(SAMPLE), "--technique", "probe", "--backend", "classifier",
                 "--classifier", str(directory), "--out", str(tmp_path / "probe")]) == 2
    assert not (tmp_path / "probe").exists()


def test_classifier_refuses_another_encoder_and_a_corrupt_directory(trained, encoder, tmp_path):
    from mjx_hj.vl.encoders import make_encoder

    _, directory = trained
    with pytest.raises(UserError, match=r"trained on encoder mjx-hj-default-v1 .* the encoder here is gt"):
        classifier.ClassifierJudge(directory, encoder=make_encoder("gt", observation_size=4))
    copy = tmp_path / "copy"
    shutil.copytree(directory, copy)
    spec = json.loads((copy / classifier.SPEC_FILE).read_text())
    (copy / classifier.SPEC_FILE).write_text(json.dumps({**spec, "encoder_weights_hash": "0" * 64}))
    with pytest.raises(UserError, match=r"weights 000000000000\), but the encoder here is mjx-hj-default-v1"):
        classifier.load(copy, encoder)
    with pytest.raises(FileNotFoundError, match="no such directory"):
        classifier.load(tmp_path / "nowhere", encoder)
    shutil.rmtree(copy)
    shutil.copytree(directory, copy)
    weights = dict(np.load(copy / classifier.WEIGHTS_FILE))
    np.savez(copy / classifier.WEIGHTS_FILE, **{**weights, "b2": weights["b2"] + 1})
    with pytest.raises(OSError, match="corrupt or replaced weights"):
        classifier.load(copy, encoder)
    (copy / classifier.WEIGHTS_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="weights.npz is missing"):
        classifier.load(copy, encoder)
    (copy / classifier.SPEC_FILE).write_text("{not json")
    shutil.copy(directory / classifier.WEIGHTS_FILE, copy / classifier.WEIGHTS_FILE)
    with pytest.raises(ValueError, match="is not a failure-classifier spec"):
        classifier.load(copy, encoder)
    assert main(["vlm-eval", "--dataset", str(SAMPLE), "--technique", "single", "--backend", "classifier",
                 "--classifier", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2


def test_labels_from_a_vlm_run_are_what_it_learns(trained, encoder, tmp_path):
    """A hand-made single-state run whose answers invert the truth (and one that did not parse) on
    the training trajectories: trained --labels-from it, the classifier is worse than chance on
    the held-out trajectories (it learnt the run's labels, not the dataset's), and the unparsed
    answer counted as failure."""
    clf, _ = trained
    ds = dataset.open(SAMPLE)
    train_idx = [ds.names.index(n) for n in clf.spec["dataset"]["train_trajectories"]]
    rows = []
    for i in train_idx:
        fail = ds[i].failure
        for t in range(0, len(fail), 2):
            label = "not_failure" if fail[t] else "failure"  # the opposite of the truth
            rows.append({"id": f"single/{i}/{t}", "frames": [[i, t]], "truth": {"failure": bool(fail[t])},
                         "answer": {"label": label, "confidence": 3, "explanation": ""}, "parse_failure": False})
    unparsed = next(r for r in rows if r["answer"]["label"] == "not_failure")
    unparsed.update(answer=None, parse_failure=True)
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps({"technique": "single", "judge": "openai:hand-made", "rows": rows}))
    frames, labels, was_unparsed, judge = classifier.labels_from_run(run, ds)
    assert judge == "openai:hand-made" and was_unparsed.sum() == 1
    assert labels[int(np.flatnonzero(was_unparsed)[0])]  # fail closed
    out = tmp_path / "weak"
    classifier.train(SAMPLE, labels_from=run, heldout=0.25, seed=0, steps=300, encoder=encoder).save(out)
    weak, _ = classifier.load(out, encoder)
    assert weak.spec["labels"]["unparsed_as_failure"] == 1 and weak.spec["labels"]["rows_used"] == len(rows)
    assert weak.spec["dataset"]["heldout_trajectories"] == clf.spec["dataset"]["heldout_trajectories"]
    held = [ds.names.index(n) for n in weak.spec["dataset"]["heldout_trajectories"]]
    frames = [(i, t) for i in held for t in range(len(ds[i]))]
    truth = np.concatenate([ds[i].failure for i in held])
    pred = weak.probabilities(encoder, ds, frames) > classifier.THRESHOLD
    balanced = 0.5 * (np.mean(pred[truth]) + np.mean(~pred[~truth]))
    assert balanced < 0.5, balanced
    # a real vlm-eval run (the oracle's, on one training trajectory) reads back as its answers
    seen = clf.spec["dataset"]["train_trajectories"][0]
    oracle = harness.run_eval(SAMPLE, "single", OracleJudge(), tmp_path / "oracle", n_fail=5, n_nonfail=5,
                              trajectories=[seen])
    frames, labels, was_unparsed, judge = classifier.labels_from_run(tmp_path / "oracle", ds)
    assert judge == "oracle" and not was_unparsed.any() and len(frames) == 10
    assert labels.tolist() == [r["truth"]["failure"] for r in oracle["rows"]]
    # a run of another technique, or of another dataset, is refused by name
    (run / "results.json").write_text(json.dumps({"technique": "window", "rows": rows}))
    with pytest.raises(ValueError, match="is a 'window' run"):
        classifier.labels_from_run(run, ds)
    (run / "results.json").write_text(json.dumps({"technique": "single", "rows": [{**rows[0], "frames": [[99, 0]]}]}))
    with pytest.raises(ValueError, match="names trajectory 99, the dataset holds 8"):
        classifier.labels_from_run(run, ds)
    (run / "results.json").write_text(json.dumps({"technique": "single", "rows": rows,
                                                  "config": {"dataset": "elsewhere", "dataset_fingerprint": "0" * 64}}))
    with pytest.raises(ValueError, match="was made on another dataset"):
        classifier.labels_from_run(run, ds)
    # the sub-command: bad input is one line, exit 2, nothing written
    assert main(["vlm-train-classifier", "--dataset", str(SAMPLE), "--out", str(tmp_path / "bad"),
                 "--labels-from", str(run)]) == 2
    assert main(["vlm-train-classifier", "--dataset", str(SAMPLE), "--out", str(tmp_path / "bad"),
                 "--heldout", "1.5"]) == 2
    assert not (tmp_path / "bad").exists()


def test_fit_is_deterministic_and_split_is_by_trajectory():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, 5)).astype(np.float32)
    y = x[:, 0] + 0.3 * rng.normal(size=60) > 0.5
    a, b = classifier.fit(x, y, hidden=8, steps=50, seed=1), classifier.fit(x, y, hidden=8, steps=50, seed=1)
    assert all(np.array_equal(a[k], b[k]) for k in classifier.WEIGHT_KEYS)
    names = [f"traj_{i:06d}" for i in range(40)]
    train, held = classifier.split_trajectories(names, 0.25, seed=0)
    assert len(held) == 10 and sorted(train + held) == names and (train, held) == classifier.split_trajectories(names, 0.25, 0)
    with pytest.raises(ValueError, match=r"--heldout 1.0 must be in \[0, 1\)"):
        classifier.split_trajectories(names, 1.0, 0)
    with pytest.raises(ValueError, match="0 failure and 60 non-failure frames"):
        classifier.fit(x, np.zeros(60, bool))
