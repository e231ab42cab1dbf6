"""SfM benchmark: pose-agnostic registration of every suite instance against its true poses.

For each ``<suite>/<Scene>/Instance_k`` the images are split into raw reference / inference
folders (as a user would have them), :func:`splatkit.sfm.register` rebuilds the instance from
them, and the recovered poses are compared with the true ones after a Sim(3) alignment of the
camera centres. The registered instance (with the suite's ``gt_mask/`` copied in) is kept.

With ``--detect`` the change pipeline (:func:`splatkit.commands.detect.run_detect`, the code path
of ``splatkit detect`` and ``splatkit bench suite``) then runs on the SfM instance and on the
true-pose instance with identical settings. Both runs are scored on the same inference views, the
ones SfM registered, and ``OUT/sfm_detect.{md,json}`` put each method's mIoU / F1 side by side
with the relative difference of the SfM run.
"""

from __future__ import annotations

import json
import math
import shlex
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from splatkit.cameras import camera_extent
from splatkit.datasets.colmap import read_model
from splatkit.datasets.images import IMAGE_EXTENSIONS
from splatkit.datasets.paslcd import Instance, is_inference_name
from splatkit.metrics import json_value, to_markdown
from splatkit.sfm import RegistrationResult, align_to_reference, register

DESCRIPTION = "SfM (pycolmap) poses from raw folders vs the synthetic suite's true poses (--detect: change metrics)"

#: The two runs of an instance: true poses, SfM poses.
SIDES = ("true", "sfm")
#: Scores compared, with their table labels.
METRICS = {"miou": "mIoU", "mf1": "F1"}
#: Methods of the Markdown table besides the run's final one (the JSON holds every method).
TABLE_METHODS = ("Feature Diff", "Per-view F&S")
#: Target of the benchmark: the final method on SfM poses within this many % of the true-pose result, on average.
TARGET_PCT = 10.0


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
    row = {"extent": extent}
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


def register_row(instance_dir, dest, **register_kwargs) -> dict:
    """Register one instance and measure its pose errors: one row of the table.

    Parameters
    ----------
    instance_dir : Path
        The true-pose instance.
    dest : Path
        The registered instance to write.
    **register_kwargs
        Passed to :func:`register_instance`.

    Returns
    -------
    dict
        ``instance``, ``truth_dir``, ``instance_dir`` (the registered instance), image totals,
        registered counts, ``unregistered``, pose errors, ``seconds``; or ``error`` when
        registration failed.
    """
    t0 = time.perf_counter()
    row = {"instance": instance_name(instance_dir), "truth_dir": str(instance_dir), "instance_dir": str(dest),
           **image_counts(instance_dir)}
    try:
        res = register_instance(instance_dir, dest, **register_kwargs)
    except ValueError as err:  # one failing instance must not hide the others' numbers
        row["error"] = str(err)
    else:
        row.update(
            n_reference=sum(r.set == "reference" and r.registered for r in res.reports),
            n_inference=sum(r.set == "inference" and r.registered for r in res.reports),
            unregistered=res.unregistered("all"),
            n_points=res.n_points,
            reference_drift=res.reference_drift,
            **pose_errors(dest, instance_dir),
        )
    row["seconds"] = time.perf_counter() - t0
    return row


def bench_sfm(
    suite_root,
    out,
    *,
    instances: list[str] | None = None,
    progress: bool = False,
    detect=None,
    true_runs=None,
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
        every instance).
    instances : list[str], optional
        ``"Scene/Instance_k"`` names to run (default: all).
    progress : bool
        Print one line per instance (and the registration stages).
    detect : argparse.Namespace, optional
        The detect options (:func:`splatkit.commands.detect.add_detect_options`): run the change
        pipeline on both instances of every registered one (:func:`detect_pair`).
    true_runs : Path, optional
        Root of the true-pose runs, ``true_runs/<Scene>/<Instance>`` (default ``out/true_runs``).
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
            check_reusable(true_runs / instance_name(inst), detect)
    rows = []
    for inst in selected:
        name = instance_name(inst)
        row = register_row(inst, out / name, progress=progress, **register_kwargs)
        if progress:
            print(format_row(row), flush=True)
        if detect is not None and "error" not in row:
            row["detect"] = detect_pair(row, detect, true_runs / name, out / "sfm_runs" / name)
            if progress:
                print(format_detect(row["detect"]), flush=True)
        rows.append(row)
        out.mkdir(parents=True, exist_ok=True)
        (out / "sfm.json").write_text(json.dumps(_json_safe(rows), indent=1, default=str) + "\n")
    return rows


def format_row(row: dict) -> str:
    """One progress line: registered counts, median pose errors and time, or the failure."""
    if "error" in row:
        return f"{row['instance']:<24} FAILED: {row['error'][:120]}"
    ref, inf = row["reference"], row["inference"]
    return (
        f"{row['instance']:<24} ref {row['n_reference']:>3} inf {row['n_inference']:>3}  "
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


# ---------------------------------------------------------------------------------------------- --detect
def load_for_detect(instance_dir, args) -> Instance:
    """The instance as :func:`~splatkit.commands.detect.run_detect` loads it (same downscale)."""
    from splatkit.commands.detect import resolve_downscale
    from splatkit.datasets.paslcd import load_instance

    return load_instance(instance_dir, downscale=resolve_downscale(args.downscale, Path(instance_dir)))


def _image_size(path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as image:
        return image.size


def check_masks_align(sfm: Instance, truth: Instance) -> None:
    """Raise ``ValueError`` unless the SfM instance's inference images line up with their gt masks.

    Every inference view needs a gt mask of its stem, and its (undistorted) image the size of the
    original image: the masks are drawn on the originals, so a cropped undistortion (``register``
    without ``keep_size``) or a renamed image would shift or lose them.
    """
    original = {Path(v.name).stem: _image_size(v.image_path) for v in truth.inference}
    bad = []
    for view in sfm.inference:
        stem, size = Path(view.name).stem, _image_size(view.image_path)
        if view.mask_path is None or stem not in original:
            bad.append(f"{view.name}: no gt_mask/{stem}.* or no original image of that stem")
        elif size != original[stem]:
            bad.append(f"{view.name}: {size[0]}x{size[1]}, the original is {original[stem][0]}x{original[stem][1]}")
    if bad:
        raise ValueError(f"{sfm.root}: {len(bad)} registered image(s) do not line up with their gt masks "
                         f"({'; '.join(bad[:3])})")


def common_views(truth: Instance, sfm: Instance) -> list[str]:
    """Stems of the inference views that both instances hold with a ground-truth mask, sorted."""

    def stems(instance: Instance) -> set[str]:
        return {Path(v.name).stem for v in instance.inference if v.mask_path is not None}

    common = sorted(stems(truth) & stems(sfm))
    if not common:
        raise ValueError(f"{sfm.root}: no registered inference view has a ground-truth mask")
    return common


def restrict_ground_truth(instance: Instance, stems) -> Instance:
    """A copy of ``instance`` whose inference views outside ``stems`` carry no gt mask.

    :func:`splatkit.report.evaluate_run` scores only views with a mask, so this limits the
    evaluation to ``stems`` while the views (and their order) stay those the run was made with.
    """
    keep = set(stems)
    views = [v if Path(v.name).stem in keep else replace(v, mask_path=None) for v in instance.inference]
    return replace(instance, inference=views)


def score_run(instance: Instance, run_dir, args, stems) -> dict[str, dict]:
    """Scores per method of a finished detect run, on the inference views ``stems`` only.

    The pipeline is re-entered on ``run_dir``: every stage is a cache hit of the run
    :func:`~splatkit.commands.detect.run_detect` just made, so this only reloads its models and
    renders the masks again.

    Returns
    -------
    dict
        Method -> :func:`splatkit.metrics.summarize` dict (``n_images``, ``miou``, ``mf1``, ...).
    """
    from splatkit.change import Pipeline
    from splatkit.commands.detect import config_from_args
    from splatkit.report import evaluate_run

    config = config_from_args(args)
    result = Pipeline(instance, run_dir, config, progress=False).run()
    table = evaluate_run(result, restrict_ground_truth(instance, stems), config)
    return {r.pop("method"): r for r in table.to_dict(orient="records")}


def check_reusable(run_dir, args) -> None:
    """Raise ``ValueError`` when ``run_dir`` holds a run whose recorded settings differ from ``args``.

    Its stages would be recomputed and its outputs overwritten (a ``bench suite`` folder given as
    ``--true-runs`` with other options). Settings recorded by older runs only are not compared.
    """
    from splatkit.commands.detect import config_from_args

    path = Path(run_dir) / "metrics.json"
    if not path.is_file():
        return
    done = json.loads(path.read_text()).get("config", {})
    now = json.loads(json.dumps(vars(config_from_args(args)), default=str))
    diff = [f"{k} {done[k]!r} there, {now[k]!r} now" for k in sorted(done.keys() & now.keys()) if done[k] != now[k]]
    if diff:
        raise ValueError(f"{run_dir} holds a run made with other settings ({'; '.join(diff)}): pass the same detect "
                         "options or another --true-runs, or it would be recomputed and overwritten")


def detect_pair(row: dict, args, true_run, sfm_run) -> dict:
    """Run detect on the true-pose and the SfM instance of a row; score both on the same views.

    Both runs use the same options (``args``) through :func:`~splatkit.commands.detect.run_detect`
    (each run folder gets the full outputs of ``splatkit detect``, scored on all of its views) and
    are then scored on the inference views SfM registered (:func:`common_views`).

    Parameters
    ----------
    row : dict
        A :func:`register_row` (``truth_dir``, ``instance_dir``).
    args : argparse.Namespace
        The detect options.
    true_run, sfm_run : Path
        Run folders.

    Returns
    -------
    dict
        ``true_run``, ``sfm_run``, ``views`` (stems scored) and ``true`` / ``sfm`` (method ->
        scores, :func:`score_run`); or ``error`` when a run failed.
    """
    from splatkit.commands.detect import run_detect

    dirs = {"true": Path(row["truth_dir"]), "sfm": Path(row["instance_dir"])}
    runs = {"true": Path(true_run), "sfm": Path(sfm_run)}
    out: dict = {f"{side}_run": str(runs[side]) for side in SIDES}
    try:
        loaded = {side: load_for_detect(dirs[side], args) for side in SIDES}
        check_masks_align(loaded["sfm"], loaded["true"])
        views = common_views(loaded["true"], loaded["sfm"])
        for side in SIDES:
            run_detect(dirs[side], runs[side], args)
        out.update(views=views, **{side: score_run(loaded[side], runs[side], args, views) for side in SIDES})
    except ValueError as err:  # one failing instance must not hide the others' numbers
        out["error"] = str(err)
    return out


def relative_pct(true: float, sfm: float) -> float:
    """Relative difference of the SfM score against the true-pose one, %: ``100 (sfm - true) / true``.

    NaN when the true-pose score is 0 (or either is NaN / missing).
    """
    if true is None or sfm is None or not true or math.isnan(true) or math.isnan(sfm):
        return float("nan")
    return 100.0 * (sfm - true) / true


def _metric_columns() -> list[str]:
    return [f"{k}_{part}" for k in METRICS for part in (*SIDES, "rel_pct")]


def comparison_table(rows: list[dict]) -> pd.DataFrame:
    """Long table: one row per (instance, method) scored on both runs.

    Columns: ``instance``, ``method``, ``n_views_true``, ``n_views_sfm`` (views each run was
    scored on), and per metric ``<k>_true``, ``<k>_sfm``, ``<k>_rel_pct`` (:func:`relative_pct`).
    """
    records = []
    for row in rows:
        det = row.get("detect", {})
        for method, true in det.get("true", {}).items():
            sfm = det["sfm"].get(method)
            if sfm is None:
                continue
            rec = {"instance": row["instance"], "method": method, "n_views_true": true["n_images"],
                   "n_views_sfm": sfm["n_images"]}
            for k in METRICS:
                rec.update({f"{k}_true": true[k], f"{k}_sfm": sfm[k], f"{k}_rel_pct": relative_pct(true[k], sfm[k])})
            records.append(rec)
    return pd.DataFrame(records, columns=["instance", "method", "n_views_true", "n_views_sfm", *_metric_columns()])


def average_rows(long: pd.DataFrame) -> pd.DataFrame:
    """Per method: both runs' means over the instances of ``long``, and the relative difference of the means."""
    sides = [f"{k}_{s}" for k in METRICS for s in SIDES]
    mean = long.groupby("method", sort=False)[sides].mean()
    views = long.groupby("method", sort=False)[["n_views_true", "n_views_sfm"]].sum()
    avg = views.join(mean).reset_index()
    for k in METRICS:
        avg[f"{k}_rel_pct"] = [relative_pct(t, s) for t, s in zip(avg[f"{k}_true"], avg[f"{k}_sfm"])]
    avg.insert(0, "instance", "Average")
    return avg[long.columns]


def table_methods(methods: list[str]) -> list[str]:
    """The Markdown table's methods: :data:`TABLE_METHODS` present, then the run's final method."""
    return list(dict.fromkeys([m for m in methods if m in TABLE_METHODS] + methods[-1:]))


def _pct(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:+.1f}%"


def _pair_cell(rec, k: str) -> str:
    return f"{rec[f'{k}_true']:.3f} / {rec[f'{k}_sfm']:.3f} ({_pct(rec[f'{k}_rel_pct'])})"


def _pose_cell(row: dict, key: str, scale: float = 1.0) -> str:
    if "error" in row:
        return "-"
    return f"{scale * row['reference'][key]:.2f} / {scale * row['inference'][key]:.2f}"


def _instance_cells(row: dict, scores: pd.DataFrame, methods: list[str]) -> dict[str, str]:
    """One instance's Markdown row: registration, pose errors, ``true / SfM (rel %)`` per method and metric."""
    registered = "error" not in row
    by_method = {rec["method"]: rec for rec in scores.to_dict(orient="records")}
    cells = {
        "instance": row["instance"],
        "ref registered": f"{row['n_reference']}/{row['n_reference_total']}" if registered else "failed",
        "inf registered": f"{row['n_inference']}/{row['n_inference_total']}" if registered else "failed",
        "views scored": str(len(row["detect"]["views"])) if by_method else "-",
        "rot. error ref / inf (deg)": _pose_cell(row, "rotation_deg_median"),
        "centre error ref / inf (% extent)": _pose_cell(row, "center_rel_median", 100.0),
    }
    for m in methods:
        for k, label in METRICS.items():
            cells[f"{m} {label}"] = _pair_cell(by_method[m], k) if m in by_method else "failed"
    return cells


def _average_cells(long: pd.DataFrame, methods: list[str]) -> dict[str, str]:
    avg = {rec["method"]: rec for rec in average_rows(long).to_dict(orient="records")}
    cells = {"instance": "Average", "views scored": str(int(long.groupby("instance")["n_views_sfm"].first().sum()))}
    cells.update({f"{m} {label}": _pair_cell(avg[m], k) for m in methods for k, label in METRICS.items()})
    return cells


def markdown_rows(rows: list[dict], long: pd.DataFrame, methods: list[str]) -> pd.DataFrame:
    """The per-instance Markdown table (string cells), with the average row last."""
    cells = [_instance_cells(row, long[long["instance"] == row["instance"]], methods) for row in rows]
    if not long.empty:
        cells.append(_average_cells(long, methods))
    return pd.DataFrame(cells).fillna("")


def caption(rows: list[dict], long: pd.DataFrame) -> str:
    """What the table shows, how the views are chosen and which instances the average covers."""
    n_ok = long["instance"].nunique() if not long.empty else 0
    return (
        "Each cell is `true-pose run / SfM run (relative difference of the SfM run, %)`. Both runs of an instance "
        "are made with the same detect options and scored on the same inference views: those SfM registered "
        "(`views scored`), so images SfM could not register are left out of the true-pose score too. Pose errors "
        "are medians after a Sim(3) alignment of the camera centres, for the reference / inference images. "
        f"Average: means over the {n_ok} instance(s) with both runs and the relative difference of those means"
        + (f"; {len(rows) - n_ok} failed instance(s) are not in it." if len(rows) > n_ok else ".")
    )


def target_line(long: pd.DataFrame) -> str:
    """Whether the final method's average relative difference is within :data:`TARGET_PCT` (mIoU and F1)."""
    final = average_rows(long).iloc[-1]
    diffs = [final[f"{k}_rel_pct"] for k in METRICS]
    met = all(abs(d) <= TARGET_PCT for d in diffs)  # NaN (a true-pose score of 0) never meets it
    scores = ", ".join(f"{label} {_pct(d)}" for label, d in zip(METRICS.values(), diffs))
    return (f"Target: {final['method']} on SfM poses within {TARGET_PCT:g}% of the true-pose result on average: "
            f"{scores}: {'met' if met else 'not met'}.")


def failures(rows: list[dict]) -> list[str]:
    """``instance: what failed`` for every instance without both runs."""
    out = []
    for row in rows:
        if "error" in row:
            out.append(f"{row['instance']}: registration failed: {row['error']}")
        elif "error" in row.get("detect", {}):
            out.append(f"{row['instance']}: detect failed: {row['detect']['error']}")
    return out


def detect_markdown(rows: list[dict], long: pd.DataFrame, command: str) -> str:
    """``sfm_detect.md``: the command, the caption, the per-instance table and the failures."""
    methods = table_methods(list(dict.fromkeys(long["method"]))) if not long.empty else []
    md = ["```", command, "```", "", "# Change detection on SfM poses vs true poses", "", caption(rows, long), "",
          to_markdown(markdown_rows(rows, long, methods))]
    if not long.empty:
        md += [target_line(long), ""]
    fails = failures(rows)
    if fails:
        md += ["Failed:", "", *(f"- {f}" for f in fails), ""]
    md.append("Every method's numbers (also Change-3DGS without +aug / +alpha) are in `sfm_detect.json`.")
    return "\n".join(md) + "\n"


def _json_safe(obj):
    """Nested dicts / lists with NaN as None (JSON has no NaN) and numpy scalars as Python ones."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return json_value(obj)


def write_detect_report(rows: list[dict], out, args, command: str) -> str:
    """Write ``out/sfm_detect.md`` and ``out/sfm_detect.json``; returns the Markdown."""
    from splatkit.commands.detect import config_from_args
    from splatkit.io import write_text_atomic

    long = comparison_table(rows)
    md = detect_markdown(rows, long, command)
    doc = {
        "command": command,
        "caption": caption(rows, long),
        "settings": {**vars(config_from_args(args)), "downscale": args.downscale},
        "comparison": long.to_dict(orient="records"),
        "average": average_rows(long).to_dict(orient="records") if not long.empty else [],
        "failed": failures(rows),
        "instances": rows,
    }
    write_text_atomic(Path(out) / "sfm_detect.md", md)
    write_text_atomic(Path(out) / "sfm_detect.json", json.dumps(_json_safe(doc), indent=1, default=str) + "\n")
    return md


def command_line() -> str:
    """The command as typed: ``splatkit`` and this process's arguments."""
    return shlex.join(["splatkit", *sys.argv[1:]])


def add_arguments(parser) -> None:
    from splatkit.commands.detect import add_detect_options

    parser.add_argument("--suite", default="datasets/synth-paslcd", help="suite root (default: %(default)s)")
    parser.add_argument("--out", default="runs/sfm",
                        help="output root: registered instances and runs go here, the tables to OUT/sfm*.md/json "
                             "(default: %(default)s)")
    parser.add_argument("--instances", nargs="*", default=None, help="Scene/Instance_k names (default: all)")
    parser.add_argument("--matcher", default="exhaustive", choices=["exhaustive", "sequential", "vocabtree"])
    parser.add_argument("--camera-model", default="SIMPLE_RADIAL",
                        help="COLMAP camera model estimated before undistortion (default: %(default)s)")
    parser.add_argument("--single-camera", action="store_true", help="one camera per set instead of one per image")
    parser.add_argument("--threads", type=int, default=-1)
    parser.add_argument("--detect", action="store_true",
                        help="also run the change pipeline on the SfM and the true-pose instance with the detect "
                             "options below and compare their mIoU / F1 (OUT/sfm_detect.md, OUT/sfm_detect.json)")
    parser.add_argument("--true-runs", default=None,
                        help="root of the true-pose runs, DIR/<Scene>/<Instance> (default: OUT/true_runs); a "
                             "`splatkit bench suite` output folder made with the same detect options makes them "
                             "free (stage cache; its keys do not cover code changes, so only reuse runs made with "
                             "the current code)")
    add_detect_options(parser)


def run(args) -> int:
    if args.true_runs and not args.detect:
        raise ValueError("--true-runs needs --detect")
    rows = bench_sfm(
        args.suite,
        args.out,
        instances=args.instances,
        matcher=args.matcher,
        camera_model=args.camera_model,
        single_camera=args.single_camera,
        num_threads=args.threads,
        progress=True,
        detect=args if args.detect else None,
        true_runs=args.true_runs,
    )
    print(f"wrote {Path(args.out) / 'sfm.json'} ({len(rows)} instances; columns: reference/inference)")
    if args.detect:
        print("\n" + write_detect_report(rows, args.out, args, command_line()))
        print(f"tables: {Path(args.out) / 'sfm_detect.md'}, {Path(args.out) / 'sfm_detect.json'}")
    return 0 if not failures(rows) else 1
