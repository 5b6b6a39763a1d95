"""Evaluation CLIs fail safe and loud: bad values give one line on stderr (exit 2) before any
long work, outputs are checked first, and run directories hold one run (no stale files, no
empty directories after a failure). Everything runs on the toy env (seconds)."""

import mjx_hj  # noqa: F401

import json
import os

import numpy as np
import pytest

from mjx_hj.cli import main
from mjx_hj.envs import make
from mjx_hj.eval import protocols
from mjx_hj.eval.rollout import NominalPolicy, evaluate

TOY = ["eval", "--task", "drifting_boat", "--filter", "nominal", "--scenes", "2"]


def error_line(capsys, argv, command="eval"):
    """Run ``mjx-hj argv``; assert exit 2 and one stderr line; return that line."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"mjx-hj {command}: error: "), err
    return lines[0]


def test_out_that_is_a_file_or_under_a_file(tmp_path, capsys):
    existing = tmp_path / "results.txt"
    existing.write_text("not a directory")
    line = error_line(capsys, TOY + ["--out", str(existing)])
    assert f"--out {str(existing)!r} is an existing file" in line
    below = existing / "run"
    line = error_line(capsys, TOY + ["--out", str(below)])
    assert str(below) in line and "is a file" in line
    assert existing.read_text() == "not a directory"


def test_out_in_a_directory_without_write_permission(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("this user (root) may write into a 0o500 directory: no permission error to test")
        line = error_line(capsys, TOY + ["--out", str(locked / "run")])
        assert "is not writable" in line and str(locked) in line
    finally:
        locked.chmod(0o700)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--seed", "99999999999999999999"], "--seed=99999999999999999999 is outside the accepted range [0, 4294967295]"),
        (["--seed", "-1"], "--seed=-1 is outside the accepted range"),
        (["--batch-size", "0"], "--batch-size=0 is outside the accepted range [1, inf)"),
        (["--batch-size", "-3"], "--batch-size=-3 is outside the accepted range [1, inf)"),
        (["--constraint", ""], "--constraint '' is empty"),
        (["--constraint", "   "], "--constraint '   ' is empty"),
        (["--videos", "-1"], "--videos=-1 is outside the accepted range [0, inf)"),
        (["--detour", "30,left"], "--detour takes comma-separated angles in degrees"),
        (["--detour", "30,270"], "--detour=270.0 is outside the accepted range [-180, 180]"),
    ],
)
def test_bad_eval_values_are_one_line_errors_and_leave_nothing(tmp_path, capsys, extra, message):
    out = tmp_path / "new" / "run"
    assert message in error_line(capsys, TOY + extra + ["--out", str(out)])
    assert not (tmp_path / "new").exists()


def test_empty_out_is_an_error(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert "--out is empty" in error_line(capsys, TOY + ["--out", ""])
    assert os.listdir(tmp_path) == []  # nothing written into the current directory


def test_a_failing_eval_leaves_no_empty_directory(tmp_path, capsys):
    out = tmp_path / "a" / "b"
    line = error_line(capsys, TOY + ["--constraint", "avoid the milk box", "--out", str(out)])
    assert "has no constraint language" in line
    assert not (tmp_path / "a").exists()


def test_demo_refuses_missing_and_corrupt_checkpoints(tmp_path, capsys):
    line = error_line(capsys, ["demo", "--ckpt", str(tmp_path / "nothing"), "--out", str(tmp_path / "out")], "demo")
    assert "no filter at" in line and "nothing" in line
    corrupt = tmp_path / "corrupt"
    (corrupt / "params").mkdir(parents=True)
    (corrupt / "spec.json").write_text("{not json")
    line = error_line(capsys, ["demo", "--ckpt", str(corrupt), "--out", str(tmp_path / "out")], "demo")
    assert "corrupt" in line
    assert not (tmp_path / "out").exists()
    assert "--scenes=0" in error_line(capsys, ["demo", "--scenes", "0", "--out", str(tmp_path / "out")], "demo")


def test_bench_filter_steps_zero_is_an_error(capsys):
    line = error_line(capsys, ["bench", "filter", "--json", "--steps", "0"], "bench filter")
    assert "--steps=0 is outside the accepted range [1, inf)" in line
    assert "--candidates=0" in error_line(capsys, ["bench", "filter", "--candidates", "0"], "bench filter")
    assert "--encoder is empty" in error_line(capsys, ["bench", "filter", "--encoder", " "], "bench filter")
    assert "--view-size=4" in error_line(capsys, ["bench", "filter", "--view-size", "4"], "bench filter")


def test_report_out_that_is_a_directory(tmp_path, capsys):
    assert main(TOY + ["--out", str(tmp_path / "run")]) == 0
    capsys.readouterr()
    line = error_line(capsys, ["report", str(tmp_path / "run"), "--out", str(tmp_path)], "report")
    assert f"--out {str(tmp_path)!r} is a directory" in line
    assert "no results.json" in error_line(capsys, ["report", str(tmp_path / "missing")], "report")


def test_eval_into_a_used_directory_replaces_the_earlier_runs_files(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    stale = ["episodes_general_sampling.npz", "h_general_sampling.png", "video_general_sampling_scene0.mp4",
             "results.md"]
    for name in stale:
        (out / name).write_bytes(b"from an earlier run")
    (out / "notes.txt").write_text("mine")
    assert main(TOY + ["--out", str(out)]) == 0
    assert "removed" in capsys.readouterr().out
    assert sorted(os.listdir(out)) == ["episodes_nominal.npz", "h_nominal.png", "notes.txt", "results.json",
                                       "results.md"]
    assert (out / "notes.txt").read_text() == "mine"
    assert "Nominal" in (out / "results.md").read_text()
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [(r["filter"], r["episodes"]) for r in rows] == [("nominal", 2)]


def test_protocol_library_matches_a_direct_evaluate_call():
    env = make("toy")
    (row,) = protocols.evaluate_rows(env, [protocols.RowSpec("nominal")], scenes=5, seed=3)
    direct = evaluate(env, NominalPolicy(env), seed=3, scenes=5)
    assert row.result.metrics == direct.metrics
    assert {k: row.row[k] for k in direct.metrics.as_dict()} == direct.metrics.as_dict()
    assert (row.row["filter"], row.row["selection"], row.row["obs"]) == ("nominal", None, None)
    np.testing.assert_array_equal(np.asarray(row.result.trajectory.h), np.asarray(direct.trajectory.h))
    results = protocols.assemble_results("drifting_boat", env, [row], seed=3, scenes=5)
    assert results.json["seeds"]["scene_seed"] == 3 and results.json["seeds"]["scenes"] == 5
    assert results.json["configs"]["env"]["name"] == env.name
    assert protocols.nonfinite_warnings(results) == []
    flagged = protocols.Results(results.task, (protocols.RowResult(dict(row.row, nonfinite_q_steps=4), row.spec,
                                                                   row.evaluation),), results.json)
    (warning,) = protocols.nonfinite_warnings(flagged)
    assert "nominal" in warning and "not finite on 4 step(s)" in warning


def test_request_rejects_what_eval_would_misread():
    base = dict(task="drifting_boat", filter_kind="nominal", out="x")
    protocols.EvalRequest(**base)  # fits
    problems = {
        "--filter 'magic' is not one of": dict(filter_kind="magic"),
        "needs --ckpt": dict(filter_kind="general"),
        "--ckpt is not used with --filter nominal": dict(ckpt="c"),
        "--protocol constraint draws its own": dict(protocol="constraint", constraint="avoid the milk box"),
        "--video-scenes [4] are outside the 2 scenes": dict(scenes=2, video_scenes=(4,)),
        "unknown task 'nope'": dict(task="nope"),
    }
    for message, change in problems.items():
        with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("(", r"\(")):
            protocols.EvalRequest(**{**base, **change})
    with pytest.raises(ValueError, match="--epsilon=nan must be a finite number"):
        protocols.FilterOverrides(epsilon=float("nan"))
    with pytest.raises(ValueError, match="--n-actor=-1 is outside"):
        protocols.FilterOverrides(n_actor_samples=-1)


def test_videos_without_a_renderer_fail_before_the_rollouts(tmp_path):
    """With a backend that cannot render here (MUJOCO_GL=osmesa without libOSMesa), an eval that
    would film fails in seconds with one line and writes nothing (skipped where OSMesa works)."""
    import ctypes.util
    import subprocess
    import sys

    from mjx_hj.envs import render

    if "require_renderer" not in vars(render):
        pytest.skip("mjx_hj.envs.render.require_renderer is not on this branch yet")
    if ctypes.util.find_library("OSMesa") is not None:
        pytest.skip("OSMesa is installed here: MUJOCO_GL=osmesa renders")
    out = tmp_path / "run"
    argv = ["eval", "--task", "safe_grab", "--filter", "nominal", "--scenes", "1", "--videos", "1", "--out", str(out)]
    done = subprocess.run(
        [sys.executable, "-m", "mjx_hj.cli", *argv], capture_output=True, text=True, timeout=600,
        env={**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"},
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mjx-hj eval: error: "), done.stderr
    assert not out.exists()


def test_bench_dataset_bad_part_and_lanes_are_errors(capsys):
    line = error_line(capsys, ["bench", "dataset", "--parts", "render"], "bench dataset")
    assert "'render'" in line and "physics" in line and "labels" in line
    assert "--lanes=0" in error_line(capsys, ["bench", "dataset", "--lanes", "0"], "bench dataset")
