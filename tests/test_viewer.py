"""The viewer: reading a run folder, display colours, the server's actions, and a headless-Chromium test."""

import json
import os
import shutil
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from splatkit.change_instances import change_values, changed_mask
from splatkit.cli import main
from splatkit.errors import InputError, MissingInputError
from splatkit.viewer import load_run, view
from splatkit.viewer.paths import load_path
from splatkit.viewer.run import run_downscale
from splatkit.viewer.splats import HIGHLIGHT_RGB, mode_colours

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 800, "height": 450}
#: The docs' screenshot, rewritten by the browser test only when SPLATKIT_UPDATE_FIGURES=1 (a test run leaves the
#: checkout clean).
SCREENSHOT = Path(__file__).resolve().parents[1] / "figures" / "11_viewer_screenshot.png"


@pytest.fixture(scope="module")
def small_run(tiny_run):
    """The session's shared finished run of the tiny instance (tests/conftest.py)."""
    return tiny_run.run_dir


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def viewer(small_run):
    started = time.perf_counter()
    v = view(small_run, port=free_port(), block=False)
    v.start_seconds = time.perf_counter() - started
    yield v
    v.stop()


# --------------------------------------------------------------------------- run folder
def test_load_run_reads_models_cameras_and_true_boxes(small_run):
    run = load_run(small_run)
    assert run.change_model.has_change and run.reference_model is not None
    assert len(run.reference_views) == 16 and len(run.inference_views) == 6
    assert run.true_boxes_path is not None and run.true_boxes_path.name == "scene.json"
    assert run.template.size == (128, 72) and run.frame.radius > 0


def test_load_run_takes_an_in_memory_result(small_run):
    from types import SimpleNamespace

    on_disk = load_run(small_run)
    result = SimpleNamespace(g_final=on_disk.change_model, g_ref=on_disk.reference_model)
    run = load_run(SimpleNamespace(result=result, instance=on_disk.instance, run_dir=small_run))
    assert run.change_model is not None and len(run.inference_views) == 6
    assert np.allclose(run.frame.center, on_disk.frame.center)


def test_run_downscale_from_the_masks_when_the_config_has_none(small_run):
    metrics = json.loads((small_run / "metrics.json").read_text())
    metrics["config"].pop("downscale", None)
    full = load_run(small_run).inference_views[0].camera.resized(2.0)  # a camera twice the mask size
    assert run_downscale(small_run, metrics, full) == pytest.approx(2.0)
    metrics["config"]["downscale"] = 4
    assert run_downscale(small_run, metrics, full) == 4.0


def test_bad_run_folders_say_what_is_missing(small_run, tmp_path):
    with pytest.raises(MissingInputError, match="no such run folder"):
        load_run(tmp_path / "none")
    partial = tmp_path / "partial"
    partial.mkdir()
    shutil.copy(small_run / "metrics.json", partial / "metrics.json")
    with pytest.raises(MissingInputError, match="change_3dgs.ply"):
        load_run(partial)
    shutil.copy(small_run / "reference_3dgs.ply", partial / "change_3dgs.ply")  # a model without change
    with pytest.raises(InputError, match="no change attributes"):
        load_run(partial)
    with pytest.raises(InputError, match="run folder"):
        load_run(42)


# --------------------------------------------------------------------------- colours
def test_display_modes_colour_the_changed_gaussians(small_run):
    g = load_run(small_run).change_model
    changed = changed_mask(g, 0.5)
    assert changed.sum() > 10, "the small run has no changed Gaussians to show"
    rgb, rgb_alpha = mode_colours(g, "rgb")
    high, high_alpha = mode_colours(g, "highlight")
    assert np.all(high[changed] == HIGHLIGHT_RGB) and np.array_equal(high[~changed], rgb[~changed])
    assert np.all(high_alpha[changed] >= 0.5)
    heat, heat_alpha = mode_colours(g, "heatmap")
    undecided = change_values(g) <= 0.5  # dimmed context in the heat-map
    assert not np.allclose(heat, rgb) and np.all(heat_alpha[undecided] <= rgb_alpha[undecided] + 1e-6)
    with pytest.raises(ValueError, match="display mode"):
        mode_colours(g, "depth")


# --------------------------------------------------------------------------- server actions
def test_viewer_starts_in_seconds_and_binds_localhost(viewer):
    assert viewer.url.startswith("http://127.0.0.1:") and viewer.start_seconds < 30
    assert len(viewer.instances) >= 1 and viewer._true_nodes


def test_clicking_a_camera_shows_photo_overlay_and_mask(viewer):
    view_ = viewer.run.inference_views[0]
    image = viewer.show_camera(view_)
    w = view_.camera.width
    assert image.shape[1] >= 3 * w and image.shape[0] >= view_.camera.height
    photo = (view_.image() * 255).round()
    assert np.abs(image[:view_.camera.height, :w] - photo).max() <= 1
    assert view_.name in viewer.camera_text.content


def test_threshold_and_model_toggles(viewer):
    n_default = len(viewer.instances)
    viewer.set_threshold(0.95)
    assert len(viewer.instances) <= n_default and viewer.threshold == 0.95
    viewer.set_threshold(0.5)
    viewer.set_model("reference")
    assert viewer.reference_splats.visible and not viewer.change_splats.visible
    viewer.set_model("change")
    assert viewer.change_splats.visible


def test_saved_camera_path_renders_with_the_render_command(viewer, tmp_path):
    frame = viewer.run.frame
    for camera in viewer.run.inference_views[:3]:
        c = camera.camera
        from splatkit.viewer.paths import camera_to_keyframe

        key = camera_to_keyframe(c)
        viewer.add_keyframe(key["position"], key["wxyz"], np.deg2rad(key["fov_y_deg"]))
    file = viewer.save_camera_path(tmp_path / "path.json")
    cams = load_path(file, viewer.run.template)
    assert len(cams) == 3 and np.allclose(cams[1].center, viewer.run.inference_views[1].camera.center)
    assert frame.radius > 0
    video = tmp_path / "path.mp4"
    assert main(["render", str(viewer.run.root), "--path", str(file), "--frames", "5", "--video", str(video),
                 "--quiet"]) == 0
    assert video.stat().st_size > 0


# --------------------------------------------------------------------------- browser
def _launch_chromium(playwright):
    if not Path(CHROMIUM).is_file():
        pytest.skip(f"{CHROMIUM} is missing (scripts/setup_env.sh installs Debian's chromium when run as root)")
    try:
        return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    except Exception as err:  # playwright raises its own Error type for a browser that cannot start
        pytest.skip(f"headless Chromium cannot start: {err}")


def _canvas(page) -> np.ndarray:
    """(H, W, 3) uint8 pixels of the WebGL canvas (viser keeps its drawing buffer), composited on white.

    Reading the canvas is much faster than a page screenshot with software WebGL, and leaves out the
    GUI panel and the HTML labels floating over it.
    """
    import base64
    import io

    from PIL import Image

    data = page.evaluate("""() => {
        const canvases = [...document.querySelectorAll('canvas')];
        const largest = canvases.reduce((a, b) => (a.width * a.height >= b.width * b.height ? a : b));
        return largest.toDataURL('image/png');
    }""")
    rgba = np.asarray(Image.open(io.BytesIO(base64.b64decode(data.split(",", 1)[1]))).convert("RGBA"), float)
    alpha = rgba[..., 3:] / 255.0
    return (rgba[..., :3] * alpha + 255.0 * (1 - alpha)).round().astype(np.uint8)


def _not_blank(shot: np.ndarray) -> bool:
    return shot.std() > 20 and len(np.unique(shot.reshape(-1, 3) // 16, axis=0)) > 50


def _wait_for(page, condition, what: str, timeout: float = 90.0) -> np.ndarray:
    """The canvas once two readings in a row meet ``condition`` (the splats are drawn and settled)."""
    deadline, met = time.monotonic() + timeout, 0
    while time.monotonic() < deadline:
        time.sleep(0.5)
        shot = _canvas(page)
        met = met + 1 if condition(shot) else 0
        if met == 2:
            return shot
    raise AssertionError(f"the viewer did not show {what} within {timeout:.0f} s")


def _magenta(shot: np.ndarray) -> np.ndarray:
    r, g, b = (shot[..., i].astype(int) for i in range(3))
    return (r > 160) & (b > 160) & (g < 90)


def _warm(shot: np.ndarray) -> np.ndarray:
    """Pixels in the hues of the heat-map's changed end (inferno above 0.5: red, orange, yellow)."""
    from matplotlib.colors import rgb_to_hsv

    hsv = rgb_to_hsv(shot / 255.0)
    return ((hsv[..., 0] < 0.17) | (hsv[..., 0] > 0.92)) & (hsv[..., 1] > 0.45) & (hsv[..., 2] > 0.35)


@pytest.mark.browser
def test_browser_shows_the_splats_and_the_change(viewer, tmp_path):
    playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    with playwright_api.sync_playwright() as p:
        browser = _launch_chromium(p)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.set_default_timeout(120_000)  # software WebGL on shared cores can be slow to draw a frame
            page.goto(viewer.url)
            page.wait_for_selector("canvas")
            # The "software WebGL" notice would cover the scene (SwiftShader is software WebGL).
            page.add_style_tag(content=".mantine-Notification-root{display:none !important}")
            viewer.show_overlays(instances=True, true_boxes=True, cameras=True)
            viewer.set_mode("highlight")
            high = _wait_for(page, lambda shot: _magenta(shot).mean() > 0.002,
                             "the changed Gaussians in magenta (highlight mode)")
            where = _magenta(high)
            viewer.set_mode("heatmap")
            heat = _wait_for(page, lambda shot: _warm(shot)[where].mean() > 0.5,
                             "the heat-map's change colours where the changed Gaussians are")
            viewer.set_mode("rgb")
            # The previous mode's frame also has no magenta: wait until the canvas has left the heat map.
            rgb = _wait_for(page, lambda shot: _not_blank(shot) and _magenta(shot).mean() < 0.2 * where.mean()
                            and np.abs(shot.astype(int) - heat.astype(int)).mean() > 3, "the RGB splats")
            shot = SCREENSHOT if os.environ.get("SPLATKIT_UPDATE_FIGURES") == "1" else tmp_path / "viewer.png"
            page.screenshot(path=str(shot))  # with the GUI and labels, for docs/VIEWER.md
            assert shot.stat().st_size > 10_000
        finally:
            browser.close()
    assert _not_blank(rgb), "the canvas is blank"
    assert _magenta(rgb).mean() < 0.2 * where.mean()
    # where the changed Gaussians are, the heat-map shows its change colours, far more than RGB does there
    assert _warm(heat)[where].mean() > 2 * _warm(rgb)[where].mean() + 0.1
