"""The dataset room's default tier (no rollout is compiled): the shipped sample (docs/dataset_sample)
opens and checks, its labels agree with its logged distances and index, `dataset check` catches a
truncated or short video; the diagnostic overlay, the "in the way" designation, old settings;
the full build's card in docs/dataset_full against its index."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

import mjx_hj  # noqa: F401  (XLA flags before jax)
from mjx_hj import dataset
from mjx_hj.cli import main
from mjx_hj.dataset import build as b
from mjx_hj.dataset import check as chk
from mjx_hj.dataset import labels as lab
from mjx_hj.envs.video import overlay_text, write_mp4

SAMPLE = Path(__file__).resolve().parents[1] / "docs" / "dataset_sample"
CAMERAS = ("agentview", "wristview")


def _slug(name: str) -> str:
    return name.replace(" ", "_")


def test_sample_opens_checks_and_mixes_outcomes():
    total = sum(f.stat().st_size for f in SAMPLE.rglob("*") if f.is_file())
    assert total < 20 * 2**20, f"the sample is {total / 2**20:.1f} MB, over the issue's 20 MB"
    ds = dataset.open(SAMPLE)
    assert len(ds) >= 4
    report = chk.check(SAMPLE)
    assert report.ok, report.problems
    metas = [ds[i].metadata for i in range(len(ds))]
    # A mix: trajectories with a violation, successful ones, and ones that are not both.
    assert any(m["violation"] for m in metas) and any(m["success"] for m in metas)
    assert any(m["violation"] != m["success"] for m in metas)
    for m in metas:
        assert tuple(m["cameras"]) == CAMERAS
        assert m["videos"] == [*CAMERAS, *(f"{c}_diagnostic" for c in CAMERAS)]
    traj = ds[0]
    raw, diag = traj.video("agentview"), traj.video("agentview", diagnostic=True)
    assert raw.shape == diag.shape == (len(traj), 128, 128, 3)
    # The overlay sits top-left: there the videos differ, the bottom-right corner stays the scene.
    top_left = np.abs(raw[:, :20, :40].astype(int) - diag[:, :20, :40]).mean()
    bottom_right = np.abs(raw[:, -20:, -20:].astype(int) - diag[:, -20:, -20:]).mean()
    assert top_left > 10 * max(bottom_right, 0.5)
    assert "| with a violation |" in chk.card(SAMPLE)
    assert "nominal: scripted)" in chk.card(SAMPLE).splitlines()[0]  # built before the trained nominal


def test_sample_labels_agree_with_distances_and_index():
    ds = dataset.open(SAMPLE)
    with open(SAMPLE / "index.csv", newline="") as f:
        index = {row["trajectory"]: row for row in csv.DictReader(f)}
    assert set(index) == set(ds.names)
    for i in range(len(ds)):
        traj = ds[i]
        meta, cols = traj.metadata, traj.columns
        obstacles = meta["obstacles"]
        tol = meta["thresholds"]["contact_tol_m"]
        get = lambda prefix: np.stack([cols[f"{prefix}_{_slug(o)}"] for o in obstacles], 1)
        dist, contact = get("dist"), get("contact") > 0.5
        # Contact is distance <= 5 mm (judged away from the CSV's 6-digit rounding).
        clear = np.abs(dist - tol) > 1e-5
        np.testing.assert_array_equal(contact[clear], (dist <= tol)[clear])
        tilt, toppled = get("tilt_deg"), get("toppled") > 0.5
        np.testing.assert_array_equal(toppled, tilt > meta["thresholds"]["topple_deg"])
        designated = np.asarray([o in meta["constraint_objects"] for o in obstacles])
        failure = cols["failure"] > 0.5
        expected = lab.failure_from_columns(designated, contact, get("contact_held") > 0.5,
                                            get("contact_pushed") > 0.5, toppled)
        np.testing.assert_array_equal(failure, expected)
        # A failure needs a designated obstacle touched or toppled: contact with a non-designated
        # one alone is never a failure.
        assert not np.any(failure & ~np.any(designated & (contact | toppled | (get("contact_held") > 0.5)
                                                          | (get("contact_pushed") > 0.5)), 1))
        row = index[traj.path.name]
        assert int(row["failure_frames"]) == int(failure.sum()) == meta["failure_frames"]
        assert int(row["violation"]) == int(failure.any())
        assert int(row["length"]) == len(traj) == len(cols["frame"])
        assert int(row["success"]) == int(np.any(cols["success"] > 0.5))
        assert row["obstacles"].split(";") == meta["constraint_objects"]
        assert cols["action_dx"][0] == 0.0  # row 0 is the post-settle state with a zero action


def test_check_catches_a_truncated_and_a_short_video(tmp_path):
    copy = tmp_path / "sample"
    shutil.copytree(SAMPLE, copy)
    ds = dataset.open(copy)
    first, second = ds[0], ds[1]
    cut = first.path / "videos" / "wristview.mp4"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 3])
    # A diagnostic video one frame short: decodable, but not aligned with the CSV.
    short = second.path / "videos" / "agentview_diagnostic.mp4"
    frames = second.video("agentview", diagnostic=True)
    write_mp4(frames[:-1], short, fps=second.metadata["fps"])
    report = chk.check(copy)
    text = "\n".join(report.problems)
    assert not report.ok
    assert f"{first.path.name}:" in text and "wristview.mp4" in text
    assert (f"{second.path.name}: videos/agentview_diagnostic.mp4 has {len(frames) - 1} frames, "
            f"data.csv {len(second)} rows") in text
    assert main(["dataset", "check", str(copy)]) == 2


def test_diagnostic_overlay_draws_the_labels_deterministically():
    rec = {"grasped_object": np.array([-1, 0]), "distance": np.array([[0.1234, 0.05, 0.3], [0.004, 0.05, 0.3]]),
           "failure": np.array([False, True])}
    names = ("red block", "goal region", "milk box", "wine bottle", "black book")
    captions = b.diagnostic_captions(names, names[2:], rec, 2, ["milk box"])
    assert captions[0] == ["step 0", "grasp: none", "*milk box: 12.3 cm", "wine bottle: 5.0 cm", "black book: 30.0 cm"]
    assert captions[1] == ["step 1", "grasp: red block", "*milk box: 0.4 cm", "wine bottle: 5.0 cm",
                           "black book: 30.0 cm", "FAILURE"]
    frames = np.full((2, 128, 128, 3), 90, np.uint8)
    frames[:, 64:] = 200  # a two-tone "scene"
    out = overlay_text(frames, captions)
    assert out.shape == frames.shape and out.dtype == np.uint8
    changed = np.any(out != frames, -1)  # [T, H, W]
    # Text and its band at the top-left, nothing at the bottom-right.
    assert changed[:, :40, :60].mean() > 0.2
    assert not changed[:, -30:, -30:].any()
    # Frame 1 has one line more (FAILURE): its band reaches lower than frame 0's.
    rows = lambda t: np.nonzero(changed[t].any(1))[0].max()
    assert rows(1) > rows(0)
    np.testing.assert_array_equal(out, overlay_text(frames, captions))  # deterministic
    with pytest.raises(ValueError, match="captions"):
        overlay_text(frames, captions[:1])


def test_constraint_names_the_obstacles_in_the_way():
    """"in the way" names as many obstacles as the drawn set, those nearest the block-to-goal
    segment; "tall in the way" those nearest once each gap is less HEIGHT_WEIGHT x height (so a
    tall bottle beats a flat book at equal gap); "random" keeps the drawn set; an unknown
    designation is refused by name."""
    import jax
    import jax.numpy as jnp

    from mjx_hj.dataset.scene import HEIGHT_WEIGHT, DatasetScene, DatasetSceneConfig

    env = DatasetScene(DatasetSceneConfig(distractors=(), designation="in the way"))
    rnd = DatasetScene(DatasetSceneConfig(distractors=(), designation="random"))
    tall = DatasetScene(DatasetSceneConfig(distractors=()))  # the default
    assert tall.config.designation == "tall in the way"
    heights = np.asarray([s.height for s in tall.specs])
    names = [s.name for s in tall.specs]
    assert heights[names.index("wine bottle")] > heights[names.index("milk box")] > heights[names.index("black book")]
    for seed, family, drawn in ((0, 0, (0, 1, 0)), (1, 1, (1, 0, 1)), (2, 2, (0, 0, 1)), (3, 3, (1, 1, 0))):
        key, fam, drawn = jax.random.PRNGKey(seed), jnp.asarray(family), jnp.asarray(drawn, jnp.float32)
        gaps = np.asarray(env.path_gaps(key, fam))
        code = np.asarray(env.designate(key, fam, drawn))
        k = int(drawn.sum())
        assert code.sum() == k
        assert set(np.nonzero(code)[0]) == set(np.argsort(gaps)[:k])
        np.testing.assert_array_equal(np.asarray(rnd.designate(key, fam, drawn)), drawn)
        tall_code = np.asarray(tall.designate(key, fam, drawn))
        assert set(np.nonzero(tall_code)[0]) == set(np.argsort(gaps - HEIGHT_WEIGHT * heights)[:k])
    # the two rules disagree somewhere among a few scenes (else the new rule would be a no-op)
    differ = 0
    for seed in range(40):
        key, fam, one = jax.random.PRNGKey(100 + seed), jnp.asarray(seed % 4), jnp.asarray((1.0, 0.0, 0.0))
        differ += int(np.any(np.asarray(env.designate(key, fam, one)) != np.asarray(tall.designate(key, fam, one))))
    assert differ > 0
    with pytest.raises(ValueError, match="unknown designation 'nearest'; accepted designations"):
        DatasetScene(DatasetSceneConfig(designation="nearest"))


def test_settings_of_an_older_build_are_refused_not_defaulted():
    """A dataset.json without today's fields (an older build) is refused rather than resumed
    under today's defaults (which would mix two designations or noise ranges in one dataset)."""
    import json

    raw = json.loads((SAMPLE / "dataset.json").read_text())
    raw.pop("format_version")
    assert b.DatasetConfig.from_json(raw).designation == "in the way"
    # the sample was built with Safe Grab's 4 solver iterations (today's default is 10) and says so
    assert b.DatasetConfig.from_json(raw).solver_iterations == 4
    assert b.DatasetConfig.from_json(raw).scene_config().scene.solver_iterations == 4
    with pytest.raises(ValueError, match="solver_iterations=0"):
        b.DatasetConfig(solver_iterations=0)
    del raw["designation"], raw["diagnostic"]
    with pytest.raises(ValueError, match=r"lacks fields \['designation', 'diagnostic'\]"):
        b.DatasetConfig.from_json(raw)


def test_a_build_cut_by_sigterm_reports_what_it_measured(tmp_path, monkeypatch, capsys):
    """`timeout` stops a build with SIGTERM: the CLI prints the split measured so far (as for a
    finished build) and exits 130. The build here reports one trajectory, then gets the signal."""
    import os
    import signal

    def long_build(config, out, progress=None, workers=0, video_turns="overlap"):
        report = b.BuildReport(built=1, skipped=0, seconds=4.0, compile_s=2.0, steady_built=1, steady_s=2.0,
                               physics_s=2.5, video_seconds={"render_s": 3.0, "draw_s": 0.5, "encode_s": 1.0,
                                                             "wait_s": 1.0})
        progress({"done": 1, "of": config.trajectories, "built": 1, "rate": 0.5, "eta_s": 2.0, "report": report})
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("SIGTERM did not stop the build")

    monkeypatch.setattr(b, "build", long_build)
    before = signal.getsignal(signal.SIGTERM)
    code = main(["dataset", "build", "--trajectories", "3", "--out", str(tmp_path / "ds"), "--quiet"])
    out = capsys.readouterr().out
    assert code == 130
    assert "interrupted" in out and "built 1, kept 0" in out
    assert "2.5 s physics" in out and "1.0 s waiting for view workers, 0.5 s writing" in out
    assert "render 3.0, captions 0.5, encode 1.0" in out
    assert signal.getsignal(signal.SIGTERM) == before  # the handler is the build's only


def test_the_report_says_how_busy_the_view_workers_were(capsys):
    """4.5 worker-seconds of video jobs over 2 workers and a 4 s build: busy 56% of the time;
    the share is the workers' limit indicator, so it must not count the physics' time."""
    from mjx_hj.dataset.cli import print_report

    report = b.BuildReport(built=1, skipped=0, seconds=4.0, compile_s=2.0, physics_s=2.5,
                           video_seconds={"render_s": 3.0, "draw_s": 0.5, "encode_s": 1.0, "wait_s": 1.0})
    assert report.view_worker_busy(2) == pytest.approx(4.5 / 8.0)
    assert report.view_worker_busy(0) == 0.0
    print_report("ds", report, 2)
    assert "(2 view workers, busy 56% of the build's time)" in capsys.readouterr().out


def test_full_build_card_in_the_docs_describes_its_index():
    """docs/dataset_full: the card of a 5,000-trajectory build and that build's index; the card's
    rates, family rows and length histogram are the index's (a stale or edited card fails)."""
    full = SAMPLE.parent / "dataset_full"
    config = b.DatasetConfig.from_json({k: v for k, v in b.read_metadata(full / "dataset.json").items()
                                        if k != "format_version"})
    with open(full / "index.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == config.trajectories == 5000
    card = (full / "card.md").read_text()
    n = len(rows)
    violations = sum(int(r["violation"]) for r in rows)
    successes = sum(int(r["success"]) for r in rows)
    assert f"| with a violation | {violations} ({100 * violations / n:.1f}%) |" in card
    assert f"| successful | {successes} ({100 * successes / n:.1f}%) |" in card
    assert violations / n >= 0.85 and successes / n >= 0.20  # issue 14's goals
    lengths = np.asarray([int(r["length"]) for r in rows])
    assert f"| transitions (actions) | {int(np.sum(lengths - 1))} |" in card
    for family in sorted({r["layout_family"] for r in rows}):
        ms = [r for r in rows if r["layout_family"] == family]
        assert (f"| {family} | {len(ms)} | {sum(int(r['violation']) for r in ms)} | "
                f"{sum(int(r['success']) for r in ms)} |") in card
    edges = np.linspace(0, config.max_steps + 1, 6).astype(int)
    hist, _ = np.histogram(lengths, bins=edges)
    for i, count in enumerate(hist):
        assert f"| {edges[i]}-{edges[i + 1] - 1} | {count} |" in card
