"""Seeds for added structure: the free-space visual hull of the marked silhouettes, in closed form."""

import numpy as np
import pytest

from splatkit.cameras import Camera
from splatkit.change_seeds import added_structure_seeds, free_space_votes

RADIUS = 0.2  # a ball at the origin, in front of the reference surface seen by every camera
SIZE = (128, 96)


def ring_cameras(n=6, distance=3.0):
    cams = []
    for k, angle in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        eye = [distance * np.cos(angle), distance * np.sin(angle), 0.8]
        cams.append(Camera.look_at(eye, [0, 0, 0], width=SIZE[0], height=SIZE[1], fov_x_deg=60, name=f"v{k}"))
    return cams


def ball_masks(cams):
    """(B, H, W) 1 where the pixel's ray passes within RADIUS of the origin."""
    masks = []
    for cam in cams:
        v, u = np.mgrid[0:cam.height, 0:cam.width] + 0.5
        rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1) @ cam.R  # world dirs
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        to_ball = -cam.center
        along = rays @ to_ball
        miss = np.linalg.norm(to_ball - along[..., None] * rays, axis=-1)
        masks.append((miss <= RADIUS).astype(np.float32))
    return np.stack(masks)


def flat(cams, value):
    return np.full((len(cams), SIZE[1], SIZE[0]), value, np.float32)


def test_votes_count_only_free_space_of_opaque_pixels():
    cam = ring_cameras(1)[0]
    front = np.zeros((1, 3))  # the origin, at depth 3.105 from the camera
    depth, alpha, mask = flat([cam], 4.0), flat([cam], 1.0), flat([cam], 1.0)
    seen, marked = free_space_votes(front, [cam], depth, alpha, mask, margin=0.1)
    assert (seen.tolist(), marked.tolist()) == ([1], [1])
    # behind the rendered surface, within the margin of it, over a transparent pixel, outside the image
    for d, a, m in ((flat([cam], 2.0), alpha, mask), (flat([cam], 3.15), alpha, mask), (depth, flat([cam], 0.4), mask)):
        assert free_space_votes(front, [cam], d, a, m, margin=0.1)[0][0] == 0
    aside = cam.center + 10 * cam.R[0]  # far to the camera's right
    assert free_space_votes(aside[None], [cam], depth, alpha, mask, margin=0.1)[0][0] == 0
    seen, marked = free_space_votes(front, [cam], depth, alpha, flat([cam], 0.0), margin=0.1)
    assert (seen.tolist(), marked.tolist()) == ([1], [0])


def test_seeds_fill_the_visual_hull_of_an_added_ball():
    cams = ring_cameras()
    masks = ball_masks(cams)
    images = np.broadcast_to(np.array([0.2, 0.4, 0.6], np.float32), (len(cams), SIZE[1], SIZE[0], 3))
    depth, alpha = flat(cams, 4.5), flat(cams, 1.0)  # a wall behind the ball from every side
    bounds = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    points, colors = added_structure_seeds(cams, images, masks, depth, alpha, bounds)
    assert len(points) > 20
    distance = np.linalg.norm(points, axis=1)
    # A majority of six silhouettes: a hull around the ball, larger than it but never far from it.
    assert distance.max() < 2 * RADIUS
    assert distance.min() < 0.5 * RADIUS
    assert np.linalg.norm(points.mean(axis=0)) < 0.25 * RADIUS
    np.testing.assert_allclose(colors, np.broadcast_to([0.2, 0.4, 0.6], colors.shape), atol=1e-6)


def test_no_seeds_behind_the_reference_surface_or_without_marks():
    cams = ring_cameras()
    masks = ball_masks(cams)
    images = np.zeros((len(cams), SIZE[1], SIZE[0], 3), np.float32)
    bounds = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    # The reference surface passes in front of the ball: a removed object's place, already modelled.
    points, _ = added_structure_seeds(cams, images, masks, flat(cams, 2.5), flat(cams, 1.0), bounds)
    assert len(points) == 0
    points, _ = added_structure_seeds(cams, images, np.zeros_like(masks), flat(cams, 4.5), flat(cams, 1.0), bounds)
    assert len(points) == 0


def test_seeds_are_capped_and_inputs_checked():
    cams = ring_cameras()
    masks = ball_masks(cams)
    images = np.zeros((len(cams), SIZE[1], SIZE[0], 3), np.float32)
    bounds = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    points, colors = added_structure_seeds(cams, images, masks, flat(cams, 4.5), flat(cams, 1.0), bounds, max_seeds=7)
    assert points.shape == (7, 3) and colors.shape == (7, 3)
    with pytest.raises(ValueError, match="one image, mask"):
        added_structure_seeds(cams[:2], images, masks, flat(cams, 4.5), flat(cams, 1.0), bounds)
    with pytest.raises(ValueError, match="no opaque pixel"):
        added_structure_seeds(cams, images, masks, flat(cams, 4.5), flat(cams, 0.0), bounds)
