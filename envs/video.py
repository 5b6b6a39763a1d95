"""MP4 videos of rollouts: H.264 writing, side-by-side comparison, captions, filter markers.

Frames are uint8 ``[T, H, W, 3]`` arrays (as :mod:`mjx_hj.envs.render` makes them). The demo
video of a scene, nominal against filtered, is::

    nominal = rollout_frames(env, nominal_states, captions=text)
    filtered = rollout_frames(env, filtered_states, captions=text, intervened=intervened)
    write_mp4(side_by_side(nominal, filtered, ("nominal", "filtered")), "demo.mp4")

or, for one rollout, ``rollout_to_mp4(env, states, "rollout.mp4", captions=text)``.
"""

from __future__ import annotations

import functools
import math
import os
import threading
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
    return ImageFont.load_default(size=_default_size(height))


def _default_size(height: int) -> int:
    return max(10, round(height / 18))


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
    typeset = _typesetter(font_size if font_size else _default_size(height))  # default_font's
    step = typeset.step
    border = max(2, height // 40)
    out = stack.copy()
    max_text_width = width - 2 * border - 6
    for t in range(count):
        lines[t] = typeset.wrap(lines[t], max_text_width)
        if not (lines[t] or flags[t]):
            continue
        # Only the rows the band and its text reach are drawn; a flagged frame's border takes all.
        rows = height if flags[t] else min(height, (len(lines[t]) + 1) * step + border + 2)
        scale, offset, rectangles = _caption_map(typeset, lines[t], bool(flags[t]), border, rows, width, height)
        for r0, r1, c0, c1 in rectangles:
            # All views at once, in 16 bits: out = (x * scale + offset) >> 8 (see _fixed_point).
            region = out[t, :, r0:r1, c0:c1]
            mixed = np.multiply(region, scale[r0:r1, c0:c1], dtype=np.uint16)
            mixed += offset[r0:r1, c0:c1]
            np.right_shift(mixed, 8, out=region, casting="unsafe")
    return out if views else out[:, 0]


# The caption's per-pixel map x -> x * keep + colour is applied in 16-bit fixed point, 8 bits
# after the point: within 1 of the float blend, at half the bytes (and twice the lanes) of
# float32.
_ONE = 256
# Lines (per font size) whose wrapping, length and glyph mask a typesetter remembers; past
# this it starts afresh (a dataset build's captions repeat: steps, grasps, distances).
_CACHE_LINES = 4096
_typesetters = threading.local()


def _typesetter(size: int) -> _Typesetter:
    """This thread's typesetter for PIL's default font at ``size`` (fonts are not shared across threads)."""
    by_size = _typesetters.__dict__.setdefault("by_size", {})
    if size not in by_size:
        by_size[size] = _Typesetter(size)
    return by_size[size]


def _forget_typesetters() -> None:
    """Drop this thread's typesetters and what they remember (benchmarks of cold captions)."""
    _typesetters.__dict__.clear()


class _Typesetter:
    """PIL's default font at one size, with what overlay_text measures and draws of each line
    remembered: its wrapping, its length and its glyphs' coverage. A line's glyphs, drawn at an
    integer position, are the same wherever they go, so they are drawn once and pasted."""

    def __init__(self, size: int):
        self.font = ImageFont.load_default(size=size)
        self.step = _line_height(self.font)
        self._measure = ImageDraw.Draw(Image.new("L", (1, 1)))
        self._wrapped: dict[tuple[str, float], list[str]] = {}
        self._lengths: dict[str, float] = {}
        self._glyphs: dict[str, tuple[Image.Image, int, int] | None] = {}
        self._red: dict[tuple[int, int, int], np.ndarray] = {}

    def _room(self, cache: dict) -> dict:
        if len(cache) >= _CACHE_LINES:
            cache.clear()
        return cache

    def wrap(self, lines: list[str], max_width: float) -> list[str]:
        """:func:`_wrap` of ``lines``, line by line."""
        out = []
        for line in lines:
            wrapped = self._wrapped.get((line, max_width))
            if wrapped is None:
                # A line that fits whole is kept whole (its word-prefixes are no longer than it),
                # unless it starts with a space (_wrap drops those).
                fits = not line.startswith(" ") and self.length(line) <= max_width
                wrapped = [line] if fits else _wrap([line], self.font, max_width)
                self._room(self._wrapped)[line, max_width] = wrapped
            out.extend(wrapped)
        return out

    def length(self, line: str) -> float:
        """``font.getlength`` of ``line`` (which ``ImageDraw.textlength`` on an "L" image is)."""
        length = self._lengths.get(line)
        if length is None:
            length = self._room(self._lengths)[line] = self.font.getlength(line)
        return length

    def text_length(self, line: str) -> float:
        """``ImageDraw.textlength`` of ``line`` on an "L" image (which refuses multiline text)."""
        return self._measure.textlength(line, font=self.font) if "\n" in line else self.length(line)

    def glyphs(self, line: str) -> tuple[Image.Image, int, int] | None:
        """(coverage, dx, dy): ``ImageDraw.text`` of ``line`` at (x, y) sets ``coverage`` (an
        "L" image, its box of non-zero pixels) at (x + dx, y + dy); None: it draws nothing."""
        if line in self._glyphs:
            return self._glyphs[line]
        pad = getattr(self.font, "size", 10) + 4
        while True:  # drawn with a margin around it, a wider one should a glyph reach its edge
            size = (math.ceil(self.length(line)) + 2 * pad, self.step + 2 * pad)
            scratch = Image.new("L", size, 0)
            ImageDraw.Draw(scratch).text((pad, pad), line, fill=255, font=self.font)
            box = scratch.getbbox()
            if box is None or (box[0] > 0 and box[1] > 0 and box[2] < size[0] and box[3] < size[1]):
                break
            pad *= 4
        glyphs = None if box is None else (scratch.crop(box), box[0] - pad, box[1] - pad)
        self._room(self._glyphs)[line] = glyphs
        return glyphs

    def red(self, width: int, height: int, border: int) -> np.ndarray:
        """Coverage uint8 [height, width] of a flagged frame's red border and "FILTER ACTIVE"."""
        key = (width, height, border)
        if key not in self._red:
            red = Image.new("L", (width, height), 0)
            draw_red = ImageDraw.Draw(red)
            draw_red.rectangle((0, 0, width - 1, height - 1), outline=255, width=border)
            draw_red.text((border + 2, height - self.step - border), FILTER_ACTIVE, fill=255, font=self.font)
            self._red[key] = np.asarray(red)
        return self._red[key]


def _caption_map(typeset: _Typesetter, lines: list[str], flagged: bool, border: int, rows: int, width: int,
                 height: int) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, int, int]]]:
    """One frame's caption as a per-pixel map ``x -> (x * scale + offset) >> 8`` (uint16
    [r, c, 3] each) of its top-left ``r x c`` pixels, and rectangles (r0, r1, c0, c1) within
    them that hold every pixel it changes. Its layers, blended in order: the translucent band
    (black), the text (white), then (flagged) the red border and line; each is ``x -> x (1 - a)
    + colour a`` for coverage ``a``, so together ``x -> x prod(1 - a) + composited colour``."""
    band, text = Image.new("L", (width, rows), 0), Image.new("L", (width, rows), 0)
    draw_band = ImageDraw.Draw(band)
    if lines:
        text_width = max(typeset.text_length(line) for line in lines)
        draw_band.rectangle((0, 0, text_width + 2 * border + 4, len(lines) * typeset.step + border + 2), fill=140)
    if flagged:
        draw_band.rectangle((0, height - typeset.step - border - 2,
                             typeset.text_length(FILTER_ACTIVE) + 2 * border + 4, height), fill=140)
    for i, line in enumerate(lines):
        glyphs = typeset.glyphs(line)
        if glyphs is not None:  # as ImageDraw.text((border + 2, border + i * step), line) draws it
            coverage, dx, dy = glyphs
            x, y = border + 2 + dx, border + i * typeset.step + dy
            text.paste(255, (x, y, x + coverage.width, y + coverage.height), coverage)
    band_a, text_a = np.asarray(band), np.asarray(text)
    red_a = typeset.red(width, height, border)[:rows] if flagged else None
    covered = band_a | text_a if red_a is None else band_a | text_a | red_a
    reach_rows, reach_cols = np.flatnonzero(covered.any(1)), np.flatnonzero(covered.any(0))
    if not reach_rows.size:
        return np.zeros((0, 0, 3), np.uint16), np.zeros((0, 0, 3), np.uint16), []
    r, c = int(reach_rows[-1]) + 1, int(reach_cols[-1]) + 1
    band_a, text_a = band_a[:r, :c], text_a[:r, :c]
    if red_a is None:  # the band and the text: tabulated (see _blend_tables)
        index = (band_a.astype(np.uint16) << 8) | text_a
        scale, offset = (_channels(np.take(table, index)) for table in _blend_tables())
        return scale, offset, [(0, r, 0, c)]
    red_a = red_a[:r, :c] / np.float32(255)
    keep = (1.0 - band_a / np.float32(255)) * (1.0 - text_a / np.float32(255)) * (1.0 - red_a)
    colour = (text_a * (1.0 - red_a))[..., None] + red_a[..., None] * np.asarray(_RED, np.float32)
    scale, offset = _fixed_point(_channels(keep), colour)
    return scale, offset, _rectangles(covered[:r, :c] > 0)


def _fixed_point(keep: np.ndarray, colour: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x -> x keep + colour`` (float) as ``x -> (x scale + offset) >> 8`` (uint16), rounded to
    nearest (the + 128 is folded into ``offset``); at most 255 x 256 + 255 for x <= 255, so the
    sum stays within 16 bits (and the result within 0..255)."""
    scale = np.rint(keep * _ONE)
    offset = np.minimum(np.rint(colour * _ONE) + _ONE // 2, 255 * _ONE + _ONE - 1 - 255 * scale)
    return scale.astype(np.uint16), offset.astype(np.uint16)


@functools.cache
def _blend_tables() -> tuple[np.ndarray, np.ndarray]:
    """(scale, offset) uint16 [256 * 256] of the band and the text alone, at ``256 band + text``
    (their coverage): ``x -> x (1 - band / 255) (1 - text / 255) + 255 (text / 255)``."""
    band = np.arange(256, dtype=np.float32)[:, None] / np.float32(255)
    text = np.arange(256, dtype=np.float32)[None, :] / np.float32(255)
    scale, offset = _fixed_point((1.0 - band) * (1.0 - text), np.broadcast_to(255 * text, (256, 256)))
    return scale.reshape(-1), offset.reshape(-1)


def _channels(values: np.ndarray) -> np.ndarray:
    """[r, c] -> [r, c, 3], each value for the 3 channels of its pixel (a contiguous copy: a
    stride-0 channel axis would make every view's blend run 3 pixels at a time)."""
    out = np.empty(values.shape + (3,), values.dtype)
    out[..., 0] = out[..., 1] = out[..., 2] = values
    return out


def _rectangles(covered: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Rectangles (r0, r1, c0, c1) holding every True of ``covered`` (bool [rows, cols]) and
    few False: rows alike are taken together, and each group's runs of columns apart (a
    flagged frame's border is two thin strips down its sides)."""
    rows = covered.shape[0]
    packed = np.packbits(covered, axis=1)
    starts = np.flatnonzero(np.concatenate([[True], np.any(packed[1:] != packed[:-1], axis=1)]))
    out = []
    for r0, r1 in zip(starts, [*starts[1:], rows]):
        edges = np.flatnonzero(np.diff(covered[r0], prepend=False, append=False))
        out.extend((int(r0), int(r1), int(c0), int(c1)) for c0, c1 in zip(edges[::2], edges[1::2]))
    return out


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
