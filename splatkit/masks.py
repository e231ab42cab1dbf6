"""Candidate change masks between a rendered reference view and a real inference photo.

Conventions
-----------
- Images are numpy float arrays in [0, 1], channels last: one image (H, W, 3), a batch
  (B, H, W, 3). They are converted to torch (B, 3, H, W) only to feed a feature extractor.
- Feature maps are (d, h, w) per image or (B, d, h, w) per batch, numpy or torch.
- Masks are float32 numpy arrays in [0, 1]: (H, W) per image, (B, H, W) per batch.

The masks (paper Sec. 3.3, ``docs/DESIGN.md`` "Method facts"):

- ``D`` = sum over channels of |f_ren - f_inf| on the feature grid, min-max normalised per
  image, bicubic-upsampled to the image size and clipped to [0, 1] (bicubic overshoots).
- Feature-aware ``M_F`` = ``D`` with values below 0.5 set to 0 (continuous: 0 or [0.5, 1]).
- Feature Difference baseline = ``1(D >= 0.5)``.
- Structure-aware ``M_S`` = ``1(SSIM <= 0.5)``, SSIM map with an 11-tap Gaussian window
  (sigma 1.5) averaged over RGB, after the authors' seeded 3x3 Gaussian blur of the real image.
- Combined ``M_FS`` = ``M_F * M_S``.
"""

from __future__ import annotations

import math
import tokenize
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from scipy.ndimage import convolve1d
from skimage.metrics import structural_similarity

from splatkit.errors import InputError, MissingInputError
from splatkit.eval import THRESHOLD
from splatkit.features import FeatureExtractor

#: Range of the authors' blur sigma, drawn uniformly per view.
BLUR_SIGMA_RANGE = (0.1, 2.0)
#: File types read as masks.
MASK_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".npy")


# --------------------------------------------------------------------------------------------------
# Feature-aware masks


def _as_tensor(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    return (x if isinstance(x, torch.Tensor) else torch.from_numpy(np.asarray(x))).detach().float().cpu()


def feature_difference_batch(
    f_ren: np.ndarray | torch.Tensor, f_inf: np.ndarray | torch.Tensor, size: tuple[int, int]
) -> np.ndarray:
    """Normalised feature difference ``D`` for a batch.

    Parameters
    ----------
    f_ren, f_inf : array or tensor
        (B, d, h, w) features of the rendered and the real images.
    size : (int, int)
        Output (H, W) in pixels.

    Returns
    -------
    np.ndarray
        (B, H, W) float32 in [0, 1]. An image whose ``D`` is constant over the grid (identical
        features in particular) has no location that differs more than another: it maps to 0.
    """
    a, b = _as_tensor(f_ren), _as_tensor(f_inf)
    if a.shape != b.shape or a.ndim != 4:
        raise ValueError(f"feature maps must both be (B, d, h, w); got {tuple(a.shape)} and {tuple(b.shape)}")
    d = (a - b).abs().sum(dim=1, keepdim=True)  # (B, 1, h, w)
    lo = d.amin(dim=(2, 3), keepdim=True)
    span = d.amax(dim=(2, 3), keepdim=True) - lo
    d = torch.where(span > 0, (d - lo) / span.clamp_min(torch.finfo(d.dtype).tiny), torch.zeros_like(d))
    d = F.interpolate(d, size=tuple(size), mode="bicubic", align_corners=False)
    return d[:, 0].clamp_(0.0, 1.0).numpy().astype(np.float32)


def feature_difference(
    f_ren: np.ndarray | torch.Tensor, f_inf: np.ndarray | torch.Tensor, size: tuple[int, int]
) -> np.ndarray:
    """Normalised feature difference ``D`` of one image pair.

    Parameters
    ----------
    f_ren, f_inf : array or tensor
        (d, h, w) features of the rendered and the real image.
    size : (int, int)
        Output (H, W) in pixels.

    Returns
    -------
    np.ndarray
        (H, W) float32 in [0, 1]; see :func:`feature_difference_batch`.
    """
    return feature_difference_batch(_as_tensor(f_ren)[None], _as_tensor(f_inf)[None], size)[0]


def _cut_below(d: np.ndarray, threshold: float = THRESHOLD) -> np.ndarray:
    return np.where(d >= threshold, d, 0.0).astype(np.float32)


def feature_mask(
    f_ren: np.ndarray | torch.Tensor, f_inf: np.ndarray | torch.Tensor, size: tuple[int, int]
) -> np.ndarray:
    """Feature-aware mask ``M_F``: ``D`` with values below 0.5 set to 0.

    Parameters
    ----------
    f_ren, f_inf : array or tensor
        (d, h, w) features of the rendered and the real image.
    size : (int, int)
        Output (H, W) in pixels.

    Returns
    -------
    np.ndarray
        (H, W) float32, each value 0 or in [0.5, 1].
    """
    return _cut_below(feature_difference(f_ren, f_inf, size))


# --------------------------------------------------------------------------------------------------
# Structure-aware mask


def blur_sigma(seed: int) -> float:
    """The blur sigma of one view: uniform in [0.1, 2.0] from ``np.random.default_rng(seed)``."""
    return float(np.random.default_rng(seed).uniform(*BLUR_SIGMA_RANGE))


def gaussian_blur3(image: np.ndarray, sigma: float) -> np.ndarray:
    """3x3 Gaussian blur of an (H, W, C) image, like ``torchvision`` ``GaussianBlur(3, sigma)``.

    Taps at offsets -1, 0, 1, normalised to sum 1; borders reflected without repeating the edge
    pixel (torch "reflect" = scipy "mirror").
    """
    taps = np.exp(-0.5 * (np.array([-1.0, 0.0, 1.0]) / sigma) ** 2)
    taps /= taps.sum()
    out = convolve1d(image, taps, axis=0, mode="mirror")
    return convolve1d(out, taps, axis=1, mode="mirror")


def _check_image(img: np.ndarray, what: str) -> np.ndarray:
    img = np.asarray(img, dtype=np.float32)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"{what} must be an (H, W, 3) image, got shape {img.shape}")
    return img


def ssim_map(img_a: np.ndarray, img_b: np.ndarray) -> np.ndarray:
    """Per-pixel SSIM, Gaussian window (sigma 1.5, 11 taps), population statistics, mean over RGB.

    Parameters
    ----------
    img_a, img_b : np.ndarray
        (H, W, 3) float in [0, 1]; H and W at least 11 (the window).

    Returns
    -------
    np.ndarray
        (H, W) float32 in [-1, 1].
    """
    a, b = _check_image(img_a, "img_a"), _check_image(img_b, "img_b")
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {a.shape} vs {b.shape}")
    # skimage's window radius is int(3.5 * sigma + 0.5) = 5 -> 11 taps, as in the 3DGS SSIM.
    _, full = structural_similarity(
        a,
        b,
        full=True,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1.0,
        channel_axis=-1,
    )
    return full.mean(axis=-1).astype(np.float32)


def structure_mask(img_ren: np.ndarray, img_inf: np.ndarray, *, seed: int) -> np.ndarray:
    """Structure-aware mask ``M_S = 1(SSIM(I_ren, blur(I_inf)) <= 0.5)``.

    The *real* (inference) image is the one blurred, with a 3x3 Gaussian whose sigma is drawn
    by :func:`blur_sigma` (seed). A 3DGS render is smoothed by splatting; taking the sensor noise
    and finest texture off the photo keeps SSIM from flagging sharpness instead of structure.

    Parameters
    ----------
    img_ren, img_inf : np.ndarray
        (H, W, 3) float in [0, 1]: rendered reference view and real inference photo.
    seed : int
        Seed of the blur sigma.

    Returns
    -------
    np.ndarray
        (H, W) float32, 0 or 1.
    """
    blurred = gaussian_blur3(_check_image(img_inf, "img_inf"), blur_sigma(seed))
    return (ssim_map(img_ren, blurred) <= THRESHOLD).astype(np.float32)


# --------------------------------------------------------------------------------------------------
# All candidate masks of a set of views


@dataclass
class CandidateMasks:
    """The per-view candidate masks of ``B`` views, each (B, H, W) float32.

    Attributes
    ----------
    feature_diff : np.ndarray
        ``1(D >= 0.5)``, the "Feature Difference" baseline's binary mask (0/1).
    feature : np.ndarray
        ``M_F``, continuous (0 or [0.5, 1]).
    structure : np.ndarray
        ``M_S``, binary (0/1).
    combined : np.ndarray
        ``M_FS = M_F * M_S``, continuous (0 or [0.5, 1]).
    """

    feature_diff: np.ndarray
    feature: np.ndarray
    structure: np.ndarray
    combined: np.ndarray

    _KINDS = {"f": "feature", "s": "structure", "fs": "combined"}

    def select(self, kind: str) -> np.ndarray:
        """The masks that supervise the change channel: ``"f"`` (M_F), ``"s"`` (M_S), ``"fs"`` (M_FS)."""
        try:
            return getattr(self, self._KINDS[kind])
        except KeyError:
            raise ValueError(f"unknown mask kind {kind!r}; choose one of {', '.join(self._KINDS)}") from None

    def is_empty(self, kind: str = "fs") -> np.ndarray:
        """(B,) bool: views whose selected mask has no pixel >= 0.5."""
        return np.asarray(~(self.select(kind) >= THRESHOLD).reshape(len(self.feature), -1).any(axis=1))


def _to_batch_tensor(images: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(images, dtype=np.float32)).permute(0, 3, 1, 2)


def image_features(images: np.ndarray, extractor: FeatureExtractor, batch_size: int = 4) -> torch.Tensor:
    """Dense features of ``B`` images, ``batch_size`` per extractor call.

    Parameters
    ----------
    images : np.ndarray
        (B, H, W, 3) float in [0, 1].
    extractor : FeatureExtractor
    batch_size : int
        Images per extractor call (the extractors run in eval mode: an image's features do not
        depend on its batch mates).

    Returns
    -------
    torch.Tensor
        (B, d, h, w) float32.
    """
    images = np.asarray(images, dtype=np.float32)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be (B, H, W, 3); got {images.shape}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1; got {batch_size}")
    if len(images) == 0:
        return torch.zeros(0)
    return torch.cat([extractor(_to_batch_tensor(images[start:start + batch_size]))
                      for start in range(0, len(images), batch_size)])


def candidate_masks(
    rendered: np.ndarray,
    real: np.ndarray,
    extractor: FeatureExtractor,
    *,
    seed: int = 0,
    batch_size: int = 4,
    real_features: torch.Tensor | None = None,
) -> CandidateMasks:
    """Feature-aware, structure-aware and combined masks for ``B`` pose-aligned pairs.

    Parameters
    ----------
    rendered : np.ndarray
        (B, H, W, 3) float in [0, 1]: 3DGS_ref rendered at the inference poses.
    real : np.ndarray
        (B, H, W, 3) float in [0, 1]: the inference photos.
    extractor : FeatureExtractor
        e.g. ``get_extractor("efficientnet_lite0")``.
    seed : int
        View ``k`` blurs with seed ``seed + k`` (reproducible, different per view).
    batch_size : int
        Images per extractor call.
    real_features : torch.Tensor, optional
        (B, d, h, w) ``image_features(real, extractor)``, when the caller already has them (the
        same photos compared with two renders); computed here otherwise.

    Returns
    -------
    CandidateMasks
    """
    rendered = np.asarray(rendered, dtype=np.float32)
    real = np.asarray(real, dtype=np.float32)
    if rendered.shape != real.shape or rendered.ndim != 4 or rendered.shape[-1] != 3:
        raise ValueError(
            f"rendered and real must both be (B, H, W, 3); got {rendered.shape} and {real.shape}"
        )
    n, h, w, _ = rendered.shape
    if real_features is None:
        real_features = image_features(real, extractor, batch_size)
    elif len(real_features) != n:
        raise ValueError(f"real_features has {len(real_features)} feature maps for {n} image pairs")
    rendered_features = image_features(rendered, extractor, batch_size)
    diffs = [feature_difference_batch(rendered_features[start:start + batch_size],
                                      real_features[start:start + batch_size], (h, w))
             for start in range(0, n, batch_size)]
    d = np.concatenate(diffs) if diffs else np.zeros((0, h, w), np.float32)
    m_f = _cut_below(d)
    m_s = np.stack([structure_mask(rendered[i], real[i], seed=seed + i) for i in range(n)]) if n else d.copy()
    return CandidateMasks(
        feature_diff=(d >= THRESHOLD).astype(np.float32),
        feature=m_f,
        structure=m_s.astype(np.float32),
        combined=(m_f * m_s).astype(np.float32),
    )


# --------------------------------------------------------------------------------------------------
# Masks from files


def read_mask(path: str | Path) -> np.ndarray:
    """Read a mask or change map as (H, W) float32 in [0, 1].

    Integer images whose maximum is <= 1 are taken as 0/1 masks; otherwise values are divided by
    255 when the maximum is <= 255 (8-bit range, also when saved as 16 bit) and by 65535 above
    (16-bit range), so an 8-bit prediction binarised at 0.5 means ``>= 128``.
    Colour images use the maximum over RGB (any coloured pixel marks change); alpha is ignored.
    ``.npy`` files hold a float (H, W) map in [0, 1] (NaN reads as 0); pickled arrays are refused.

    Raises
    ------
    MissingInputError
        The file does not exist.
    InputError
        The file cannot be decoded, or holds no (H, W) image of at least one pixel.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"mask file not found: {path}")
    arr = _load_npy(path) if path.suffix.lower() == ".npy" else _load_mask_image(path)
    if arr.ndim == 3:
        arr = arr[..., :3].max(axis=-1)
    if arr.ndim != 2 or arr.size == 0:
        raise InputError(f"{path}: expected a single-channel or RGB mask of at least 1x1 pixels, got array shape "
                         f"{arr.shape}")
    if arr.dtype == bool:
        return arr.astype(np.float32)
    if np.issubdtype(arr.dtype, np.integer):
        top = int(arr.max())
        # A wide image whose values stay <= 255 is an 8-bit mask saved wide (0/255), not a
        # near-empty 16-bit map.
        scale = 1.0 if top <= 1 else (255.0 if top <= 255 else 65535.0)
        return (arr.astype(np.float32) / scale).clip(0.0, 1.0)
    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32 becomes inf, clipped to 1
        return np.nan_to_num(arr.astype(np.float32)).clip(0.0, 1.0)


def _load_mask_image(path: Path) -> np.ndarray:
    """Pixels of a mask image; alpha and other extra bands are dropped before the colour maximum."""
    from splatkit.datasets.images import DECODE_ERRORS

    try:
        with Image.open(path) as img:
            if img.mode in ("LA", "La", "PA"):
                img = img.getchannel(0)
            elif img.mode not in ("1", "L", "P", "I", "I;16", "I;16L", "I;16B", "F", "RGB", "RGBA"):
                img = img.convert("RGB")  # CMYK, YCbCr, LAB, HSV: compare colours, not raw bands
            return np.array(img)
    except DECODE_ERRORS as err:
        raise InputError(f"cannot read mask {path}: {err}; re-export it or remove it from the folder") from err


def _load_npy(path: Path) -> np.ndarray:
    """A numeric ``.npy`` array; its header's shape is checked against the file size before loading."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, _, dtype = read_header(f)
            data_bytes = Path(path).stat().st_size - f.tell()
    except (ValueError, OSError, EOFError, SyntaxError, TypeError, tokenize.TokenError, RecursionError) as err:
        # numpy parses the header with ast and tokenize, which raise their own errors on damaged text
        raise InputError(f"{path}: not a readable .npy file ({err}); save it with numpy.save") from err
    if dtype.hasobject or dtype.kind not in "biuf":
        raise InputError(f"{path}: holds {dtype} values; a mask .npy must hold numbers (pickled objects are refused)")
    if math.prod(shape) * dtype.itemsize > data_bytes:
        raise InputError(f"{path}: the header claims a {shape} {dtype} array but the file holds only {data_bytes} "
                         "bytes of data: it is truncated; save it again")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise InputError(f"{path}: not a readable .npy file ({err}); save it with numpy.save") from err


def resize_nearest(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of an (h, w) array to ``size`` = (H, W), pixel-centre sampling."""
    h, w = mask.shape
    rows = np.minimum(((np.arange(size[0]) + 0.5) * h / size[0]).astype(int), h - 1)
    cols = np.minimum(((np.arange(size[1]) + 0.5) * w / size[1]).astype(int), w - 1)
    return mask[rows[:, None], cols[None, :]]


def index_by_stem(directory: str | Path, suffixes: Sequence[str] = MASK_SUFFIXES) -> dict[str, Path]:
    """Mask files of a folder keyed by file stem.

    Raises
    ------
    MissingInputError
        The folder does not exist.
    InputError
        Two files share a stem (``a.png`` and ``a.jpg``): which one is meant is ambiguous.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise MissingInputError(f"mask folder {directory} does not exist")
    found: dict[str, Path] = {}
    for path in sorted(directory.iterdir()):
        if not path.is_file() or path.suffix.lower() not in suffixes:
            continue
        if path.stem in found:
            raise InputError(
                f"{directory}: two masks for stem {path.stem!r}: {found[path.stem].name}, {path.name}; "
                "remove one of them"
            )
        found[path.stem] = path
    return found


def load_external_masks(directory: str | Path, names: list[str], size: tuple[int, int]) -> np.ndarray:
    """Per-view masks of another method (``--masks external:DIR``), in view order.

    Parameters
    ----------
    directory : str or Path
        Folder of mask images, matched to views by file stem (``test_001.png`` serves the view
        ``test_001.jpg``); any extension of :data:`MASK_SUFFIXES`, 8 or 16 bit, 0/255 or 0/1.
    names : list of str
        View (image) names, with or without extension.
    size : (int, int)
        (H, W) of the views; masks of another size are resized (nearest).

    Returns
    -------
    np.ndarray
        (B, H, W) float32 in [0, 1].

    Raises
    ------
    MissingInputError
        The folder is missing, or holds no mask for some views (their stems are named).
    InputError
        A mask cannot be read, or two files share a stem.
    """
    found = index_by_stem(directory)
    stems = [Path(name).stem for name in names]
    missing = [s for s in stems if s not in found]
    if missing:
        raise MissingInputError(
            f"{directory}: no mask for {len(missing)} of {len(stems)} views: {', '.join(missing)}; add a mask "
            "file named after each view (e.g. test_001.png for test_001.jpg)"
        )
    out = np.zeros((len(stems), *size), np.float32)
    for i, stem in enumerate(stems):
        mask = read_mask(found[stem])
        out[i] = mask if mask.shape == tuple(size) else resize_nearest(mask, size)
    return out
