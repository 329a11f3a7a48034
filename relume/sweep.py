"""A light circling the object, as a video (``relume sweep``).

The light moves on a circle of constant elevation, azimuth 0 to 360 degrees (METHOD.md,
"Output and relighting": point lights; the direction convention of the README: x to the image
right, y to the image top, z towards the camera). Each frame is one or more relit images side
by side, each a labelled panel, sRGB-encoded to 8 bits. Everything here is a pure function of
its inputs: the same models and directions give the same frames, and the same frames the same
video bytes.

Usage::

    directions = circle_directions(30.0, 120)
    frames = render_sweep({"superres": model, "linear": fit(field, "linear")}, directions)
    write_video(frames, "sweep.mp4", fps=30)
    write_gif(frames, "sweep.gif")
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import numpy as np

from relume.color import to_srgb8

#: Frames per second of the MP4 (120 frames: one turn in 4 s).
VIDEO_FPS = 30
#: x264's constant rate factor: 18 is visually lossless for these renderings.
VIDEO_CRF = 18
#: The GIF preview: at most this wide (frames are shrunk) and this many frames (every k-th).
GIF_MAX_WIDTH = 480
GIF_MAX_FRAMES = 60
#: Frames the GIF's one palette is made from.
GIF_PALETTE_SAMPLES = 8
#: Panel labels: text height as a share of the panel height, and its smallest size in pixels.
LABEL_HEIGHT_SHARE = 0.07
LABEL_MIN_PX = 9


def circle_directions(elevation_deg: float, frames: int) -> np.ndarray:
    """Unit directions on the circle of constant elevation, azimuth from 0 (``+x``) towards
    ``+y`` in ``frames`` equal steps, 360 degrees excluded so that the video loops.

    Parameters
    ----------
    elevation_deg : float
        Angle above the horizon, in (0, 90] degrees.
    frames : int
        Number of directions (at least 2).

    Returns
    -------
    ndarray, shape (frames, 3), float64
    """
    if not (math.isfinite(elevation_deg) and 0.0 < elevation_deg <= 90.0):
        raise ValueError(f"elevation must be in (0, 90] degrees, got {elevation_deg}")
    if frames < 2:
        raise ValueError(f"a sweep needs at least 2 frames, got {frames}")
    azimuth = np.radians(np.arange(frames) * (360.0 / frames))
    elevation = math.radians(elevation_deg)
    return np.stack([math.cos(elevation) * np.cos(azimuth),
                     math.cos(elevation) * np.sin(azimuth),
                     np.full(frames, math.sin(elevation))], axis=-1)


def render_sweep(models: Mapping[str, object], directions: np.ndarray, *,
                 labels: bool | None = None, progress: bool = False,
                 frames_at_once: int = 1) -> np.ndarray:
    """Render every direction with every model and put the panels side by side.

    Parameters
    ----------
    models : mapping of label -> model
        Anything with ``render(direction) -> (H, W, C)`` linear float32 image (the models of
        :mod:`relume.relight`, a ground-truth renderer); all of the same size. Panels appear in
        the mapping's order, left to right.
    directions : array_like, shape (n, 3)
        The light directions of the frames, in order.
    labels : bool, optional
        Write each model's label into its panel (default: when there is more than one panel).
    progress : bool
        Show a progress bar over the frames.
    frames_at_once : int, default 1
        Directions each model renders in one call, ``render((q, 3)) -> (q, H, W, C)`` (the
        models of :mod:`relume.relight` take several): a model fitted tile by tile then reads
        each tile once per call, not once per frame, and synthesises the dense images its
        frames share once (:func:`frames_at_once` sizes it to a memory budget). The frames
        do not depend on it.

    Returns
    -------
    ndarray, shape (n, H', W', 3), uint8
        sRGB frames, ``W' = panels * W`` and ``H' = H`` rounded up to even numbers (H.264's
        4:2:0 chroma needs even sizes; the padding is black).
    """
    names = list(models)
    if not names:
        raise ValueError("render_sweep needs at least one model")
    if frames_at_once < 1:
        raise ValueError(f"frames_at_once must be at least 1, got {frames_at_once}")
    labels = len(names) > 1 if labels is None else labels
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    frames = []
    for block in _blocks(directions, int(frames_at_once), progress):
        images = [_render_block(models[name], block) for name in names]
        for row in range(len(block)):
            panels = [_panel(image[row], name if labels else None)
                      for name, image in zip(names, images)]
            frames.append(pad_to_even(np.concatenate(panels, axis=1)))
    return np.stack(frames)


def frames_at_once(shape: tuple, panels: int, budget_mib: float) -> int:
    """Frames a sweep renders per call within ``budget_mib`` MiB of float32 images (at least
    one): ``panels`` images of ``shape`` (H, W, C) a frame."""
    frame_bytes = 4 * panels * int(np.prod(shape))
    return max(1, int(budget_mib * 2**20 // max(frame_bytes, 1)))


def _render_block(model, block: np.ndarray) -> np.ndarray:
    """(q, H, W, C) images of the directions ``block`` (q, 3); one call per direction when
    q is 1, so that a renderer of single directions serves too."""
    if len(block) == 1:
        return np.asarray(model.render(block[0]))[None]
    return np.asarray(model.render(block))


def _blocks(directions: np.ndarray, size: int, progress: bool):
    """Consecutive blocks of ``size`` directions, counted frame by frame when ``progress``."""
    from relume.progress import progress as progress_of

    bar = progress_of(total=len(directions), desc="frames", unit="frame", enabled=progress)
    with bar:
        for start in range(0, len(directions), size):
            block = directions[start:start + size]
            yield block
            bar.update(len(block))


def _panel(image: np.ndarray, label: str | None) -> np.ndarray:
    """One linear image as an 8-bit sRGB RGB panel, with ``label`` in its top-left corner."""
    rgb = to_srgb8(np.asarray(image))
    if rgb.shape[-1] == 1:
        rgb = np.repeat(rgb, 3, axis=-1)
    elif rgb.shape[-1] != 3:
        raise ValueError(f"a sweep shows grey or RGB images, got {rgb.shape[-1]} channels")
    return rgb if label is None else draw_label(rgb, label)


def draw_label(panel: np.ndarray, label: str) -> np.ndarray:
    """``label`` in white on a dark box in the top-left corner of an (H, W, 3) uint8 panel."""
    from PIL import Image, ImageDraw, ImageFont

    size = max(LABEL_MIN_PX, round(LABEL_HEIGHT_SHARE * panel.shape[0]))
    font = ImageFont.load_default(size=size)
    image = Image.fromarray(panel)
    draw = ImageDraw.Draw(image)
    margin = max(1, size // 4)
    left, top, right, bottom = draw.textbbox((margin, margin), label, font=font)
    draw.rectangle((0, 0, right + margin, bottom + margin), fill=(0, 0, 0))
    draw.text((margin, margin), label, fill=(255, 255, 255), font=font)
    return np.asarray(image)


def pad_to_even(frame: np.ndarray) -> np.ndarray:
    """Pad an (H, W, 3) frame with black at the bottom and right to even H and W."""
    height, width = frame.shape[:2]
    return np.pad(frame, ((0, height % 2), (0, width % 2), (0, 0)))


def write_video(frames: np.ndarray, path: str | Path, fps: int = VIDEO_FPS) -> None:
    """Write (n, H, W, 3) uint8 sRGB frames (even H and W) as an H.264 MP4, atomically.

    Encoded by the ffmpeg that the ``imageio-ffmpeg`` wheel ships, single-threaded and with
    bit-exact muxing, so the same frames give the same file.
    """
    import imageio_ffmpeg

    from relume.imageio import atomic_path

    frames = np.asarray(frames)
    height, width = frames.shape[1:3]
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be (n, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    if height % 2 or width % 2:
        raise ValueError(f"H.264 needs even frame sizes, got {width}x{height} (use pad_to_even)")
    with atomic_path(Path(path)) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp), (width, height), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
            quality=None, macro_block_size=2, ffmpeg_log_level="error",
            output_params=["-crf", str(VIDEO_CRF), "-threads", "1", "-fflags", "+bitexact",
                           "-map_metadata", "-1", "-f", "mp4"])
        writer.send(None)
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
        writer.close()


def write_gif(frames: np.ndarray, path: str | Path, fps: int = VIDEO_FPS,
              max_width: int = GIF_MAX_WIDTH, max_frames: int = GIF_MAX_FRAMES) -> None:
    """Write a small looping GIF preview of (n, H, W, 3) uint8 frames, atomically: every k-th
    frame (at most ``max_frames``, the same duration as the video) shrunk to at most
    ``max_width`` pixels wide, all in one 256-colour palette without dithering (so that what
    does not change between frames is stored once: half the size of a palette per frame)."""
    from PIL import Image

    from relume.imageio import atomic_path

    frames = np.asarray(frames)
    step = max(1, math.ceil(len(frames) / max_frames))
    height, width = frames.shape[1:3]
    scale = min(1.0, max_width / width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    images = [Image.fromarray(frame) for frame in frames[::step]]
    if scale < 1:
        images = [image.resize(size, Image.Resampling.LANCZOS) for image in images]
    palette = shared_palette(images)
    images = [image.quantize(palette=palette, dither=Image.Dither.NONE) for image in images]
    with atomic_path(Path(path)) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], loop=0,
                       duration=round(1000 * step / fps))


def shared_palette(images: list, samples: int = GIF_PALETTE_SAMPLES):
    """A 256-colour palette image (median cut) of up to ``samples`` evenly spread frames."""
    from PIL import Image

    spread = np.linspace(0, len(images) - 1, min(samples, len(images))).astype(int)
    picks = [images[i] for i in spread]
    montage = Image.new("RGB", (picks[0].width, picks[0].height * len(picks)))
    for i, image in enumerate(picks):
        montage.paste(image, (0, i * image.height))
    return montage.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
