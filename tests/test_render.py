"""Rendering of MJX states, MP4 helpers and ``mjx-hj bench env`` (GL backend choice: test_gl.py).

The scene is a small MJCF of its own (floor, a block, a hinged arm with a hand) carrying the
two camera names every task scene has: ``agentview`` (fixed, third person) and
``wristview`` (on the hand body).
"""

import mjx_hj  # noqa: F401  (XLA flags and MUJOCO_GL before jax/mujoco)

import json

import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import mjx_hj.cli
from mjx_hj.envs import cli as envs_cli
from mjx_hj.envs import render, video
from mjx_hj.envs.base import State
from mjx_hj.envs.toy import DriftingBoat

SCENE_XML = """
<mujoco model="hinge_arm">
  <option timestep="0.01"/>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="block" type="box" pos="0.3 0.1 0.05" size="0.05 0.05 0.05" rgba="1 0 0 1"/>
    <camera name="agentview" pos="1.2 0 0.8" xyaxes="0 1 0 -0.55 0 0.83"/>
    <body name="arm" pos="0 0 0.3">
      <joint name="yaw" type="hinge" axis="0 0 1" damping="0.5"/>
      <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.03" rgba="0.2 0.4 1 1" mass="1"/>
      <body name="hand" pos="0.4 0 0">
        <geom type="sphere" size="0.04" rgba="0.1 0.9 0.1 1" mass="0.2"/>
        <camera name="wristview" pos="0 0 -0.05" xyaxes="0 -1 0 1 0 0" fovy="75"/>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="yaw" gear="2"/></actuator>
</mujoco>
"""
HEIGHT, WIDTH = 96, 128  # non-square: a transposed image would have the wrong shape
ROLLOUT_YAWS = np.linspace(0.0, 1.0, 12)[:, None] * np.array([-1.2, 1.2])  # [T=12, N=2]


class HingeArmScene:
    """What rollout videos need of an MJX task env: ``mj_model`` (and its mjx.Model)."""

    def __init__(self) -> None:
        self.mj_model = mujoco.MjModel.from_xml_string(SCENE_XML)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.data = mjx.make_data(self.mjx_model)

        def build(yaws: jax.Array) -> mjx.Data:
            batched = jax.tree_util.tree_map(
                lambda leaf: jnp.broadcast_to(leaf, yaws.shape + leaf.shape), self.data)
            return batched.replace(qpos=yaws[..., None])

        self._build = jax.jit(build)  # one compile per shape of yaws

    def states(self, yaws) -> mjx.Data:
        """mjx.Data with leading axes ``yaws.shape`` and hinge angles ``yaws``."""
        return self._build(jnp.asarray(yaws, jnp.float32))

    def state(self, yaw: float) -> mjx.Data:
        return self.data.replace(qpos=jnp.array([yaw], jnp.float32))


@pytest.fixture(scope="module")
def env() -> HingeArmScene:
    return HingeArmScene()


@pytest.fixture(scope="module")
def renderer():
    with render.StateRenderer() as state_renderer:
        yield state_renderer


@pytest.fixture(scope="module")
def rollout(env: HingeArmScene) -> State:
    """A batched rollout as a State with leaves [T=12, N=2, ...]: the arms swing apart."""
    zeros = jnp.zeros((12, 2))
    return State(data=env.states(ROLLOUT_YAWS), obs=zeros[..., None], h=zeros, done=zeros)


class SubsteppedBoat(DriftingBoat):
    """The toy env claiming 3 physics substeps per control step (as MJX tasks have)."""

    physics_substeps = 3


# ---- rendering -----------------------------------------------------------------------------

def test_agent_and_wrist_views_are_nonblank_images_of_the_requested_size(env, renderer):
    data = env.state(0.3)
    agent = renderer.render(env.mj_model, data, "agentview", HEIGHT, WIDTH)
    wrist = renderer.render(env.mj_model, data, "wristview", HEIGHT, WIDTH)
    for image in (agent, wrist):
        assert image.shape == (HEIGHT, WIDTH, 3) and image.dtype == np.uint8
        assert image.std() > 10.0  # not one flat colour
        assert len(np.unique(image.reshape(-1, 3), axis=0)) > 20
    assert np.abs(agent.astype(int) - wrist).mean() > 10.0  # two different viewpoints


def test_batch_renders_one_image_per_state_matching_single_renders(env, renderer):
    batch = env.states([-1.0, 0.0, 1.2])
    images = renderer.render(env.mj_model, batch, "agentview", HEIGHT, WIDTH)
    assert images.shape == (3, HEIGHT, WIDTH, 3) and images.dtype == np.uint8
    for i in range(3):
        for j in range(i):
            assert np.abs(images[i].astype(int) - images[j]).mean() > 1.0
    single = render.render(env.mj_model, env.state(0.0), "agentview", HEIGHT, WIDTH)
    np.testing.assert_array_equal(single, images[1])
    # The wrist camera rides on the hand: its view changes with the hinge angle too.
    wrist = renderer.render(env.mj_model, batch, "wristview", HEIGHT, WIDTH)
    assert np.abs(wrist[0].astype(int) - wrist[2]).mean() > 1.0


def test_unknown_camera_lists_the_models_cameras(env, renderer):
    data = env.state(0.0)
    with pytest.raises(ValueError, match=r"'frontview'.*\['agentview', 'wristview'\]"):
        renderer.render(env.mj_model, data, "frontview", HEIGHT, WIDTH)
    with pytest.raises(ValueError, match="out of range"):
        renderer.render(env.mj_model, data, 5, HEIGHT, WIDTH)


def test_render_rollout_time_axis_and_env_index(env, renderer, rollout):
    frames = render.render_rollout(env.mj_model, rollout.data, "agentview", HEIGHT, WIDTH,
                                   env_index=1, renderer=renderer)
    assert frames.shape == (12, HEIGHT, WIDTH, 3)
    assert np.abs(frames[0].astype(int) - frames[-1]).mean() > 0.5  # the arm moved
    with pytest.raises(ValueError, match=r"\[T, N, nq\]"):
        render.render_rollout(env.mj_model, rollout.data, renderer=renderer)  # no env_index
    with pytest.raises(ValueError, match="time axis"):
        render.render_rollout(env.mj_model, env.state(0.0), renderer=renderer)
    as_list = [env.states(ROLLOUT_YAWS[t]) for t in (0, 11)]  # batched states, one per step
    np.testing.assert_array_equal(
        render.render_rollout(env.mj_model, as_list, "agentview", HEIGHT, WIDTH, env_index=1,
                              renderer=renderer), frames[[0, 11]])


# ---- video ---------------------------------------------------------------------------------

def _read_mp4(path):
    reader = imageio.get_reader(path, format="FFMPEG")
    try:
        return np.stack([frame for frame in reader.iter_data()]), reader.get_meta_data()
    finally:
        reader.close()


def test_mp4_round_trip_and_even_size(tmp_path):
    rng = np.random.default_rng(0)
    frames = np.repeat(rng.integers(0, 256, (5, 1, 1, 3), dtype=np.uint8), HEIGHT, 1)
    frames = np.repeat(frames, WIDTH, 2)  # five flat colours
    path = video.write_mp4(frames, tmp_path / "clip.mp4", fps=20)
    read, meta = _read_mp4(path)
    assert read.shape == (5, HEIGHT, WIDTH, 3)
    assert meta["fps"] == 20 and "h264" in meta["codec"]
    assert np.abs(read.astype(int) - frames).mean() < 8.0  # lossy, but the same pictures
    odd = video.write_mp4(frames[:, :HEIGHT - 1, :WIDTH - 1], tmp_path / "odd.mp4")
    assert _read_mp4(odd)[0].shape == (5, HEIGHT, WIDTH, 3)
    with pytest.raises(ValueError, match=r"\[T, H, W, 3\]"):
        video.write_mp4(frames[0], tmp_path / "bad.mp4")


def test_side_by_side_pads_time_and_height_and_adds_labels():
    left = np.full((4, HEIGHT, WIDTH, 3), 50, np.uint8)
    right = np.full((6, HEIGHT - 10, 64, 3), 200, np.uint8)
    plain = video.side_by_side(left, right, gap=4)
    assert plain.shape == (6, HEIGHT, WIDTH + 4 + 64, 3)
    np.testing.assert_array_equal(plain[5, :, :WIDTH], left[-1])  # shorter video holds
    labelled = video.side_by_side(left, right, ("nominal", "filtered"))
    banner = labelled.shape[1] - HEIGHT
    assert labelled.shape[0] == 6 and labelled.shape[2] == WIDTH + 4 + 64 and banner > 8
    assert labelled[0, :banner, :WIDTH].max() > 200  # white label text on black
    with pytest.raises(ValueError, match="labels"):
        video.side_by_side(left, right, ("only one",))


def test_overlay_text_marks_filter_steps_with_a_red_border():
    frames = np.full((3, HEIGHT, WIDTH, 3), 128, np.uint8)
    out = video.overlay_text(frames, "avoid the milk box", intervened=[False, True, False])
    assert out.shape == frames.shape and out.dtype == np.uint8
    assert not np.array_equal(out[0], frames[0])  # the caption was drawn
    corner = out[:, HEIGHT - 1, WIDTH - 1].astype(int)
    assert corner[1, 0] > 200 and corner[1, 1] < 80  # red border on the filtered step
    np.testing.assert_array_equal(corner[0], [128, 128, 128])
    np.testing.assert_array_equal(out[0], out[2])
    with pytest.raises(ValueError, match="captions for 3 frames"):
        video.overlay_text(frames, ["a", "b"])


def test_overlay_text_on_views_draws_each_caption_once_for_all_views():
    """[T, V, H, W, 3]: each view gets exactly what overlaying it alone gives; the text is
    white on a darkened band at the top-left, and the rest of the frame is untouched."""
    rng = np.random.default_rng(0)
    views = rng.integers(60, 200, size=(2, 3, HEIGHT, WIDTH, 3), dtype=np.uint8)
    captions = [["step 0", "grasp: none"], ["step 1", "FAILURE"]]
    out = video.overlay_text(views, captions, intervened=[False, True])
    assert out.shape == views.shape
    for v in range(3):
        np.testing.assert_array_equal(out[:, v], video.overlay_text(views[:, v], captions, intervened=[False, True]))
    band = out[0, :, :8, :20].astype(int) - views[0, :, :8, :20]
    assert (band <= 0).mean() > 0.5 and out[0, :, :20, :40].max() > 240  # darkened, white text
    np.testing.assert_array_equal(out[0, :, HEIGHT // 2:], views[0, :, HEIGHT // 2:])


def test_overlay_text_blends_band_text_and_border_by_their_opacity():
    """On a flat colour: the band darkens by its opacity (140/255 toward black) to within 1,
    the text is white, pixels away from the caption keep their colour, and a filtered step's
    border is the filter red."""
    colour = np.array([200, 100, 51])
    views = np.broadcast_to(colour.astype(np.uint8), (2, 2, HEIGHT, WIDTH, 3)).copy()
    out = video.overlay_text(views, ["grasp: none", "*milk box: 12.3 cm"], intervened=[False, True]).astype(int)
    band = colour * (1 - 140 / 255)
    assert np.abs(out[0, :, 0, 0] - band).max() <= 1  # the band's top-left corner, left of the text
    assert (out[0, :, :30, :60].min(axis=-1) >= 240).any()  # the text's core: white on every channel
    np.testing.assert_array_equal(out[0, :, HEIGHT // 2:], views[0, :, HEIGHT // 2:])  # below the band
    np.testing.assert_array_equal(out[:, :, HEIGHT // 2, WIDTH - 20], views[:, :, HEIGHT // 2, WIDTH - 20])
    for row, col in ((0, 0), (HEIGHT - 1, WIDTH - 1), (HEIGHT // 2, 0)):
        assert np.abs(out[1, :, row, col] - np.array(video._RED)).max() <= 1  # the red border on the filtered step
    np.testing.assert_array_equal(out[:, 0], out[:, 1])  # the views alike


def test_rollout_to_mp4_for_an_mjx_env(env, rollout, tmp_path):
    intervened = np.arange(12) % 3 == 0
    path = video.rollout_to_mp4(env, rollout, tmp_path / "rollout.mp4", camera="wristview",
                                captions="avoid the black book", intervened=intervened,
                                height=HEIGHT, width=WIDTH, env_index=0)
    read, _ = _read_mp4(path)
    assert read.shape == (12, HEIGHT, WIDTH, 3)
    bottom = read[:, -2:, WIDTH // 2].astype(int).mean(axis=1)  # [T, 3], bottom-edge colour
    assert bottom[0, 0] - bottom[0, 1] > 100  # step 0 intervened: red border
    assert abs(bottom[1, 0] - bottom[1, 1]) < 40  # step 1 did not: grey floor
    with pytest.raises(ValueError, match="no mj_model"):
        video.rollout_frames(envs_cli.make_task("toy"), rollout)


# ---- bench env -----------------------------------------------------------------------------

REQUIRED_KEYS = {"control_steps_per_s", "physics_steps_per_s", "compile_s", "backend", "device",
                 "batch", "steps", "task"}


def test_bench_env_json_on_the_toy_env(capsys):
    assert mjx_hj.cli.main(["bench", "env", "--task", "toy", "--batch", "4", "--steps", "5",
                            "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    result = json.loads(lines[0])
    assert REQUIRED_KEYS <= result.keys()
    assert (result["task"], result["batch"], result["steps"]) == ("toy", 4, 5)
    assert result["backend"] == jax.default_backend() and result["device"]
    assert result["control_steps_per_s"] > 0 and result["compile_s"] > 0
    assert result["physics_steps_per_s"] == result["control_steps_per_s"]  # no substeps
    assert result["peak_host_rss_mb"] > 10 and result["finite"]


def test_bench_env_counts_physics_substeps_and_rejects_unknown_tasks(capsys):
    result = envs_cli.bench_env(SubsteppedBoat(), "boat", batch=2, steps=3)
    assert result["physics_substeps"] == 3 and result["finite"]
    assert result["physics_steps_per_s"] == pytest.approx(3 * result["control_steps_per_s"],
                                                          rel=1e-3)
    assert mjx_hj.cli.main(["bench", "env", "--task", "no_such_task"]) == 2
    assert "no_such_task" in capsys.readouterr().err
