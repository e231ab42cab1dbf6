"""Change fly-through videos: frame layout, a 10-frame orbit MP4 of a small run, and the render command."""

import imageio.v2 as imageio
import numpy as np
import pytest

from splatkit.cli import main
from splatkit.errors import ConfigError
from splatkit.viewer import load_run
from splatkit.viewer.video import PANEL_GAP, ChangeView, compose_frame, read_video, render_run_video, write_video


@pytest.fixture(scope="module")
def small_run(tiny_run):
    """The session's shared finished run of the tiny instance (tests/conftest.py)."""
    return tiny_run.run_dir


def panels(frame: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB, overlay and mask panels (H, W, 3) of a composed frame."""
    step = width + PANEL_GAP
    return frame[:, :width], frame[:, step:step + width], frame[:, 2 * step:2 * step + width]


def test_compose_frame_puts_rgb_overlay_and_mask_side_by_side_at_even_size():
    rgb = np.full((5, 7, 3), 0.2, np.float32)
    change = np.zeros((5, 7), np.float32)
    change[1:3, 2:5] = 1.0
    frame = compose_frame(ChangeView(rgb, change, change > 0.5))
    assert frame.dtype == np.uint8 and frame.shape == (6, 3 * 7 + 2 * PANEL_GAP + 1, 3)
    left, middle, right = panels(frame, 7)
    assert np.all(left[:5] == 51)
    assert np.all(middle[:5][change == 0] == 51) and np.all(middle[:5][change > 0] != 51)
    assert np.all(right[:5][change > 0] == 255) and np.all(right[:5][change == 0] == 0)


def test_write_video_needs_an_output():
    with pytest.raises(ConfigError, match="--video"):
        write_video([], None)


def test_orbit_video_of_a_run(small_run, tmp_path):
    run = load_run(small_run)
    video, frames_dir = tmp_path / "orbit.mp4", tmp_path / "frames"
    cameras = render_run_video(run, "orbit", n_frames=10, video=video, frames_dir=frames_dir, progress=False)
    w, h = run.template.width, run.template.height
    size = (h + h % 2, 3 * w + 2 * PANEL_GAP + (3 * w + 2 * PANEL_GAP) % 2)
    frames = read_video(video)
    assert len(cameras) == 10 and frames.shape == (10, *size, 3)
    pngs = sorted(frames_dir.glob("frame_*.png"))
    assert len(pngs) == 10
    changed_pixels = 0
    for png in pngs:  # lossless: compare the panels exactly
        rgb, overlay, mask = panels(imageio.imread(png), w)
        changed = mask[:h, :, 0] == 255
        changed_pixels += int(changed.sum())
        diff = np.abs(rgb.astype(int) - overlay.astype(int)).sum(-1)[:h]
        if changed.any():
            assert diff[changed].mean() > 20, f"{png.name}: the overlay does not show the masked change"
    assert changed_pixels > 0, "the orbit shows no change anywhere"
    # the video holds the same pictures as the PNG frames (up to H.264 loss)
    first = imageio.imread(pngs[0]).astype(int)
    assert np.abs(frames[0].astype(int) - first).mean() < 12


def test_render_command_writes_a_spiral_and_keeps_the_ply_form(small_run, tmp_path, capsys):
    video = tmp_path / "spiral.mp4"
    assert main(["render", str(small_run), "--path", "spiral", "--frames", "4", "--video", str(video), "--quiet"]) == 0
    assert read_video(video).shape[0] == 4
    assert "rendered 4 frames" in capsys.readouterr().out
    assert main(["render", str(small_run), "--video", str(video)]) == 1
    assert "needs --path" in capsys.readouterr().err
    assert main(["render", str(small_run / "change_3dgs.ply")]) == 1
    assert "--cameras DIR and --out DIR" in capsys.readouterr().err
    out = tmp_path / "at_cameras"
    instance = load_run(small_run).instance.root
    assert main(["render", str(small_run / "change_3dgs.ply"), "--cameras", str(instance), "--out", str(out),
                 "--which", "inference"]) == 0
    assert len(list((out / "mask").iterdir())) == 6
