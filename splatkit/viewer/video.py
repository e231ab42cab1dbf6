"""Change fly-through frames and videos: RGB | change overlay | binary mask along a camera path.

Each frame renders the change-aware model at one path camera (:func:`render_change_view`): its
colour, its change map ``M_ren`` and the binary mask ``1(M_ren >= 0.5) · 1(A_ren >= 0.5)`` with
3DGS_ref's alpha, as ``splatkit detect`` makes the masks of the inference views. Videos are written
with imageio's ffmpeg plugin (H.264, the binary ships in the ``imageio-ffmpeg`` wheel), frames as
PNG files.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from splatkit.cameras import Camera
from splatkit.errors import ConfigError
from splatkit.eval import THRESHOLD
from splatkit.export import colormap_rgb
from splatkit.gaussians import Gaussians

#: Opacity of the colour-mapped change drawn over the RGB render, at change 1.
OVERLAY_OPACITY = 0.75
#: White gap between the three panels of a frame, pixels.
PANEL_GAP = 2
DEFAULT_FPS = 24


@dataclass
class ChangeView:
    """Renders of one camera.

    Attributes
    ----------
    rgb : (H, W, 3) float32 in [0, 1]
    change : (H, W) float32 in [0, 1]
        Rendered change map ``M_ren``.
    binary : (H, W) bool
        The change mask (``M_ren >= 0.5`` where the alpha is >= 0.5).
    """

    rgb: np.ndarray
    change: np.ndarray
    binary: np.ndarray


def render_change_view(change_model: Gaussians, camera: Camera, reference: Gaussians | None = None, *,
                       backend: str = "auto") -> ChangeView:
    """RGB, change map and mask of the change-aware model at ``camera``.

    Parameters
    ----------
    change_model : Gaussians
        Change-3DGS (with change channels).
    camera : Camera
    reference : Gaussians, optional
        3DGS_ref, whose alpha filters the mask (as ``splatkit detect``); the change model's own
        alpha without it.
    """
    from splatkit.change import render_masks, render_views

    rgb, _, _ = render_views(change_model, [camera], backend=backend)
    maps = render_masks(change_model, [camera], reference=reference, backend=backend)
    return ChangeView(rgb[0].astype(np.float32), maps.change[0], maps.binary[0] >= THRESHOLD)


def change_overlay(rgb: np.ndarray, change: np.ndarray, cmap: str = "inferno") -> np.ndarray:
    """(H, W, 3) float32: ``rgb`` with ``cmap(change)`` drawn over it at opacity ``OVERLAY_OPACITY × change``."""
    weight = OVERLAY_OPACITY * np.clip(change, 0.0, 1.0)[..., None]
    colour = colormap_rgb(change.reshape(-1), cmap).reshape(*change.shape, 3)
    return ((1 - weight) * rgb + weight * colour).astype(np.float32)


def _even(frame: np.ndarray) -> np.ndarray:
    """Pad height and width to even sizes with white (H.264 in yuv420p needs them)."""
    pad_h, pad_w = frame.shape[0] % 2, frame.shape[1] % 2
    if not (pad_h or pad_w):
        return frame
    return np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), constant_values=255)


def compose_frame(view: ChangeView, cmap: str = "inferno") -> np.ndarray:
    """(H', W', 3) uint8: RGB | change overlay | mask side by side with white gaps, padded to even sizes."""
    h = view.rgb.shape[0]
    gap = np.ones((h, PANEL_GAP, 3), np.float32)
    mask = np.repeat(view.binary.astype(np.float32)[..., None], 3, axis=-1)
    row = np.concatenate([view.rgb, gap, change_overlay(view.rgb, view.change, cmap), gap, mask], axis=1)
    return _even((np.clip(row, 0, 1) * 255).round().astype(np.uint8))


def path_frames(change_model: Gaussians, cameras: list[Camera], reference: Gaussians | None = None, *,
                cmap: str = "inferno", backend: str = "auto", progress: bool = True) -> Iterator[np.ndarray]:
    """Frames (H', W', 3) uint8 of :func:`compose_frame` along ``cameras``, with a tqdm progress bar."""
    from tqdm.auto import tqdm

    for camera in tqdm(cameras, desc="rendering path", unit="frame", disable=not progress):
        yield compose_frame(render_change_view(change_model, camera, reference, backend=backend), cmap)


def write_video(frames: Iterable[np.ndarray], path: str | os.PathLike | None, *, fps: int = DEFAULT_FPS,
                frames_dir: str | os.PathLike | None = None) -> int:
    """Write frames as an H.264 MP4 (and, with ``frames_dir``, as ``frame_0000.png`` ...).

    Parameters
    ----------
    frames : iterable of (H, W, 3) uint8
        Equal sizes, even height and width.
    path : path or None
        The video; None writes only the PNG frames.
    fps : int
    frames_dir : path, optional

    Returns
    -------
    int
        Frames written.
    """
    import imageio.v2 as imageio

    if path is None and frames_dir is None:
        raise ConfigError("nothing to write: give --video OUT.mp4 and/or --frames-dir DIR")
    if fps < 1:
        raise ConfigError(f"--fps must be at least 1, got {fps}")
    frames_folder = Path(frames_dir) if frames_dir is not None else None
    if frames_folder is not None:
        frames_folder.mkdir(parents=True, exist_ok=True)
    writer = None
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        # macro_block_size=1: the frames are already even-sized; imageio would otherwise resize to 16.
        writer = imageio.get_writer(str(path), format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                    pixelformat="yuv420p", macro_block_size=1, quality=8)
    count = 0
    try:
        for frame in frames:
            if writer is not None:
                writer.append_data(frame)
            if frames_folder is not None:
                imageio.imwrite(frames_folder / f"frame_{count:04d}.png", frame)
            count += 1
    finally:
        if writer is not None:
            writer.close()
    return count


def read_video(path: str | os.PathLike) -> np.ndarray:
    """(F, H, W, 3) uint8 frames of a video (for checks and notebooks)."""
    import imageio.v2 as imageio

    reader = imageio.get_reader(str(path), format="FFMPEG")
    try:
        return np.stack([np.asarray(frame) for frame in reader.iter_data()])
    finally:
        reader.close()


def render_run_video(run, path: str, *, n_frames: int | None = None, video: str | os.PathLike | None = None,
                     frames_dir: str | os.PathLike | None = None, fps: int = DEFAULT_FPS, cmap: str = "inferno",
                     backend: str = "auto", progress: bool = True) -> list[Camera]:
    """Render a run's change fly-through along a camera path to a video and/or PNG frames.

    Parameters
    ----------
    run : ViewerRun
        From :func:`splatkit.viewer.load_run`.
    path : str
        ``orbit``, ``spiral``, ``interpolate`` (through the inference cameras) or a path file
        (:mod:`splatkit.viewer.paths`).
    n_frames : int, optional
        Frames (default 120 for generated paths, a path file's keyframes as they are).
    video, frames_dir : path, optional
        The MP4 and the PNG folder; at least one.
    fps : int
    cmap : str
        Colour map of the change overlay.

    Returns
    -------
    list of Camera
        The path's cameras, one per frame written.
    """
    from splatkit.viewer.paths import make_path

    if video is None and frames_dir is None:
        raise ConfigError("nothing to write: give --video OUT.mp4 and/or --frames-dir DIR")
    cameras = make_path(path, n_frames, frame=run.frame, template=run.template,
                        inference=[v.camera for v in run.inference_views])
    frames = path_frames(run.change_model, cameras, run.reference_model, cmap=cmap, backend=backend,
                         progress=progress)
    write_video(frames, video, fps=fps, frames_dir=frames_dir)
    return cameras
