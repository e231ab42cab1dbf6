"""The Gaussian set of a 3DGS model, its initialisation from points, and PLY I/O.

Parameters are stored unconstrained, as in 3DGS: log-scales, opacity logits, raw quaternions
(``w, x, y, z``; normalised when used) and spherical-harmonic coefficients whose degree-0 term plus
0.5 is the colour. The optional change channels of MV-3DCD are a change value ``c̃`` modelled with
its own SH degree (default 0, so one scalar per Gaussian) and a change-opacity logit ``α̃``.

The PLY layout is the one of the reference 3DGS implementation, so files open in common splat
viewers: ``x y z nx ny nz f_dc_0..2 f_rest_0..44 opacity scale_0..2 rot_0..3``, followed by
``change_0..K-1 change_opacity`` when the change channels are present. ``f_rest`` is stored
channel-major (all red coefficients, then green, then blue).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from splatkit.errors import InputError, MissingInputError
from splatkit.io import atomic_output
from splatkit.ply_checks import PLY_FIX, ply_columns, ply_indexed, ply_vertices
from splatkit.vector_math import initialise_on_one_thread

initialise_on_one_thread()  # before any multi-threaded torch exp: see splatkit.vector_math

SH_C0 = 0.28209479177387814


def num_sh_bases(degree: int) -> int:
    """Number of SH coefficients per channel up to ``degree``: ``(degree + 1)²``."""
    if not 0 <= degree <= 3:
        raise ValueError(f"SH degree must be in 0..3, got {degree}")
    return (degree + 1) ** 2


def rgb_to_sh(rgb: torch.Tensor | np.ndarray):
    """Degree-0 SH coefficient whose colour (``SH_C0 * c + 0.5``) equals ``rgb``."""
    return (rgb - 0.5) / SH_C0


def _all_finite(value: torch.Tensor) -> bool:
    """No NaN or infinity in ``value``; on the CPU through numpy, whose vectorised check is ~10x torch's."""
    if value.device.type == "cpu" and value.dtype in (torch.float32, torch.float64):
        return bool(np.isfinite(value.detach().numpy()).all())
    return bool(torch.isfinite(value).all())


def _dc_at_least(value: float, dtype: torch.dtype) -> torch.Tensor:
    """The degree-0 coefficient nearest ``rgb_to_sh(value)`` whose colour is not below ``value``.

    ``SH_C0 * rgb_to_sh(0) + 0.5`` rounds to -6e-8 in float32; the clamp at 0 then blocks the
    gradient of a change value initialised at 0 forever.
    """
    dc = torch.tensor(rgb_to_sh(np.float64(value)), dtype=dtype)
    while float(SH_C0 * dc + 0.5) < value:
        dc = torch.nextafter(dc, torch.tensor(float("inf"), dtype=dtype))
    return dc


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclass
class Gaussians:
    """A set of N 3D Gaussians.

    Attributes
    ----------
    means : (N, 3) float32
        Centres in world units.
    log_scales : (N, 3) float32
        Natural log of the standard deviations along the local axes.
    quats : (N, 4) float32
        Rotations as quaternions ``(w, x, y, z)``, not necessarily unit length.
    opacity_logits : (N,) float32
        Opacity before the sigmoid.
    sh_dc : (N, 3) float32
        Degree-0 SH coefficient per colour channel.
    sh_rest : (N, K - 1, 3) float32
        Higher SH coefficients, ``K = (sh_degree + 1)²`` (``K - 1 = 0`` for degree 0).
    change : (N, Kc) float32 or None
        SH coefficients of the change value c̃, ``Kc = (change_sh_degree + 1)²``; value is
        ``max(SH(dir) + 0.5, 0)`` like a colour channel.
    change_opacity_logits : (N,) float32 or None
        Change opacity α̃ before the sigmoid.
    """

    means: torch.Tensor
    log_scales: torch.Tensor
    quats: torch.Tensor
    opacity_logits: torch.Tensor
    sh_dc: torch.Tensor
    sh_rest: torch.Tensor
    change: torch.Tensor | None = None
    change_opacity_logits: torch.Tensor | None = None

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        expect = {
            "means": (n, 3), "log_scales": (n, 3), "quats": (n, 4), "opacity_logits": (n,), "sh_dc": (n, 3),
        }
        for name, shape in expect.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"Gaussians.{name} must have shape {shape}, got {tuple(getattr(self, name).shape)}")
        if self.sh_rest.ndim != 3 or self.sh_rest.shape[0] != n or self.sh_rest.shape[2] != 3:
            raise ValueError(f"Gaussians.sh_rest must have shape (N, K-1, 3), got {tuple(self.sh_rest.shape)}")
        _ = self.sh_degree  # raises on a bad coefficient count
        if (self.change is None) != (self.change_opacity_logits is None):
            raise ValueError("Gaussians: change and change_opacity_logits must be given together")
        if self.change is not None:
            if self.change.ndim != 2 or self.change.shape[0] != n:
                raise ValueError(f"Gaussians.change must have shape (N, Kc), got {tuple(self.change.shape)}")
            assert self.change_opacity_logits is not None  # given together with change (checked above)
            if tuple(self.change_opacity_logits.shape) != (n,):
                raise ValueError("Gaussians.change_opacity_logits must have shape (N,)")
            _ = self.change_sh_degree

    # ----------------------------------------------------------------- properties
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        """Largest SH degree stored (0..3)."""
        k = self.sh_rest.shape[1] + 1
        degree = round(math.sqrt(k)) - 1
        if (degree + 1) ** 2 != k or not 0 <= degree <= 3:
            raise ValueError(f"Gaussians.sh_rest holds {k - 1} coefficients; expected 0, 3, 8 or 15")
        return degree

    @property
    def has_change(self) -> bool:
        return self.change is not None

    @property
    def change_sh_degree(self) -> int:
        if self.change is None:
            raise ValueError("these Gaussians have no change channels")
        k = self.change.shape[1]
        degree = round(math.sqrt(k)) - 1
        if (degree + 1) ** 2 != k or not 0 <= degree <= 3:
            raise ValueError(f"Gaussians.change holds {k} coefficients; expected 1, 4, 9 or 16")
        return degree

    @property
    def sh(self) -> torch.Tensor:
        """(N, K, 3) all SH coefficients, degree 0 first."""
        return torch.cat([self.sh_dc[:, None, :], self.sh_rest], dim=1)

    @property
    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def device(self) -> torch.device:
        return self.means.device

    def tensors(self) -> dict[str, torch.Tensor]:
        """The parameter tensors by field name (change fields only when present)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def to(self, device) -> Gaussians:
        return replace(self, **{k: v.to(device) for k, v in self.tensors().items()})

    def detach(self) -> Gaussians:
        return replace(self, **{k: v.detach().clone() for k, v in self.tensors().items()})

    def subset(self, index: torch.Tensor) -> Gaussians:
        """The Gaussians selected by a boolean mask or an index tensor."""
        return replace(self, **{k: v[index] for k, v in self.tensors().items()})

    @classmethod
    def concat(cls, parts: Sequence[Gaussians]) -> Gaussians:
        """One set holding the Gaussians of ``parts`` in order (same fields and shapes in each)."""
        names = parts[0].tensors()
        if any(p.tensors().keys() != names.keys() for p in parts):
            raise ValueError("Gaussians.concat: the parts differ in their fields (change channels in only some)")
        return cls(**{k: torch.cat([p.tensors()[k] for p in parts]) for k in names})

    def check_finite(self) -> None:
        """Raise ``ValueError`` naming the first parameter that holds NaN or infinity."""
        for name, value in self.tensors().items():
            if not _all_finite(value):
                bad = int((~torch.isfinite(value)).flatten(1).any(1).sum()) if value.ndim > 1 else int(
                    (~torch.isfinite(value)).sum())
                raise ValueError(f"Gaussians.{name} has non-finite values in {bad} of {len(self)} Gaussians")

    def with_change(self, sh_degree: int = 0, *, value: float = 0.0, opacity: float = 0.1) -> Gaussians:
        """A copy with fresh change channels: c̃ = ``value`` everywhere, α̃ = ``opacity``."""
        n = len(self)
        change = torch.zeros(n, num_sh_bases(sh_degree), dtype=self.means.dtype, device=self.device)
        change[:, 0] = _dc_at_least(value, self.means.dtype)
        alpha = torch.full((n,), logit(opacity), dtype=self.means.dtype, device=self.device)
        return replace(self.detach(), change=change, change_opacity_logits=alpha)

    # ----------------------------------------------------------------- construction
    @classmethod
    def empty(cls, sh_degree: int = 3, *, device="cpu") -> Gaussians:
        z = lambda *s: torch.zeros(*s, device=device)  # noqa: E731
        return cls(z(0, 3), z(0, 3), z(0, 4), z(0), z(0, 3), z(0, num_sh_bases(sh_degree) - 1, 3))

    @classmethod
    def from_points(
        cls,
        points: np.ndarray,
        colors: np.ndarray | None = None,
        *,
        sh_degree: int = 3,
        opacity: float = 0.1,
        device="cpu",
    ) -> Gaussians:
        """Isotropic Gaussians at ``points`` as 3DGS initialises them.

        Parameters
        ----------
        points : (N, 3) float
            Positions.
        colors : (N, 3) float in [0, 1] or uint8, optional
            Colours; grey when absent.
        sh_degree : int
            Largest SH degree to allocate (coefficients above 0 start at zero).
        opacity : float
            Initial opacity.

        Notes
        -----
        The scale is the root of the mean squared distance to the 3 nearest neighbours
        (scipy's cKDTree), clamped below at 1e-7 as in 3DGS.
        """
        from scipy.spatial import cKDTree

        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise ValueError(f"from_points needs a non-empty (N, 3) array, got shape {points.shape}")
        if colors is None:
            colors = np.full_like(points, 0.5)
        colors = np.asarray(colors)
        if colors.dtype == np.uint8:
            colors = colors / 255.0
        n = len(points)
        k = min(4, n)
        if k > 1:
            dist, _ = cKDTree(points).query(points, k=k)
            mean_sq = (dist[:, 1:] ** 2).mean(1)
        else:
            mean_sq = np.ones(n)
        scale = np.sqrt(np.clip(mean_sq, 1e-7, None))
        f32 = dict(dtype=torch.float32, device=device)
        quats = torch.zeros(n, 4, **f32)
        quats[:, 0] = 1.0
        return cls(
            means=torch.tensor(points, **f32),
            log_scales=torch.tensor(np.log(scale), **f32)[:, None].repeat(1, 3),
            quats=quats,
            opacity_logits=torch.full((n,), logit(opacity), **f32),
            sh_dc=torch.tensor(rgb_to_sh(colors), **f32),
            sh_rest=torch.zeros(n, num_sh_bases(sh_degree) - 1, 3, **f32),
        )

    # ----------------------------------------------------------------- PLY
    def save_ply(self, path: str | os.PathLike) -> Path:
        """Write the standard 3DGS PLY (binary little-endian float32); atomic (temp file + rename)."""
        from plyfile import PlyData, PlyElement

        path = Path(path)
        cols = self.ply_columns()
        data = np.empty(len(self), dtype=[(name, "f4") for name in cols])
        for name, values in cols.items():
            data[name] = values
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(path) as tmp:
            PlyData([PlyElement.describe(data, "vertex")]).write(str(tmp))
        return path

    def ply_columns(self) -> dict[str, np.ndarray]:
        g = self.detach().to("cpu")
        n = len(g)
        cols: dict[str, np.ndarray] = {}
        for i, axis in enumerate("xyz"):
            cols[axis] = g.means[:, i].numpy()
        for axis in ("nx", "ny", "nz"):
            cols[axis] = np.zeros(n, np.float32)
        for i in range(3):
            cols[f"f_dc_{i}"] = g.sh_dc[:, i].numpy()
        rest = g.sh_rest.transpose(1, 2).reshape(n, -1).numpy()  # channel-major as in 3DGS
        for i in range(rest.shape[1]):
            cols[f"f_rest_{i}"] = rest[:, i]
        cols["opacity"] = g.opacity_logits.numpy()
        for i in range(3):
            cols[f"scale_{i}"] = g.log_scales[:, i].numpy()
        for i in range(4):
            cols[f"rot_{i}"] = g.quats[:, i].numpy()
        if g.change is not None:
            for i in range(g.change.shape[1]):
                cols[f"change_{i}"] = g.change[:, i].numpy()
            assert g.change_opacity_logits is not None  # a model has both change fields or neither
            cols["change_opacity"] = g.change_opacity_logits.numpy()
        return cols

    @classmethod
    def load_ply(cls, path: str | os.PathLike, *, device="cpu") -> Gaussians:
        """Read a standard 3DGS PLY (with change attributes when present).

        Raises
        ------
        MissingInputError
            The file does not exist.
        InputError
            The file is not a readable PLY, its header claims more records than the file holds, it
            lacks a required attribute, or a vertex holds NaN, infinity or a zero rotation.
        """
        path = Path(path)
        if not path.is_file():
            raise MissingInputError(f"{path}: no such PLY file")
        vertex = ply_vertices(path)
        names = set(vertex.dtype.names or ())
        required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", *(f"scale_{i}" for i in range(3)),
                    *(f"rot_{i}" for i in range(4))]
        missing = [r for r in required if r not in names]
        if missing:
            raise InputError(f"{path}: not a 3DGS PLY, missing vertex attributes {missing}; {PLY_FIX}")
        n = len(vertex)
        n_rest = ply_indexed(path, names, "f_rest_")
        if n_rest % 3 or (n_rest // 3 + 1) not in (1, 4, 9, 16):
            raise InputError(f"{path}: {n_rest} f_rest attributes; expected 0, 9, 24 or 45; {PLY_FIX}")
        n_change = ply_indexed(path, names, "change_")
        if n_change and "change_opacity" not in names:
            raise InputError(f"{path}: has change_* attributes but no change_opacity; {PLY_FIX}")
        if n_change and (round(math.sqrt(n_change)) ** 2 != n_change or n_change > 16):
            raise InputError(f"{path}: {n_change} change_* attributes; expected 1, 4, 9 or 16; {PLY_FIX}")

        def stack(keys):
            return torch.from_numpy(ply_columns(path, vertex, keys)).to(device)

        quats = stack([f"rot_{i}" for i in range(4)])
        zero = (quats.abs().sum(1) == 0).nonzero()
        if len(zero):
            raise InputError(f"{path}: vertex {int(zero[0])} has a zero rotation quaternion (rot_0..3 all 0), as "
                             f"have {len(zero)} of {n} vertices: it cannot be normalised; {PLY_FIX}")
        rest = stack([f"f_rest_{i}" for i in range(n_rest)]) if n_rest else torch.zeros(n, 0, device=device)
        change = change_opacity = None
        if n_change:
            change = stack([f"change_{i}" for i in range(n_change)])
            change_opacity = stack(["change_opacity"])[:, 0]
        return cls(
            means=stack(["x", "y", "z"]),
            log_scales=stack([f"scale_{i}" for i in range(3)]),
            quats=quats,
            opacity_logits=stack(["opacity"])[:, 0],
            sh_dc=stack([f"f_dc_{i}" for i in range(3)]),
            sh_rest=rest.reshape(n, 3, n_rest // 3).transpose(1, 2).contiguous(),
            change=change,
            change_opacity_logits=change_opacity,
        )
