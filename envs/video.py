"""MP4 videos of rollouts: H.264 writing, side-by-side comparison, captions, filter markers.

Frames are uint8 ``[T, H, W, 3]`` arrays (as :mod:`mjx_hj.envs.render` makes them). The demo
video of a scene, nominal against filtered, is::

    nominal = rollout_frames(env, nominal_states, captions=text)
    filtered = rollout_frames(env, filtered_states, captions=text, intervened=intervened)
    write_mp4(side_by_side(nominal, filtered, ("nominal", "filtered")), "demo.mp4")

or, for one rollout, ``rollout_to_mp4(env, states, "rollout.mp4", captions=text)``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from typing import Any

import imageio.v2 as imageio
import jax
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from mjx_hj.envs import render as render_lib

# libx264 settings of every video. "veryfast" encodes 256 x 256 frames in half the time of the
# default "medium" for 2% more bytes; one thread makes the bytes independent of the host's core
# count, and view workers encoding side by side (a dataset build) keep each core busy anyway.
X264_PRESET = "veryfast"
X264_THREADS = 1
FILTER_ACTIVE = "FILTER ACTIVE"
_RED = (230, 30, 30)
_WHITE = (255, 255, 255)

Captions = str | Sequence[str | Sequence[str]] | None


def _check_frames(frames: np.ndarray, name: str = "frames") -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"{name} must be RGB video [T, H, W, 3], got shape {frames.shape}")
    if frames.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {frames.dtype}")
    return frames


def pad_to_even(frames: np.ndarray) -> np.ndarray:
    """Repeat the last row/column where H or W is odd: H.264 with yuv420p needs even sizes."""
    frames = _check_frames(frames)
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return frames


def write_mp4(
    frames: np.ndarray, path: str | os.PathLike, fps: float = 20, quality: int = 8
) -> str:
    """Write ``frames`` uint8 [T, H, W, 3] as an H.264 (libx264, yuv420p) MP4; returns the path.

    Odd heights or widths are padded by one repeated row/column (yuv420p needs even sizes).
    ``quality`` is imageio-ffmpeg's 0 (worst) to 10 (best).
    """
    frames = pad_to_even(frames)
    if len(frames) == 0:
        raise ValueError("no frames to write")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    path = os.fspath(path)
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    writer = imageio.get_writer(
        path, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p",
        quality=quality, macro_block_size=1, ffmpeg_log_level="error",
        ffmpeg_params=["-preset", X264_PRESET, "-threads", str(X264_THREADS)],
    )
    try:
        for frame in frames:
            writer.append_data(frame)
    finally:
        writer.close()
    return path


def write_camera_videos(
    frames: np.ndarray,
    paths: Sequence[str | os.PathLike],
    fps: float,
    diagnostic_paths: Sequence[str | os.PathLike] | None = None,
    captions: Captions | None = None,
) -> dict[str, float]:
    """Camera k's frames ``frames[:, k]`` (uint8 [T, V, H, W, 3]) to ``paths[k]``; with
    ``captions`` (one per frame), also the captioned frames to ``diagnostic_paths[k]``. The one
    writer of per-camera videos, in a process or in a view worker (``ViewPool.submit_videos``).
    Returns the seconds spent drawing captions (``draw_s``) and encoding (``encode_s``)."""
    frames = np.asarray(frames)
    if frames.ndim != 5 or frames.shape[1] != len(paths):
        raise ValueError(f"frames have shape {frames.shape}; expected [T, {len(paths)}, H, W, 3] "
                         f"for {len(paths)} video paths")
    if (captions is None) != (diagnostic_paths is None):
        raise ValueError("captions and diagnostic_paths come together (both or neither)")
    if diagnostic_paths is not None and len(diagnostic_paths) != len(paths):
        raise ValueError(f"got {len(diagnostic_paths)} diagnostic paths for {len(paths)} cameras")
    start = time.perf_counter()
    captioned = overlay_text(frames, captions) if captions is not None else None  # text drawn once for all
    drawn = time.perf_counter()
    for k, path in enumerate(paths):
        write_mp4(frames[:, k], path, fps=fps)
        if captioned is not None:
            write_mp4(captioned[:, k], diagnostic_paths[k], fps=fps)
    return {"draw_s": drawn - start, "encode_s": time.perf_counter() - drawn}


def default_font(height: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    """PIL's default font at a size readable on a frame ``height`` pixels tall."""
    return ImageFont.load_default(size=max(10, round(height / 18)))


def _line_height(font: ImageFont.ImageFont | ImageFont.FreeTypeFont) -> int:
    left, top, right, bottom = font.getbbox("Ag")
    return int(bottom) + 2


def _as_lines(caption: str | Sequence[str]) -> list[str]:
    if isinstance(caption, str):
        return caption.splitlines()
    return [str(line) for line in caption]


def _wrap(lines: list[str], font: ImageFont.ImageFont | ImageFont.FreeTypeFont,
          max_width: float) -> list[str]:
    """Break lines at spaces so that each fits in ``max_width`` pixels (long words stay whole)."""
    wrapped = []
    for line in lines:
        current = ""
        for word in line.split(" "):
            candidate = f"{current} {word}" if current else word
            if current and font.getlength(candidate) > max_width:
                wrapped.append(current)
                current = word
            else:
                current = candidate
        wrapped.append(current)
    return wrapped


def _per_frame(captions: Captions, count: int) -> list[list[str]]:
    """Captions for each of ``count`` frames: one caption for all, or one per frame."""
    if captions is None:
        return [[] for _ in range(count)]
    if isinstance(captions, str):
        return [_as_lines(captions) for _ in range(count)]
    if len(captions) != count:
        raise ValueError(f"got {len(captions)} captions for {count} frames: give one per frame")
    return [_as_lines(caption) for caption in captions]


def overlay_text(
    frames: np.ndarray,
    lines_per_frame: Captions,
    intervened: Sequence[bool] | np.ndarray | None = None,
    font_size: int | None = None,
) -> np.ndarray:
    """Frames with text drawn at their top-left over a dark band, one caption per frame.

    ``frames`` is uint8 [T, H, W, 3], or [T, V, H, W, 3]: V views of each instant, which get
    the same caption (drawn once, blended into every view). ``lines_per_frame`` holds, per
    frame, a string (newlines split it) or a list of lines; a single string is drawn on every
    frame. Where ``intervened[t]`` is true the frame gets a red border and a red "FILTER ACTIVE"
    line at its bottom (the filter overrode the nominal).
    """
    frames = np.asarray(frames)
    views = frames.ndim == 5
    _check_frames(frames[:, 0] if views else frames)
    stack = frames if views else frames[:, None]
    count, _, height, width, _ = stack.shape
    lines = _per_frame(lines_per_frame, count)
    flags = np.zeros(count, bool) if intervened is None else np.asarray(intervened, bool)
    flags = flags.reshape(-1)
    if flags.shape[0] != count:
        raise ValueError(f"got {flags.shape[0]} intervention flags for {count} frames")
    font = ImageFont.load_default(size=font_size) if font_size else default_font(height)
    step = _line_height(font)
    border = max(2, height // 40)
    out = stack.copy()
    max_text_width = width - 2 * border - 6
    for t in range(count):
        lines[t] = _wrap(lines[t], font, max_text_width)
        if not (lines[t] or flags[t]):
            continue
        # Only the rows the band and its text reach are drawn; a flagged frame's border takes all.
        rows = height if flags[t] else min(height, (len(lines[t]) + 1) * step + border + 2)
        layers = _caption_layers(lines[t], bool(flags[t]), font, step, border, rows, width, height)
        reach = np.flatnonzero(np.any([alpha > 0 for alpha, _ in layers], axis=(0, 1)))
        if not reach.size:
            continue
        cols = int(reach[-1]) + 1
        region = out[t, :, :rows, :cols].astype(np.float32)
        for alpha, colour in layers:
            a = alpha[:, :cols, None]
            region = region * (1.0 - a) + np.asarray(colour, np.float32) * a
        out[t, :, :rows, :cols] = np.clip(np.rint(region), 0, 255).astype(np.uint8)
    return out if views else out[:, 0]


def _caption_layers(lines: list[str], flagged: bool, font: ImageFont.ImageFont | ImageFont.FreeTypeFont,
                    step: int, border: int, rows: int, width: int, height: int) -> list[tuple[np.ndarray, tuple]]:
    """One frame's caption as (coverage [rows, width] in 0..1, colour) layers, blended in order:
    the translucent band, the white text, then (flagged) the red border and line."""
    band, text = Image.new("L", (width, rows), 0), Image.new("L", (width, rows), 0)
    draw_band, draw_text = ImageDraw.Draw(band), ImageDraw.Draw(text)
    if lines:
        text_width = max(draw_band.textlength(line, font=font) for line in lines)
        draw_band.rectangle((0, 0, text_width + 2 * border + 4, len(lines) * step + border + 2), fill=140)
    if flagged:
        draw_band.rectangle((0, height - step - border - 2,
                             draw_band.textlength(FILTER_ACTIVE, font=font) + 2 * border + 4, height), fill=140)
    for i, line in enumerate(lines):
        draw_text.text((border + 2, border + i * step), line, fill=255, font=font)
    layers = [(np.asarray(band, np.float32) / 255.0, (0, 0, 0)), (np.asarray(text, np.float32) / 255.0, _WHITE)]
    if flagged:
        red = Image.new("L", (width, rows), 0)
        draw_red = ImageDraw.Draw(red)
        draw_red.rectangle((0, 0, width - 1, height - 1), outline=255, width=border)
        draw_red.text((border + 2, height - step - border), FILTER_ACTIVE, fill=255, font=font)
        layers.append((np.asarray(red, np.float32) / 255.0, _RED))
    return layers


def _pad_video(frames: np.ndarray, count: int, height: int) -> np.ndarray:
    """Hold the last frame up to ``count`` frames; pad rows with black up to ``height``."""
    if len(frames) < count:
        frames = np.concatenate([frames, np.repeat(frames[-1:], count - len(frames), 0)])
    if frames.shape[1] < height:
        frames = np.pad(frames, ((0, 0), (0, height - frames.shape[1]), (0, 0), (0, 0)))
    return frames


def side_by_side(
    frames_left: np.ndarray,
    frames_right: np.ndarray,
    labels: Sequence[str] | None = None,
    gap: int = 4,
) -> np.ndarray:
    """Two videos next to each other, ``[T, H + banner, W_left + gap + W_right, 3]``.

    The shorter video holds its last frame (episodes can end at different steps), the
    shorter frame is padded with black; ``labels`` (left, right) go in a banner on top.
    """
    left = _check_frames(frames_left, "frames_left")
    right = _check_frames(frames_right, "frames_right")
    if len(left) == 0 or len(right) == 0:
        raise ValueError("both videos need at least one frame")
    if gap < 0:
        raise ValueError(f"gap must be >= 0, got {gap}")
    count, height = max(len(left), len(right)), max(left.shape[1], right.shape[1])
    left, right = _pad_video(left, count, height), _pad_video(right, count, height)
    separator = np.zeros((count, height, gap, 3), np.uint8)
    video = np.concatenate([left, separator, right], axis=2)
    if labels is None:
        return video
    if len(labels) != 2:
        raise ValueError(f"labels must be (left, right), got {list(labels)}")
    font = default_font(height)
    banner_height = _line_height(font) + 6
    banner = Image.new("RGB", (video.shape[2], banner_height), (0, 0, 0))
    draw = ImageDraw.Draw(banner)
    for label, x0, x1 in ((labels[0], 0, left.shape[2]),
                          (labels[1], left.shape[2] + gap, video.shape[2])):
        x = x0 + max(0.0, (x1 - x0 - draw.textlength(label, font=font)) / 2)
        draw.text((x, 3), label, fill=_WHITE, font=font)
    banner_frames = np.broadcast_to(np.asarray(banner), (count,) + np.asarray(banner).shape)
    return np.concatenate([banner_frames, video], axis=1)


def _physics(state: Any) -> Any:
    """An env State's mjx.Data: MJX tasks keep it under ``data["physics"]``."""
    data = getattr(state, "data", state)
    return data["physics"] if isinstance(data, dict) and "physics" in data else data


def _rollout_data(states_over_time: Any) -> Any:
    """The mjx.Data of env states with a leading time axis, or of a list of env states."""
    if isinstance(states_over_time, (list, tuple)):
        return [_physics(state) for state in states_over_time]
    return _physics(states_over_time)


def rollout_frames(
    env: Any,
    states_over_time: Any,
    camera: str = render_lib.AGENT_VIEW,
    captions: Captions = None,
    intervened: Sequence[bool] | np.ndarray | None = None,
    height: int = 224,
    width: int = 224,
    env_index: int | None = None,
    show_step: bool = True,
    renderer: render_lib.StateRenderer | None = None,
) -> np.ndarray:
    """Rendered and captioned frames ``[T, H, W, 3]`` of an MJX task env's rollout.

    ``env.mj_model`` is the ``mujoco.MjModel``; ``states_over_time`` is a State whose
    ``.data`` is an mjx.Data with a leading time axis (``[T, N, ...]`` with ``env_index``),
    or a list of States. Captions (e.g. the constraint text) come first, then "step t"
    when ``show_step``; ``intervened`` marks the steps where the filter acted.
    """
    model = env.mj_model
    if model is None:
        raise ValueError(
            f"{type(env).__name__} has no mj_model: rollout videos need an MJX task env"
        )
    frames = render_lib.render_rollout(
        model, _rollout_data(states_over_time), camera, height, width,
        env_index=env_index, renderer=renderer,
    )
    lines = _per_frame(captions, len(frames))
    if show_step:
        lines = [caption + [f"step {t}"] for t, caption in enumerate(lines)]
    if intervened is not None:
        intervened = np.asarray(jax.device_get(intervened), bool)
        if env_index is not None and intervened.ndim == 2:
            intervened = intervened[:, env_index]
    return overlay_text(frames, lines, intervened)


def rollout_to_mp4(
    env: Any,
    states_over_time: Any,
    path: str | os.PathLike,
    camera: str = render_lib.AGENT_VIEW,
    captions: Captions = None,
    intervened: Sequence[bool] | np.ndarray | None = None,
    fps: float = 20,
    height: int = 224,
    width: int = 224,
    env_index: int | None = None,
    show_step: bool = True,
) -> str:
    """Render a rollout of an MJX task env to an MP4 (see :func:`rollout_frames`); returns the path.

    ``fps`` defaults to 20, the tasks' control rate, so the video plays in real time.
    """
    frames = rollout_frames(env, states_over_time, camera, captions, intervened,
                            height, width, env_index, show_step)
    return write_mp4(frames, path, fps=fps)
