"""Camera views of batches of task states (envs/views.py) and the arm-in-frame check.

States are built on the CPU (arm postures from the tasks' IK law in ``mujoco.MjData``), so no
MJX function is compiled; one pool of two workers serves the module and is shut down at its end.
"""

import mjx_hj  # noqa: F401  (XLA flags and MUJOCO_GL before jax/mujoco)

import json
import os

import mujoco
import numpy as np
import pytest

import mjx_hj.cli
import mjx_hj.envs as envs_lib
from mjx_hj.dataset.reader import read_video
from mjx_hj.envs import render, views

SIZE = 32
CAMERAS = (render.AGENT_VIEW, render.WRIST_VIEW, render.BIRD_VIEW)
BATCH = 4
ARM_SAMPLES = 60  # reachable postures per task for the arm-in-frame check


@pytest.fixture(scope="module")
def env():
    return envs_lib.make("safe_grab")


@pytest.fixture(scope="module")
def states(env) -> list[mujoco.MjData]:
    """BATCH single states: the arm at different reachable postures, fingers apart."""
    out = []
    for qpos in views.reachable_states(env, BATCH, seed=3).qpos:
        data = mujoco.MjData(env.mj_model)
        data.qpos[:] = qpos
        mujoco.mj_forward(env.mj_model, data)
        out.append(data)
    return out


@pytest.fixture(scope="module")
def pool(env):
    """Two worker processes for the whole module; after it, they must be gone."""
    with views.ViewPool(env, CAMERAS, SIZE, SIZE, workers=2) as view_pool:
        processes = list(view_pool._workers.processes)
        yield view_pool
    assert view_pool.closed
    assert all(process.poll() is not None for process in processes), "workers left running"


def test_pool_renders_uint8_views_equal_to_in_process_and_reuses_workers(env, states, pool):
    pids = [process.pid for process in pool._workers.processes]
    images = pool.render(states)
    assert images.shape == (BATCH, len(CAMERAS), SIZE, SIZE, 3) and images.dtype == np.uint8
    local = views.render_views(env, states, CAMERAS, SIZE, SIZE, workers=0)
    np.testing.assert_array_equal(images, local)  # same state, same bytes: 2 workers vs none
    np.testing.assert_array_equal(pool.render(states[::-1]), images[::-1])  # other chunking
    assert [process.pid for process in pool._workers.processes] == pids  # the same workers
    assert all(process.poll() is None for process in pool._workers.processes)


def test_a_batch_larger_than_the_shared_buffer_renders_in_rounds(env, states, pool, monkeypatch):
    whole = pool.render(states)
    frame_bytes = len(CAMERAS) * SIZE * SIZE * 3
    monkeypatch.setattr(views, "MAX_BUFFER_BYTES", 3 * frame_bytes // 2)  # one state a round
    assert views.buffer_states(frame_bytes) == 1
    np.testing.assert_array_equal(pool.render(states), whole)


def test_views_differ_between_cameras_and_between_states(states, pool):
    images = pool.render(states).astype(int)
    for i in range(BATCH):
        assert images[i].std() > 10  # not blank
        for a in range(len(CAMERAS)):
            for b in range(a):
                assert np.abs(images[i, a] - images[i, b]).mean() > 5.0
    for v in range(len(CAMERAS)):  # every camera sees the arm move (the wrist view rides on it)
        assert min(np.abs(images[i, v] - images[0, v]).mean() for i in range(1, BATCH)) > 0.5


def test_unknown_cameras_and_wrong_states_get_clear_errors(env, states, pool):
    with pytest.raises(ValueError, match=r"unknown camera 'eyeview'.*'agentview'.*'wristview'"):
        views.ViewPool(env, (render.AGENT_VIEW, "eyeview"), SIZE, SIZE, workers=2)
    with pytest.raises(ValueError, match="one state"):
        pool.render(states[0])
    other = envs_lib.make("stack_blocks_3").mj_model  # another scene: other nq
    wrong = [mujoco.MjData(other) for _ in range(2)]
    with pytest.raises(ValueError, match=r"qpos has shape \(2, \d+\); the model needs"):
        pool.render(wrong)
    with pytest.raises(ValueError, match="workers=-1"):
        views.ViewPool(env, CAMERAS, SIZE, SIZE, workers=-1)
    assert not pool.closed  # a bad input is refused before any worker sees it


def test_a_dead_worker_fails_the_call_and_the_pool_reaps_every_worker(env, states):
    pool = views.ViewPool(env, (render.AGENT_VIEW,), SIZE, SIZE, workers=1)
    process = pool._workers.processes[0]
    process.kill()
    process.wait()
    with pytest.raises(views.ViewWorkerError, match="exited"):
        pool.render(states)
    assert pool.closed and process.poll() is not None
    with pytest.raises(ValueError, match="closed"):
        pool.render(states)


def test_a_niced_pool_runs_its_workers_at_the_lower_priority_with_the_same_images(env, states, pool):
    """``niceness`` (a dataset build's workers yield the CPU to its physics driver) lowers the
    workers' priority and nothing else; out-of-range values are refused."""
    with views.ViewPool(env, CAMERAS, SIZE, SIZE, workers=1, niceness=7) as niced:
        worker = niced._workers.processes[0].pid
        assert os.getpriority(os.PRIO_PROCESS, worker) == min(19, os.getpriority(os.PRIO_PROCESS, 0) + 7)
        assert np.array_equal(niced.render(states), pool.render(states))
    with pytest.raises(ValueError, match="niceness"):
        views.ViewPool(env, CAMERAS, SIZE, SIZE, workers=1, niceness=25)


def _video_paths(root, tag):
    return ([root / f"{tag}_{c}.mp4" for c in CAMERAS], [root / f"{tag}_{c}_d.mp4" for c in CAMERAS])


def test_video_jobs_in_workers_write_the_bytes_of_this_process(env, states, pool, tmp_path):
    """Two trajectories' videos (raw and captioned) rendered and encoded in the pool's workers
    while this process goes on are byte for byte those written here (workers 0)."""
    captions = [[f"step {t}"] for t in range(BATCH)]
    reported = []
    for tag in ("a", "b"):
        raw, diagnostic = _video_paths(tmp_path / "pool", tag)
        reported += pool.submit_videos(states if tag == "a" else states[::-1], raw, 10, diagnostic,
                                       captions, tag=tag)
    with pytest.raises(RuntimeError, match="in flight"):
        pool.render(states)  # the workers are busy with the videos
    reported += pool.finished_videos(wait=True)
    assert sorted(reported) == ["a", "b"] and pool.finished_videos() == []
    with views.ViewPool(env, CAMERAS, SIZE, SIZE, workers=0) as local:
        raw, diagnostic = _video_paths(tmp_path / "here", "a")
        assert local.submit_videos(states, raw, 10, diagnostic, captions, tag="a") == ["a"]
    for name in [p.name for p in sum(_video_paths(tmp_path / "here", "a"), [])]:
        assert (tmp_path / "pool" / name).read_bytes() == (tmp_path / "here" / name).read_bytes(), name
    clips = [read_video(p) for p in _video_paths(tmp_path / "pool", "a")[0]]
    assert all(len(c) == BATCH for c in clips)
    assert (tmp_path / "pool" / "a_agentview.mp4").read_bytes() != (tmp_path / "pool" / "b_agentview.mp4").read_bytes()
    with pytest.raises(ValueError, match="got 1 video paths for this pool's 3 cameras"):
        pool.submit_videos(states, raw[:1], 10)


def test_a_failed_video_job_names_its_tag_and_closes_the_pool(env, states, tmp_path):
    pool = views.ViewPool(env, (render.AGENT_VIEW,), SIZE, SIZE, workers=1)
    (tmp_path / "a_file").write_text("not a directory")
    pool.submit_videos(states, [tmp_path / "a_file" / "clip.mp4"], 10, tag="traj_7")
    with pytest.raises(views.ViewWorkerError, match="video job 'traj_7'.*FileExistsError"):
        pool.finished_videos(wait=True)
    assert pool.closed


def test_every_task_scene_has_the_cameras():
    for task in envs_lib.TASK_NAMES:
        assert sorted(render.camera_names(envs_lib.make(task).mj_model)) == sorted(render.CAMERAS)
    assert set(render.FILTER_VIEWS) <= set(render.CAMERAS)


def test_projection_matches_the_rendered_image(env, states):
    """The target block's centre projects onto a pixel the renderer fills with the block."""
    model, data = env.mj_model, states[0]
    block = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "target_block_g")
    renderer = mujoco.Renderer(model, 96, 128)
    try:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera=render.AGENT_VIEW)
        segments = renderer.render()
    finally:
        renderer.close()
    ((x, y),), depth = views.project_points(model, data, render.AGENT_VIEW,
                                         data.geom_xpos[[block]], 96, 128)
    assert depth[0] > 0
    ys, xs = np.nonzero(segments[..., 0] == block)
    assert abs(xs.mean() + 0.5 - x) < 1.5 and abs(ys.mean() + 0.5 - y) < 1.5


@pytest.mark.parametrize("task", envs_lib.TASK_NAMES)
def test_agent_view_keeps_the_whole_arm_in_frame_over_the_workspace(task):
    env = envs_lib.make(task)
    model = env.mj_model
    reach = views.reachable_states(env, ARM_SAMPLES, seed=0)
    assert reach.tried < 2 * ARM_SAMPLES  # most of the box is within the arm's reach
    workspace = views.tcp_workspace(env)
    assert np.all((reach.targets >= workspace.low) & (reach.targets <= workspace.high))
    data = mujoco.MjData(model)
    fractions = []
    for qpos in reach.qpos:
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        fractions.append(views.arm_in_view(model, data, render.AGENT_VIEW))
    assert min(fractions) == 1.0, f"arm out of frame in {np.mean(np.less(fractions, 1)):.0%}"
    # The check can fail: a 10-degree view of the same posture leaves most of the arm out.
    agent = render.camera_id(model, render.AGENT_VIEW)
    fovy = model.cam_fovy[agent]
    model.cam_fovy[agent] = 10.0
    try:
        assert views.arm_in_view(model, data, render.AGENT_VIEW) < 0.5
    finally:
        model.cam_fovy[agent] = fovy


def test_bench_render_json_and_bad_views(capsys):
    argv = ["bench", "render", "--size", "16", "--batch", "2", "--workers", "0", "--repeats", "1",
            "--json"]
    assert mjx_hj.cli.main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames_per_call"] == 4 and result["frames_per_s"] > 0 and result["nonblank"]
    assert result["workers"] == 0 and result["gl_backend"] and result["hardware"]["cpu_count"] >= 1
    assert mjx_hj.cli.main(["bench", "render", "--views", "agentview,eyeview"]) == 2
    error = capsys.readouterr().err
    assert "mjx-hj bench render: error:" in error and "'eyeview'" in error and "wristview" in error
