"""SfM benchmark: pose-agnostic registration of every suite instance against its true poses.

For each ``<suite>/<Scene>/Instance_k`` the images are split into raw reference / inference
folders (as a user would have them), :func:`splatkit.sfm.register` rebuilds the instance from
them, and the recovered poses are compared with the true ones after a Sim(3) alignment of the
camera centres. The registered instance (with the suite's ``gt_mask/`` copied in) is kept.

With ``--detect`` the change pipeline then runs on the SfM instance and on the true-pose instance
with identical settings and both are scored on the same views (:mod:`splatkit.bench.sfm_detect`).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from splatkit.cameras import camera_extent
from splatkit.change import DetectConfig
from splatkit.datasets.colmap import read_model
from splatkit.datasets.images import IMAGE_EXTENSIONS
from splatkit.datasets.paslcd import is_inference_name
from splatkit.provenance import provenance
from splatkit.sfm import RegistrationResult, align_to_reference, register

from .sfm_detect import _json_safe, _pct, check_reusable, detect_pair, relative_pct


def instance_name(instance_dir) -> str:
    """``"<Scene>/<Instance>"`` of an instance folder."""
    instance_dir = Path(instance_dir)
    return f"{instance_dir.parent.name}/{instance_dir.name}"


def image_counts(instance_dir) -> dict[str, int]:
    """Reference / inference images in an instance's ``images/`` (``n_reference_total``, ``n_inference_total``)."""
    names = [p.name for p in (Path(instance_dir) / "images").iterdir()
             if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")]
    n_inf = sum(map(is_inference_name, names))
    return {"n_reference_total": len(names) - n_inf, "n_inference_total": n_inf}


def find_instances(suite_root) -> list[Path]:
    """Instance folders (holding ``images/`` and ``sparse/0``) under a suite root, sorted."""
    root = Path(suite_root)
    found = sorted(p.parent for p in root.glob("*/*/images") if (p.parent / "sparse" / "0").is_dir())
    if not found:
        raise FileNotFoundError(
            f"no instances (<Scene>/<Instance>/images + sparse/0) under {root}; "
            "generate one with `splatkit synth --out DIR`"
        )
    return found


def register_instance(instance_dir, out, **register_kwargs) -> RegistrationResult:
    """Rebuild one instance from its raw images with SfM; ``gt_mask/`` is copied alongside.

    Parameters
    ----------
    instance_dir : Path
        A PASLCD-layout instance (its poses are ignored).
    out : Path
        The registered instance to write (its raw folders go to ``out.parent / ".raw_<name>"``).
    **register_kwargs
        Passed to :func:`splatkit.sfm.register` (``keep_size=True`` by default so the undistorted
        images stay pixel-aligned with the ground-truth masks).
    """
    instance_dir, out = Path(instance_dir), Path(out)
    raw = out.parent / f".raw_{out.name}"
    shutil.rmtree(raw, ignore_errors=True)
    for sub in ("ref", "inf"):
        (raw / sub).mkdir(parents=True)
    for p in sorted((instance_dir / "images").iterdir()):
        shutil.copy(p, raw / ("inf" if is_inference_name(p.name) else "ref") / p.name)
    register_kwargs.setdefault("keep_size", True)
    register_kwargs.setdefault("overwrite", True)
    try:
        result = register(raw / "ref", raw / "inf", out, **register_kwargs)
    finally:
        shutil.rmtree(raw, ignore_errors=True)
    if (instance_dir / "gt_mask").is_dir():
        shutil.copytree(instance_dir / "gt_mask", out / "gt_mask", dirs_exist_ok=True)
    return result


def pose_errors(registered_dir, truth_dir) -> dict:
    """Median / max rotation (deg) and centre error (fraction of the true camera extent) per set."""
    truth = read_model(Path(truth_dir) / "sparse" / "0").cameras
    est = read_model(Path(registered_dir) / "sparse" / "0").cameras
    _, _, _, errors = align_to_reference(est, truth)
    extent = camera_extent(truth)
    row: dict[str, Any] = {"extent": extent}
    for which in ("reference", "inference"):
        errs = [e for n, e in errors.items() if is_inference_name(n) == (which == "inference")]
        rot = [e["rotation_deg"] for e in errs] or [float("nan")]
        cen = [e["center"] / extent for e in errs] or [float("nan")]
        row[which] = {
            "rotation_deg_median": float(np.median(rot)),
            "rotation_deg_max": float(np.max(rot)),
            "center_rel_median": float(np.median(cen)),
            "center_rel_max": float(np.max(cen)),
        }
    return row


def reuse_registration(dest, register_kwargs: dict):
    """The :class:`RegistrationResult` of ``dest`` when registered with the same settings, else None.

    The settings compared are those ``registration.json`` records (matcher, mapper, camera options)
    that ``register_kwargs`` also sets. Raises ``ValueError`` when one differs (``dest`` would be
    overwritten).
    """
    from splatkit.sfm.report import read_report

    if not (Path(dest) / "registration.json").is_file():
        return None
    result, settings = read_report(dest)
    diff = [f"{k} {v!r} there, {register_kwargs[k]!r} now" for k, v in settings.items()
            if k in register_kwargs and v != register_kwargs[k]]
    if diff:
        raise ValueError(f"{dest} was registered with other settings ({'; '.join(diff)}): pass the same options "
                         "or another --out")
    return result


def register_row(instance_dir, dest, *, reuse: bool = False, **register_kwargs) -> dict:
    """Register one instance and measure its pose errors: one row of the table.

    Parameters
    ----------
    instance_dir : Path
        The true-pose instance.
    dest : Path
        The registered instance to write.
    reuse : bool
        Keep ``dest`` when it holds a registration made with the same settings
        (:func:`reuse_registration`; ``seconds`` is then its recorded stage time).
    **register_kwargs
        Passed to :func:`register_instance`.

    Returns
    -------
    dict
        ``instance``, ``truth_dir``, ``instance_dir`` (the registered instance), image totals,
        registered counts, ``unregistered``, ``reference_mapping`` (the mappers tried and the one kept),
        pose errors, ``seconds``; or ``error`` when
        registration failed.
    """
    t0 = time.perf_counter()
    row = {"instance": instance_name(instance_dir), "truth_dir": str(instance_dir), "instance_dir": str(dest),
           **image_counts(instance_dir)}
    reused = None
    try:
        reused = reuse_registration(dest, register_kwargs) if reuse else None
        res = reused or register_instance(instance_dir, dest, **register_kwargs)
    except ValueError as err:  # one failing instance must not hide the others' numbers
        row["error"] = str(err)
    else:
        row.update(
            n_reference=sum(r.set == "reference" and r.registered for r in res.reports),
            n_inference=sum(r.set == "inference" and r.registered for r in res.reports),
            unregistered=res.unregistered("all"),
            n_points=res.n_points,
            reference_drift=res.reference_drift,
            reference_mapping=res.reference_mapping,
            **pose_errors(dest, instance_dir),
        )
    row["seconds"] = time.perf_counter() - t0
    if reused is not None:
        row.update(reused=True, seconds=sum(reused.timings.values()))
    return row


def bench_sfm(
    suite_root: str | os.PathLike,
    out: str | os.PathLike,
    *,
    instances: list[str] | None = None,
    progress: bool = False,
    detect: DetectConfig | None = None,
    true_runs: str | os.PathLike | None = None,
    reuse: bool = False,
    **register_kwargs,
) -> list[dict]:
    """Register every instance of a suite from raw folders, measure the pose errors, optionally detect.

    Parameters
    ----------
    suite_root : Path
        Suite root (``<Scene>/Instance_k`` folders with true poses).
    out : Path
        Output root; registered instances go to ``out/<Scene>/<Instance>``, SfM-pose runs to
        ``out/sfm_runs/<Scene>/<Instance>`` and the table to ``out/sfm.json`` (rewritten after
        every instance: ``instances``, the rows so far, with ``provenance``, ``git_commit`` and
        ``git_dirty``).
    instances : list[str], optional
        ``"Scene/Instance_k"`` names to run (default: all).
    progress : bool
        Print one line per instance (and the registration stages).
    detect : DetectConfig, optional
        The detect configuration: run the change
        pipeline on both instances of every registered one (:func:`detect_pair`).
    true_runs : Path, optional
        Root of the true-pose runs, ``true_runs/<Scene>/<Instance>`` (default ``out/true_runs``).
    reuse : bool
        Keep instances already registered under ``out`` with the same settings (:func:`register_row`).
    **register_kwargs
        Passed to :func:`register_instance`.

    Returns
    -------
    list[dict]
        One :func:`register_row` per instance, with ``detect`` (:func:`detect_pair`) when asked.
    """
    out = Path(out)
    true_runs = Path(true_runs) if true_runs else out / "true_runs"
    selected = [d for d in find_instances(suite_root) if not instances or instance_name(d) in instances]
    if detect is not None:  # before any registration: a clash must not cost hours first
        for inst in selected:
            check_reusable(true_runs / instance_name(inst), detect, inst)
    prov = provenance({"register": register_kwargs, "reuse": reuse, "instances": instances,
                       "detect": detect.to_dict() if detect is not None else None})
    rows = []
    for inst in selected:
        name = instance_name(inst)
        row = register_row(inst, out / name, reuse=reuse, progress=progress, **register_kwargs)
        if progress:
            print(format_row(row), flush=True)
        if detect is not None and "error" not in row:
            row["detect"] = detect_pair(row, detect, true_runs / name, out / "sfm_runs" / name)
            if progress:
                print(format_detect(row["detect"]), flush=True)
        rows.append(row)
        out.mkdir(parents=True, exist_ok=True)
        doc = {"git_commit": prov["git_commit"], "git_dirty": prov["git_dirty"], "provenance": prov, "instances": rows}
        (out / "sfm.json").write_text(json.dumps(_json_safe(doc), indent=1, default=str) + "\n")
    return rows


def format_row(row: dict) -> str:
    """One progress line: registered counts, median pose errors and time, or the failure."""
    if "error" in row:
        return f"{row['instance']:<24} FAILED: {row['error'][:120]}"
    ref, inf = row["reference"], row["inference"]
    mapper = (row.get("reference_mapping") or {}).get("chosen", "?")
    return (
        f"{row['instance']:<24} ref {row['n_reference']:>3} inf {row['n_inference']:>3}  {mapper:<11}  "
        f"rot med {ref['rotation_deg_median']:.2f}/{inf['rotation_deg_median']:.2f} deg  "
        f"centre med {100 * ref['center_rel_median']:.2f}/{100 * inf['center_rel_median']:.2f} % extent  "
        f"{row['seconds']:.1f} s"
    )


def format_detect(det: dict) -> str:
    """One progress line of :func:`detect_pair`: the final method's mIoU on both runs, or the failure."""
    if "error" in det:
        return f"{'':<24} detect FAILED: {det['error'][:120]}"
    method = list(det["true"])[-1]
    true, sfm = det["true"][method]["miou"], det["sfm"][method]["miou"]
    return (f"{'':<24} {method} mIoU true {true:.3f} / SfM {sfm:.3f} ({_pct(relative_pct(true, sfm))}) "
            f"on {len(det['views'])} views")
