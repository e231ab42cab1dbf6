"""Camera paths: scene frame, orbit / spiral / interpolation, and the path file format."""

import json

import numpy as np
import pytest

from splatkit.cameras import Camera
from splatkit.errors import ConfigError, InputError, MissingInputError
from splatkit.viewer.paths import (
    camera_to_keyframe,
    interpolate_path,
    load_path,
    make_path,
    orbit_azimuths,
    orbit_path,
    save_path,
    scene_frame,
    scene_up,
    spiral_path,
)

TARGET = np.array([0.5, -0.2, 0.3])


def ring(n: int, span_deg: float, radius: float = 3.0, height: float = 1.0) -> list[Camera]:
    """``n`` cameras on an arc of ``span_deg`` around TARGET (z up), all looking at it."""
    angles = np.deg2rad(np.linspace(0, span_deg, n, endpoint=span_deg < 360))
    return [Camera.look_at(TARGET + [radius * np.cos(a), radius * np.sin(a), height], TARGET, width=64, height=48,
                           name=f"cam_{i:02d}.png") for i, a in enumerate(angles)]


def looks_at(camera: Camera, point: np.ndarray) -> bool:
    (uv,), (depth,) = camera.project(point[None])
    return depth > 0 and np.allclose(uv, [camera.width / 2, camera.height / 2], atol=1e-6)


def test_scene_frame_finds_centre_up_radius_and_height_of_a_ring():
    points = TARGET + np.random.default_rng(0).normal(0, 0.3, (500, 3))
    frame = scene_frame(ring(12, 360), points)
    assert np.allclose(frame.center, TARGET, atol=1e-6)
    assert np.allclose(frame.up, [0, 0, 1])
    assert frame.radius == pytest.approx(3.0) and frame.height == pytest.approx(1.0)


def test_scene_frame_of_parallel_cameras_falls_back_to_the_points():
    cams = [Camera.look_at([x, -3.0, 0.5], [x, 0.0, 0.5], width=64, height=48) for x in np.linspace(-1, 1, 5)]
    points = np.random.default_rng(1).normal([0.2, 0.5, 0.4], 0.1, (400, 3))
    frame = scene_frame(cams, points)
    assert np.allclose(frame.center, np.median(points, axis=0))


def test_up_snaps_to_an_axis_only_when_close():
    down_looking = [Camera.look_at([3, 0, 2.0], [0, 0, 0], width=8, height=8)]  # pitched ~34 deg
    tilted = scene_up(down_looking)
    assert not np.allclose(tilted, [0, 0, 1]) and tilted[2] > 0.7
    slight = [Camera.look_at([3, 0, 1.0], [0, 0, 0], width=8, height=8)]  # pitched ~18 deg
    assert np.allclose(scene_up(slight), [0, 0, 1])


def test_full_orbit_for_a_360_capture_and_a_sweep_beyond_a_front_capture():
    full = orbit_azimuths(np.deg2rad(np.arange(0, 360, 30)), 8)
    assert np.allclose(np.diff(full), 2 * np.pi / 8)
    captured = np.deg2rad(np.linspace(60, 120, 7))
    sweep = orbit_azimuths(captured, 40)
    assert sweep.min() < captured.min() - np.deg2rad(5) and sweep.max() > captured.max() + np.deg2rad(5)
    assert np.isclose(sweep[0], np.deg2rad(90))  # starts in the middle, loops back there


def test_orbit_looks_at_the_centre_from_views_nobody_photographed():
    cams = ring(7, 60)
    frame = scene_frame(cams, TARGET + np.random.default_rng(2).normal(0, 0.2, (300, 3)))
    path = orbit_path(frame, cams[0], 24)
    assert len(path) == 24 and all(c.size == (64, 48) for c in path)
    assert all(looks_at(c, frame.center) for c in path)
    offsets = np.stack([c.center for c in path]) - frame.center
    assert np.allclose(offsets @ frame.up, frame.height)
    assert np.allclose(np.linalg.norm(offsets - np.outer(offsets @ frame.up, frame.up), axis=1), frame.radius)
    nearest = [min(np.linalg.norm(c.center - k.center) for k in cams) for c in path]
    assert max(nearest) > 0.2 * frame.radius  # leaves the captured views


def test_spiral_changes_height_and_distance_while_looking_at_the_centre():
    cams = ring(12, 360)
    frame = scene_frame(cams, TARGET[None])
    path = spiral_path(frame, cams[0], 30)
    offsets = np.stack([c.center for c in path]) - frame.center
    heights, dists = offsets @ frame.up, np.linalg.norm(offsets[:, :2], axis=1)
    assert np.ptp(heights) > 0.5 * frame.radius and dists.min() < 0.75 * frame.radius
    assert all(looks_at(c, frame.center) for c in path)


def test_interpolation_passes_through_keyframes_and_slerps_between():
    a = Camera.look_at([0, -3, 0], [0, 0, 0], width=64, height=48)
    b = Camera.look_at([3, 0, 0], [0, 0, 0], width=64, height=48)
    path = interpolate_path([a, b], 3)
    assert np.allclose(path[0].R, a.R) and np.allclose(path[0].center, a.center)
    assert np.allclose(path[-1].R, b.R) and np.allclose(path[-1].center, b.center)
    middle = path[1]
    forward = middle.R[2]  # half-way between the two viewing directions (90 deg apart)
    expected = (a.R[2] + b.R[2]) / np.linalg.norm(a.R[2] + b.R[2])
    assert np.allclose(forward, expected, atol=1e-9)
    assert np.allclose(middle.center, (a.center + b.center) / 2)


def test_interpolation_through_several_cameras_is_smooth_and_rejects_one():
    cams = ring(5, 90)
    path = interpolate_path(cams, 41)
    centers = np.stack([c.center for c in path])
    assert np.allclose(centers[0], cams[0].center) and np.allclose(centers[-1], cams[-1].center)
    steps = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    assert steps.max() < 2.0 * steps.mean()  # no jumps
    with pytest.raises(ConfigError, match="at least 2 keyframes"):
        interpolate_path(cams[:1], 10)


def test_path_file_round_trip(tmp_path):
    cams = ring(3, 40)
    file = save_path([camera_to_keyframe(c) for c in cams], tmp_path / "path.json", width=64, height=48)
    doc = json.loads(file.read_text())
    assert doc["format"] == "splatkit-camera-path" and len(doc["keyframes"]) == 3
    loaded = load_path(file, cams[0])
    for original, back in zip(cams, loaded):
        assert np.allclose(back.R, original.R, atol=1e-9) and np.allclose(back.center, original.center)
        assert back.fy == pytest.approx(original.fy) and back.size == original.size


def test_make_path_keeps_or_resamples_a_file(tmp_path):
    cams = ring(4, 60)
    file = save_path([camera_to_keyframe(c) for c in cams], tmp_path / "p.json", width=64, height=48)
    frame = scene_frame(cams, None)
    kwargs = dict(frame=frame, template=cams[0], inference=cams)
    assert len(make_path(str(file), None, **kwargs)) == 4
    resampled = make_path(str(file), 25, **kwargs)
    assert len(resampled) == 25 and np.allclose(resampled[-1].center, cams[-1].center)
    assert len(make_path("interpolate", 9, **kwargs)) == 9
    with pytest.raises(ConfigError, match="orbit, spiral, interpolate"):
        make_path("circle", 9, **kwargs)
    with pytest.raises(ConfigError, match="--frames"):
        make_path("orbit", 0, **kwargs)


@pytest.mark.parametrize("content, message", [
    ("not json", "not a JSON file"),
    ('{"keyframes": []}', "not a splatkit camera path"),
    ('{"format": "splatkit-camera-path", "keyframes": []}', "no keyframes"),
    ('{"format": "splatkit-camera-path", "keyframes": [{"position": [0, 0]}]}', "keyframe 0 needs"),
    ('{"format": "splatkit-camera-path", "keyframes": [{"position": [0, 0, 1], "wxyz": [1, 0, 0], '
     '"fov_y_deg": 50}]}', "'wxyz' must be 4"),
    ('{"format": "splatkit-camera-path", "keyframes": [{"position": [0, 0, 1], "wxyz": [1, 0, 0, 0], '
     '"fov_y_deg": 200}]}', "fov_y_deg"),
])
def test_bad_path_files_name_the_file_and_the_problem(tmp_path, content, message):
    file = tmp_path / "bad.json"
    file.write_text(content)
    with pytest.raises(InputError, match=message) as info:
        load_path(file, ring(1, 0)[0])
    assert str(file) in str(info.value)


def test_missing_path_file(tmp_path):
    with pytest.raises(MissingInputError, match="Save camera path"):
        load_path(tmp_path / "none.json", ring(1, 0)[0])
