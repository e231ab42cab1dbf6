"""Interpolated initial points: exact on planes, bridges between surfaces rejected, occlusion."""

import numpy as np
import pytest

from splatkit.cameras import Camera
from splatkit.change import DetectConfig
from splatkit.init_points import interpolate_depth, interpolated_points, visible_points


def _cameras(n=4, distance=6.0, size=(64, 48)):
    """Cameras on a small arc in front of the plane z = 0, looking at the origin."""
    cams = []
    for k, angle in enumerate(np.linspace(-0.25, 0.25, n)):
        eye = np.array([distance * np.sin(angle), 0.3 * k - 0.45, -distance * np.cos(angle)])
        cam = Camera.look_at(eye, np.zeros(3), up=np.array([0.0, -1.0, 0.0]), fov_x_deg=60.0,
                             width=size[0], height=size[1], name=f"ref_{k}.png")
        cams.append(cam)
    return cams


def _square(half, z, n=5):
    """Points on the border of the square [-half, half]^2 at depth z (nothing inside)."""
    s = np.linspace(-half, half, n)
    edge = np.concatenate([np.stack([s, np.full(n, -half)], 1), np.stack([s, np.full(n, half)], 1),
                           np.stack([np.full(n, -half), s], 1), np.stack([np.full(n, half), s], 1)])
    return np.column_stack([edge, np.full(len(edge), z)])


def _images(cams, value=0.5):
    return [np.full((c.height, c.width, 3), value, np.float32) for c in cams]


def test_points_between_border_points_lie_on_the_plane_and_fill_it():
    cams = _cameras()
    sparse = _square(3.0, 0.0)
    new, colors = interpolated_points(sparse, cams, _images(cams, 0.25))
    assert len(new) > 500
    # Inverse depth is affine in the pixel over a plane: the lifted points are on it to rounding.
    np.testing.assert_allclose(new[:, 2], 0.0, atol=1e-9)
    assert np.all(np.abs(new[:, :2]) <= 3.0 + 1e-9)
    # They fill the inside, where the sparse set has nothing.
    assert np.sum(np.max(np.abs(new[:, :2]), axis=1) < 1.0) > 50
    assert colors.dtype == np.uint8 and np.all(colors == 64)


def test_triangles_bridging_two_surfaces_are_rejected():
    cams = _cameras(n=5)
    wall, box = _square(4.0, 0.0, n=9), _square(0.8, -2.0, n=5)
    new, _ = interpolated_points(np.vstack([wall, box]), cams, _images(cams))
    assert len(new) > 200
    on_a_plane = (np.abs(new[:, 2]) < 0.05) | (np.abs(new[:, 2] + 2.0) < 0.05)
    # Triangles from the box's corners to the wall make slanted membranes, different from every
    # view: almost none of their points are confirmed by two other views.
    assert np.mean(on_a_plane) > 0.97


def test_a_point_behind_another_in_its_cell_is_not_visible():
    cam = _cameras(n=1)[0]
    front = np.array([[0.0, 0.0, -1.0]])
    behind = cam.center + 2.0 * (front - cam.center)  # same pixel, twice as far
    uv, z = visible_points(np.vstack([front, behind]), cam)
    assert len(z) == 1
    np.testing.assert_allclose(z[0], (cam.R @ front[0] + cam.t)[2], rtol=1e-12)


def test_fewer_than_three_visible_points_give_an_empty_depth_map():
    cam = _cameras(n=1)[0]
    depth = interpolate_depth(np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]), cam)
    assert np.all(np.isnan(depth.inverse_depth))
    new, colors = interpolated_points(np.zeros((2, 3)), [cam], _images([cam]))
    assert new.shape == (0, 3) and colors.shape == (0, 3)


def test_cap_and_argument_checks():
    cams = _cameras()
    new, _ = interpolated_points(_square(3.0, 0.0), cams, _images(cams), max_points=100)
    assert len(new) == 100
    with pytest.raises(ValueError, match="2 images"):
        interpolated_points(_square(3.0, 0.0), cams, _images(cams[:2]))
    with pytest.raises(ValueError, match="init_points"):
        DetectConfig(init_points="dense")
