"""Candidate masks on closed-form cases, and external masks from folders."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from splatkit.masks import (
    blur_sigma,
    candidate_masks,
    feature_difference,
    feature_mask,
    gaussian_blur3,
    image_features,
    load_external_masks,
    read_mask,
    resize_nearest,
    ssim_map,
    structure_mask,
)

H, W = 48, 64


def textured(seed: int = 0) -> np.ndarray:
    """A smooth, mildly textured (H, W, 3) image in [0, 1]."""
    y, x = np.mgrid[0:H, 0:W] / 16.0
    base = 0.5 + 0.2 * np.sin(x + y)[..., None] * np.array([1.0, 0.8, 0.6])
    return (
        (base + 0.02 * np.random.default_rng(seed).standard_normal((H, W, 3))).clip(0, 1).astype(np.float32)
    )


def with_patch(img: np.ndarray, box=(slice(10, 30), slice(20, 44))) -> np.ndarray:
    out = img.copy()
    patch = np.random.default_rng(9).random(out[box].shape)
    out[box] = patch.astype(np.float32)
    return out


class StubExtractor:
    """Features = the image average-pooled to a 6x8 grid: changes map to known cells."""

    name = "stub"
    input_size = 48

    def __init__(self):
        self.calls = 0

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        assert images.ndim == 4 and images.shape[1] == 3
        return torch.nn.functional.adaptive_avg_pool2d(images, (6, 8))


def test_feature_difference_identical_is_zero():
    f = np.random.default_rng(0).standard_normal((16, 5, 7)).astype(np.float32)
    d = feature_difference(f, f, (H, W))
    assert d.shape == (H, W) and d.dtype == np.float32
    assert not d.any()
    assert not feature_mask(f, f, (H, W)).any()


def test_feature_difference_normalised_and_localised():
    f_ren = np.zeros((4, 4, 4), np.float32)
    f_inf = f_ren.copy()
    f_inf[:, 1, 2] = 1.0  # one changed cell: D = 4 there, 0 elsewhere
    d = feature_difference(torch.from_numpy(f_ren), torch.from_numpy(f_inf), (40, 40))
    assert d.min() >= 0.0 and d.max() <= 1.0
    assert d[15, 25] == pytest.approx(1.0, abs=0.05)  # centre of cell (1, 2) of a 10-px grid
    m = feature_mask(f_ren, f_inf, (40, 40))
    on = m > 0
    assert np.all(m[on] >= 0.5)  # continuous, but nothing in (0, 0.5)
    assert on[15, 25] and not on[:, :8].any() and not on[32:].any()


def test_structure_mask_identical_and_patch():
    img = textured()
    assert not structure_mask(img, img, seed=0).any()
    changed = with_patch(img)
    m = structure_mask(img, changed, seed=0)
    assert set(np.unique(m)) <= {0.0, 1.0}
    assert m[10:30, 20:44].mean() > 0.9  # the pasted patch is flagged
    outside = np.ones((H, W), bool)
    outside[5:35, 15:49] = False  # patch grown by the 5-px SSIM window radius
    assert not m[outside].any()


def test_ssim_map_identity():
    img = textured()
    assert np.allclose(ssim_map(img, img), 1.0, atol=1e-5)


def test_blur_is_seeded_and_torchvision_like():
    assert blur_sigma(3) == blur_sigma(3) and blur_sigma(3) != blur_sigma(4)
    assert all(0.1 <= blur_sigma(s) <= 2.0 for s in range(20))
    impulse = np.zeros((5, 5, 1))
    impulse[2, 2] = 1.0
    out = gaussian_blur3(impulse, 1.0)[..., 0]
    k = np.exp(-0.5 * np.array([1.0, 0.0, 1.0]))
    k /= k.sum()
    assert np.allclose(out[1:4, 1:4], np.outer(k, k)) and out.sum() == pytest.approx(1.0)


def test_candidate_masks_batches_and_combination():
    ref = np.stack([textured(i) for i in range(3)])
    real = ref.copy()
    real[1] = with_patch(ref[1])
    ext = StubExtractor()
    cm = candidate_masks(ref, real, ext, seed=5, batch_size=2)
    assert ext.calls == 4  # 3 renders and 3 photos in batches of 2
    for arr in (cm.feature_diff, cm.feature, cm.structure, cm.combined):
        assert arr.shape == (3, H, W) and arr.dtype == np.float32
    assert not cm.feature[[0, 2]].any() and not cm.structure[[0, 2]].any()
    assert np.array_equal(cm.combined, cm.feature * cm.structure)
    assert np.array_equal(cm.feature_diff, (cm.feature >= 0.5).astype(np.float32))
    assert cm.combined[1, 10:30, 20:44].mean() > 0.3 and not cm.combined[1, 40:].any()
    assert list(cm.is_empty("fs")) == [True, False, True]
    assert cm.select("s") is cm.structure and cm.select("fs") is cm.combined
    with pytest.raises(ValueError, match="mask kind"):
        cm.select("x")
    # per-view seeds: view k uses seed + k, so one view alone reproduces its batched mask
    alone = candidate_masks(ref[1:2], real[1:2], ext, seed=6)
    assert np.array_equal(alone.structure[0], cm.structure[1])


def test_candidate_masks_reuse_the_photos_features():
    ref = np.stack([textured(i) for i in range(3)])
    real = ref.copy()
    real[1] = with_patch(ref[1])
    ext = StubExtractor()
    fresh = candidate_masks(ref, real, ext, seed=5)
    photos = image_features(real, ext)
    ext.calls = 0
    reused = candidate_masks(ref, real, ext, seed=5, real_features=photos)
    assert ext.calls == 1  # the renders alone
    for kind in ("feature_diff", "feature", "structure", "combined"):
        assert np.array_equal(getattr(reused, kind), getattr(fresh, kind))
    with pytest.raises(ValueError, match="real_features has 2 feature maps for 3 image pairs"):
        candidate_masks(ref, real, ext, real_features=photos[:2])


def test_candidate_masks_shape_errors():
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        candidate_masks(np.zeros((1, 8, 8, 3)), np.zeros((1, 8, 9, 3)), StubExtractor())


def test_read_mask_encodings(tmp_path):
    mask = np.array([[0, 1], [1, 0]], np.uint8)
    Image.fromarray(mask * 255).save(tmp_path / "a.png")
    Image.fromarray(mask).save(tmp_path / "b.png")  # 0/1 in 8 bit
    Image.fromarray(mask.astype(np.uint16) * 65535).save(tmp_path / "c.png")  # 16 bit
    Image.fromarray(np.stack([mask * 200, mask * 0, mask * 0], -1)).save(tmp_path / "d.png")  # red boxes
    np.save(tmp_path / "e.npy", mask * 0.75)
    for name in "abc":
        assert np.array_equal(read_mask(tmp_path / f"{name}.png"), mask.astype(np.float32))
    assert np.allclose(read_mask(tmp_path / "d.png"), mask * 200 / 255)
    assert np.allclose(read_mask(tmp_path / "e.npy"), mask * 0.75)


def test_resize_nearest():
    m = np.arange(4).reshape(2, 2)
    assert np.array_equal(resize_nearest(m, (4, 4)), np.kron(m, np.ones((2, 2), int)))
    assert np.array_equal(resize_nearest(np.kron(m, np.ones((3, 3), int)), (2, 2)), m)


def test_load_external_masks(tmp_path):
    Image.fromarray(np.full((4, 6), 255, np.uint8)).save(tmp_path / "test_1.png")
    Image.fromarray(np.zeros((8, 12), np.uint8)).save(tmp_path / "test_2.jpg")
    out = load_external_masks(tmp_path, ["test_2.JPG", "test_1.jpg"], (4, 6))
    assert out.shape == (2, 4, 6) and out.dtype == np.float32
    assert not out[0].any() and out[1].all()
    with pytest.raises(FileNotFoundError, match="no mask for 2 of 3 views: test_3, test_4"):
        load_external_masks(tmp_path, ["test_1.jpg", "test_3.jpg", "test_4.jpg"], (4, 6))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_external_masks(tmp_path / "nope", ["a"], (4, 6))
