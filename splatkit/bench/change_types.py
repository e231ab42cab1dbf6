"""``splatkit bench change-types``: pixel recall per change type of finished runs on the synthetic suite.

A run's mIoU mixes every change of an instance; a method option can gain on moved shadows and lose
on recolours without the mean showing it. This benchmark splits recall by the generator's change
types (``add``, ``remove``, ``move``: structural; ``recolor``, ``decal_add``, ``decal_remove``:
surface). Each change's pixels in an inference view are the ground-truth pixels whose surface
identity before or after is that change's object (:func:`change_pixels`, the generator's
``view_fraction`` rule), taken to the run's mask size the way the evaluation takes the ground truth
(nearest neighbour). Per type and method: the change pixels, those the method marks, and their
ratio, pooled over every view and run; also per lighting change (none / mild / harsh).

Methods read from each run: the final masks (``RUN/masks/binary``) and Feature Difference
(``RUN/candidates/feature_diff``).
"""

from __future__ import annotations

import fnmatch
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

#: Method name -> the run's mask folder of binary PNGs (one per inference view).
METHOD_MASKS = {"Change-3DGS +aug +alpha": "masks/binary", "Feature Diff": "candidates/feature_diff"}


def change_pixels(instance_dir: str | Path, suite: str = "paslcd-like") -> dict[str, list[tuple[str, np.ndarray]]]:
    """Per inference view, each change's ``(type, (H, W) bool pixels)`` at the instance's image size.

    ``suite`` names the generator configuration it was written with (``splatkit.synth.SUITES``).

    Raises
    ------
    ValueError
        The folder is not an instance of the synthetic suite (see
        :func:`splatkit.synth.generate.rebuild_scene`).
    """
    from splatkit.datasets import load_instance
    from splatkit.synth.generate import SUITES, change_mask, rebuild_scene
    from splatkit.synth.render import Tracer

    scene, _ = rebuild_scene(instance_dir, SUITES[suite])
    pre, post = Tracer(scene.pre, scene.sky), Tracer(scene.post, scene.sky)
    changes = [(c.type, [u for u in (c.pre_uid, c.post_uid) if u is not None]) for c in scene.changes]
    out = {}
    for view in load_instance(instance_dir, downscale=1).inference:
        mask, before, after = change_mask(pre, post, view.camera)
        out[view.name] = [(kind, mask & (np.isin(before, uids) | np.isin(after, uids))) for kind, uids in changes]
    return out


def run_recall(run_dir: str | Path, instance_dir: str | Path, suite: str = "paslcd-like") -> list[dict[str, Any]]:
    """Per change type and method of one run: ``n_pixels`` (true) and ``n_found`` (marked by the method)."""
    from splatkit.datasets.images import load_mask, resize_mask

    run_dir = Path(run_dir)
    counts: dict[tuple[str, str], list[int]] = {}
    for view, per_change in change_pixels(instance_dir, suite).items():
        for method, folder in METHOD_MASKS.items():
            path = run_dir / folder / f"{Path(view).stem}.png"
            if not path.is_file():
                continue
            pred = load_mask(path)
            for kind, pixels in per_change:
                pixels = resize_mask(pixels, pred.shape[::-1])
                c = counts.setdefault((kind, method), [0, 0])
                c[0] += int(pixels.sum())
                c[1] += int((pixels & pred).sum())
    return [{"type": k, "method": m, "n_pixels": n, "n_found": f} for (k, m), (n, f) in sorted(counts.items())]


def bench_change_types(runs_root: str | Path, suite_root: str | Path, *, instances: str = "*/*",
                       suite: str = "paslcd-like", json_path: str | Path | None = None) -> pd.DataFrame:
    """Pixel recall per change type, method and lighting change over the runs under ``runs_root``.

    Parameters
    ----------
    runs_root : path
        ``RUNS/<Scene>/<Instance>`` run folders (``splatkit batch`` output).
    suite_root : path
        The synthetic suite they ran on: ``SUITE/<Scene>/<Instance>/scene.json``.
    instances : str
        Glob on ``<Scene>/<Instance>``.
    suite : str
        The generator configuration the suite was written with (``splatkit.synth.SUITES``).
    json_path : path, optional
        Where to write the rows (with provenance); a ``.md`` table goes next to it.

    Returns
    -------
    pandas.DataFrame
        ``type, category, method, lighting, n_pixels, n_found, recall``; ``lighting="all"`` pools every run.
    """
    from splatkit.errors import MissingInputError

    runs_root, suite_root = Path(runs_root), Path(suite_root)
    runs = sorted(d for d in runs_root.glob("*/*") if (d / "metrics.json").is_file()
                  and fnmatch.fnmatch(f"{d.parent.name}/{d.name}", instances))
    if not runs:
        raise MissingInputError(f"{runs_root}: no finished runs (<Scene>/<Instance>/metrics.json) match {instances!r}")
    rows = []
    for run in runs:
        instance_dir = suite_root / run.parent.name / run.name
        meta = json.loads((instance_dir / "scene.json").read_text(encoding="utf-8"))
        categories = {c["type"]: c["category"] for c in meta["changes"]}
        for r in run_recall(run, instance_dir, suite):
            rows.append({**r, "category": categories[r["type"]], "lighting": meta.get("lighting_change", "none"),
                         "run": f"{run.parent.name}/{run.name}"})
    long = pd.DataFrame(rows)
    table = pd.concat([long.assign(lighting="all"), long])
    table = (table.groupby(["type", "category", "method", "lighting"], as_index=False)[["n_pixels", "n_found"]].sum())
    table["recall"] = table["n_found"] / table["n_pixels"].where(table["n_pixels"] > 0)
    if json_path is not None:
        _write(Path(json_path), table, runs_root, suite_root, len(runs))
    return table


def _write(path: Path, table: pd.DataFrame, runs_root: Path, suite_root: Path, n_runs: int) -> None:
    from splatkit.eval import to_markdown
    from splatkit.io import write_json_atomic, write_text_atomic
    from splatkit.provenance import provenance

    prov = provenance()
    write_json_atomic(path, {"benchmark": "change-types", "runs_root": str(runs_root), "suite": str(suite_root),
                             "n_runs": n_runs, "rows": table.to_dict(orient="records"), "provenance": prov,
                             "git_commit": prov["git_commit"], "git_dirty": prov["git_dirty"]})
    wide = recall_table(table)
    lines = [f"# Pixel recall per change type ({n_runs} runs under `{runs_root}`)", "",
             f"Command: `{prov['machine'].get('argv', '')}`", "", to_markdown(wide.round(3)), "",
             "Recall = change pixels the method marks / change pixels, pooled over every inference view and run "
             "of the lighting change (`all`: every run)."]
    write_text_atomic(path.with_suffix(".md"), "\n".join(lines) + "\n")


def recall_table(table: pd.DataFrame, lightings: Sequence[str] = ("all", "none", "mild", "harsh")) -> pd.DataFrame:
    """One row per change type and method, one recall column per lighting change present."""
    present = [x for x in lightings if x in set(table["lighting"])]
    wide = table.pivot_table(index=["category", "type", "method"], columns="lighting", values="recall")
    return wide[present].reset_index().rename(columns={x: f"recall {x}" for x in present})


__all__ = ["bench_change_types", "run_recall", "change_pixels", "recall_table", "METHOD_MASKS"]
