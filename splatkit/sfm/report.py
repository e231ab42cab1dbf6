"""Per-image registration reports, the ``registration.json`` file and progress lines."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass
class ImageReport:
    """Outcome for one input image.

    Attributes
    ----------
    name : str
        Name in the instance's ``images/`` folder.
    set : str
        ``"reference"`` or ``"inference"``.
    registered : bool
    n_inliers : int or None
        2D-3D correspondences of the image in the final bundle-adjusted model (None if unregistered).
    reprojection_error : float or None
        Mean reprojection error of those correspondences, pixels in the original image.
    source : str
        The input file.
    note : str
        Why an image is unregistered (best verified match count to a registered image).
    """

    name: str
    set: str
    registered: bool
    n_inliers: int | None
    reprojection_error: float | None
    source: str = ""
    note: str = ""


@dataclass
class RegistrationResult:
    """What :func:`register` produced.

    Attributes
    ----------
    instance_dir : Path
        The PASLCD-layout instance folder (``images/``, ``sparse/0/``, ``registration.json``).
    reports : list[ImageReport]
        One per input image, reference images first.
    n_points : int
        3D points in ``sparse/0``.
    timings : dict[str, float]
        Seconds per stage.
    reference_drift : float
        Largest change of a reference camera centre during inference registration (0 when the
        reference frames are held fixed, as they should be).
    reference_mapping : dict or None
        The reference mappers tried and the one kept (``registration.json``'s ``reference_mapping``).
    """

    instance_dir: Path
    reports: list[ImageReport]
    n_points: int
    timings: dict[str, float] = field(default_factory=dict)
    reference_drift: float = 0.0
    reference_mapping: dict | None = None

    def unregistered(self, which: str = "inference") -> list[str]:
        """Names of unregistered images of ``which`` (``"reference"``, ``"inference"`` or ``"all"``)."""
        return [r.name for r in self.reports if not r.registered and which in ("all", r.set)]


def read_report(instance_dir) -> tuple[RegistrationResult, dict]:
    """The result and the settings of a finished registration, from its ``registration.json``.

    Raises
    ------
    ValueError
        When the file is missing or is not a registration report.
    """
    path = Path(instance_dir) / "registration.json"
    try:
        doc = json.loads(path.read_text())
        reports = [ImageReport(**r) for r in doc["images"]]
        result = RegistrationResult(Path(instance_dir), reports, doc["n_points"], doc.get("timings_s", {}),
                                    doc["reference_drift"], doc.get("reference_mapping"))
    except FileNotFoundError:
        raise ValueError(f"{path}: not found (is {instance_dir} an instance written by `splatkit register`?)") from None
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a registration report ({err}); register the instance again") from None
    return result, doc.get("settings", {})


def _say(progress: bool, msg: str) -> None:
    if progress:
        print(f"[register] {msg}", file=sys.stderr, flush=True)


def _check_outcome(reports: list[ImageReport]) -> None:
    inf = [r for r in reports if r.set == "inference"]
    if not any(r.registered for r in inf):
        reasons = "; ".join(f"{r.name}: {r.note}" for r in inf[:5])
        raise ValueError(
            f"none of the {len(inf)} inference images could be registered into the reference "
            f"reconstruction ({reasons}). The inference photos must share views of the same scene "
            "with the reference photos"
        )


def _write_report(path: Path, reports, n_points, n_pruned, drift, timings, reference_mapping=None,
                  **settings) -> None:
    doc = {
        "strategy": "reference-only mapping (incremental and/or global, see reference_mapping), then inference "
        "registration with fixed reference frames and cameras (pycolmap incremental_mapping, fix_existing_frames)",
        "settings": settings,
        "reference_mapping": reference_mapping,
        "n_points": n_points,
        "n_points_dropped_inference_only": n_pruned,
        "reference_drift": drift,
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
        "unregistered": [r.name for r in reports if not r.registered],
        "images": [asdict(r) for r in reports],
    }
    path.write_text(json.dumps(_finite_or_null(doc), indent=1, allow_nan=False, default=str) + "\n")


def _finite_or_null(value):
    """``value`` with every NaN or infinite float (a metric of an image or model that has none) as None (JSON null)."""
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _summarise(result: RegistrationResult, progress: bool) -> None:
    if not progress:
        return
    for which in ("reference", "inference"):
        rs = [r for r in result.reports if r.set == which]
        ok = [r for r in rs if r.registered]
        _say(True, f"{which}: {len(ok)}/{len(rs)} registered")
    for r in result.reports:
        if not r.registered:
            _say(True, f"  SKIPPED {r.set} {r.name} ({r.source}): {r.note}")
    _say(True, f"wrote {result.instance_dir} ({result.n_points} points)")
