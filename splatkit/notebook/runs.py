"""Notebook runs: the pipeline on an instance or a suite with cached stages, and the scores the tables need."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from splatkit.change import DetectConfig, Pipeline, PipelineResult, render_masks
from splatkit.datasets.paslcd import Instance, iter_instance_dirs, load_instance
from splatkit.eval import THRESHOLD, evaluate_masks, summarize
from splatkit.notebook.settings import Settings, repo_root


@dataclass
class Run:
    """One cached pipeline run and its scores.

    Attributes
    ----------
    instance : Instance
    result : PipelineResult
    config : DetectConfig
    table : pandas.DataFrame or None
        :func:`splatkit.report.evaluate_run` (one row per method), None without ground truth.
    run_dir : Path
    """

    instance: Instance
    result: PipelineResult
    config: DetectConfig
    table: pd.DataFrame | None
    run_dir: Path


def instance_dirs(s: Settings, pattern: str = "*") -> list[Path]:
    """Instance folders of ``s.root`` whose ``<Scene>/<Instance>`` matches ``pattern``."""
    import fnmatch

    return [d for d in iter_instance_dirs(s.root) if fnmatch.fnmatch(f"{d.parent.name}/{d.name}", pattern)]


def run_instance(s: Settings, instance: Instance | str | os.PathLike, config: DetectConfig | None = None, *,
                 tag: str = "base", progress: bool = False) -> Run:
    """Run (or load from cache) the pipeline on one instance under ``s.runs/<tag>/<Scene>/<Instance>``.

    Parameters
    ----------
    instance : Instance or path
        A loaded instance, or its folder (loaded with ``s.downscale``).
    config : DetectConfig, optional
        Default ``s.config``. Stages whose inputs are unchanged are reused from the cache, so
        variants sharing the reference (ablations) only train what differs.
    tag : str
        Cache sub-folder naming the experiment.
    """
    from splatkit.report import evaluate_run

    if not isinstance(instance, Instance):
        instance = load_instance(instance, s.downscale)
    config = config or s.config
    name = instance.name.replace("/", os.sep)
    run_dir = s.runs / tag / name
    sources = ([s.runs / "base" / name] if tag != "base" else []) + ([s.suite_runs / name] if s.suite_runs else [])
    for source in sources:
        if seed_cache(source, run_dir):
            break
    result = Pipeline(instance, run_dir, config, progress=progress).run()
    return Run(instance, result, config, evaluate_run(result, instance, config), run_dir)


def seed_cache(source: Path, run_dir: Path) -> bool:
    """Give a new run folder a finished run's stage cache (once), so a variant reuses the stages it shares.

    Files are hard-linked where the file system allows (the pipeline replaces a stage file atomically
    instead of writing into it, so the source run is never modified) and copied otherwise. Safe by
    construction: every stage file is accompanied by a stamp with the key of its inputs, and the pipeline
    recomputes any stage whose key differs (e.g. another mask kind or other inference views).

    Returns
    -------
    bool
        True when ``run_dir`` has a cache afterwards (seeded now or before).
    """
    import shutil

    src, dst = Path(source) / "cache", Path(run_dir) / "cache"
    if dst.exists():
        return True
    if not src.is_dir():
        return False

    def link_or_copy(a, b):
        try:
            os.link(a, b)
        except OSError:
            shutil.copy2(a, b)

    tmp = dst.with_name(".cache.seeding")
    shutil.rmtree(tmp, ignore_errors=True)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("*.tmp*"), copy_function=link_or_copy)
    os.replace(tmp, dst)
    return True


def final_row(run: Run) -> dict:
    """Scores of the run's final method (the last row of its table: the configured full method)."""
    assert run.table is not None, "the run has no ground truth to score"
    return run.table.iloc[-1].to_dict()


def run_suite(s: Settings, config: DetectConfig | None = None, *, tag: str = "base", pattern: str = "*",
              progress: bool = False) -> tuple[list[Run], pd.DataFrame]:
    """:func:`run_instance` on every instance; returns the runs and the long table of
    :func:`splatkit.batching.tables.suite_table` (scene, instance, method, miou, mf1, mean_fp, mean_fn)."""
    from splatkit.batching.tables import suite_table

    runs = [run_instance(s, d, config, tag=tag, progress=progress) for d in instance_dirs(s, pattern)]
    summaries = [{"instance": r.instance.name, "methods": [] if r.table is None else r.table.to_dict("records")}
                 for r in runs]
    return runs, suite_table(summaries)


def gt_masks(views) -> dict[str, np.ndarray]:
    """Name -> ground-truth mask of the views that have one."""
    out = {}
    for v in views:
        m = v.gt_mask()
        if m is not None:
            out[v.name] = m
    return out


def score(preds: np.ndarray | dict, views) -> dict:
    """Mean IoU / F1 / FP / FN (and AUROC for continuous maps) of predictions for ``views``.

    ``preds`` is a (B, H, W) array in view order, or a name -> mask dict.
    """
    gts = gt_masks(views)
    if not isinstance(preds, dict):
        preds = {v.name: p for v, p in zip(views, preds)}
    return summarize(evaluate_masks({n: preds[n] for n in gts}, gts))


def unseen_scores(run: Run, unseen) -> dict:
    """Scores of a run's change model rendered at held-out (never trained on) views."""
    maps = render_masks(run.result.g_final, [v.camera for v in unseen], alpha_filter=run.config.alpha_filter,
                        reference=run.result.g_ref, backend=run.config.backend)
    return score(maps.binary, unseen)


def limited_views(s: Settings, instance: Instance, counts, *, n_unseen: int, trials: int, seed: int = 0,
                  config: DetectConfig | None = None) -> pd.DataFrame:
    """The limited-inference-views experiment on one instance.

    For each count and trial, ``count`` seen views and ``n_unseen`` held-out views are drawn from the
    inference views (disjoint, seeded); the pipeline runs on the seen views only. Rows: ``scene,
    instance, n_seen, trial, split (seen|unseen), method (Feature Diff|Ours), miou, mf1``; "Ours" is the
    configured full method (the last row of the run's table).
    """
    rng = np.random.default_rng(seed)
    views = instance.inference
    rows = []
    for trial in range(trials):
        order = rng.permutation(len(views))
        unseen = [views[i] for i in order[:n_unseen]]
        pool = order[n_unseen:]
        for n in counts:
            if n > len(pool):
                raise ValueError(f"{instance.name}: {n} seen + {n_unseen} unseen views > {len(views)} inference views")
            seen = [views[i] for i in sorted(pool[:n])]
            run = run_instance(s, replace(instance, inference=seen), config, tag=f"views/n{n}_t{trial}")
            assert run.table is not None, "the run has no ground truth to score"
            table = run.table.set_index("method")
            base = {"scene": instance.scene, "instance": instance.name.split("/")[-1], "n_seen": n, "trial": trial}
            for method, key in (("Feature Diff", "Feature Diff"), ("Ours", table.index[-1])):  # final method
                rows.append({**base, "split": "seen", "method": method, "miou": table.loc[key, "miou"],
                             "mf1": table.loc[key, "mf1"]})
            unseen_s = unseen_scores(run, unseen)
            rows.append({**base, "split": "unseen", "method": "Ours", "miou": unseen_s["miou"],
                         "mf1": unseen_s["mf1"]})
    return pd.DataFrame(rows)


def write_masks(folder: str | os.PathLike, views, masks: np.ndarray) -> Path:
    """Write per-view binary masks as ``<folder>/<stem>.png`` (the ``--masks external:DIR`` format)."""
    from splatkit.datasets.images import save_mask

    folder = Path(folder)
    for v, m in zip(views, masks):
        save_mask(folder / f"{Path(v.name).stem}.png", np.asarray(m) >= THRESHOLD)
    return folder


def external_masks(s: Settings, run: Run, method: str = "CYWS-2D") -> tuple[str, Path]:
    """Per-view masks of an external method for ``run``'s instance: ``(label, folder)``.

    Real masks are read from ``<repo>/datasets/external/<method>/<Scene>/<Instance>/<stem>.png`` when that
    folder exists; otherwise the run's Feature Diff masks are written to ``s.runs/external/...`` as a
    stand-in external per-view method (the pipeline cannot tell the difference: ``--masks external:DIR``).
    """
    real = repo_root() / "datasets" / "external" / method / run.instance.name
    if real.is_dir():
        return method, real
    folder = s.runs / "external" / run.instance.name
    write_masks(folder, run.instance.inference, run.result.inf_masks.feature_diff)
    return f"Feature Diff masks (stand-in for {method})", folder


def pairwise_rows(s: Settings, run: Run, method: str = "CYWS-2D") -> list[dict]:
    """Table 4 rows of one instance: per-view masks (external, F&S) and the same masks lifted by Change-3DGS."""
    from splatkit.masks import load_external_masks

    label, folder = external_masks(s, run, method)
    inst = run.instance
    h, w = run.result.inf_masks.combined.shape[1:]
    external = load_external_masks(folder, [Path(v.name).stem for v in inst.inference], (h, w))
    lifted_cfg = replace(run.config, masks=f"external:{folder}", augment=False, alpha_filter=False)
    lifted_table = run_instance(s, inst, lifted_cfg, tag="external").table
    assert lifted_table is not None and run.table is not None, "the run has no ground truth to score"
    lifted = lifted_table.set_index("method")
    base = run.table.set_index("method")
    name, per_view = inst.name, score(external, inst.inference)
    return [
        {"instance": name, "masks": "external", "label": label, "lifted": False, **_mf(per_view)},
        {"instance": name, "masks": "F&S", "label": "F&S mask", "lifted": False, **_mf(base.loc["Per-view F&S"])},
        {"instance": name, "masks": "external", "label": f"{label} + Change-3DGS", "lifted": True,
         **_mf(lifted.loc["Change-3DGS"])},
        {"instance": name, "masks": "F&S", "label": "F&S mask + Change-3DGS", "lifted": True,
         **_mf(base.loc["Change-3DGS"])},
    ]


def _mf(row) -> dict:
    return {"miou": float(row["miou"]), "mf1": float(row["mf1"])}


def continuous_scores(run: Run) -> list[dict]:
    """mIoU / F1 (binarised at 0.5) and pooled pixel AUROC of Feature Diff and Ours on the views with masks.

    Feature Diff scores with M_F (the normalised feature difference, 0 below 0.5); Ours with the rendered
    change map times the alpha filter. Used for MAD-Real (Table 1).
    """
    from splatkit.eval import pooled_auroc

    r, views = run.result, run.instance.inference
    gts = gt_masks(views)
    alpha_ok = r.maps.alpha >= THRESHOLD if run.config.alpha_filter else np.ones_like(r.maps.alpha, bool)
    rows = []
    for method, maps in (("Feature Diff", r.inf_masks.feature), ("Ours", r.maps.change * alpha_ok)):
        preds = {v.name: m for v, m in zip(views, maps)}
        summary = score(preds, views)
        rows.append({"instance": run.instance.name, "method": method, "miou": summary["miou"],
                     "mf1": summary["mf1"], "auroc": pooled_auroc({n: preds[n] for n in gts}, gts)})
    return rows


def change_static_rows(run: Run) -> list[dict]:
    """ChangeSim's Change / Static class mIoU of Feature Diff and Ours (Table 2)."""
    from splatkit.datasets.changesim import change_static_scores

    r, views = run.result, run.instance.inference
    gts = gt_masks(views)
    rows = []
    for method, maps in (("Feature Diff", r.inf_masks.feature_diff), ("Ours", r.maps.binary)):
        preds = {v.name: m >= THRESHOLD for v, m in zip(views, maps)}
        rows.append({"instance": run.instance.name, "method": method, **change_static_scores(preds, gts)})
    return rows


# ---------------------------------------------------------------------------------------------- tables
def paper_vs_ours(paper: pd.DataFrame, ours: pd.DataFrame, on: str | list[str],
                  metrics=("miou", "mf1")) -> pd.DataFrame:
    """Join the paper's numbers and ours on ``on``: columns ``<metric> paper`` / ``<metric> ours``."""
    on = [on] if isinstance(on, str) else list(on)
    left = paper[on + [m for m in metrics if m in paper]].rename(columns={m: f"{m} paper" for m in metrics})
    right = ours[on + [m for m in metrics if m in ours]].rename(columns={m: f"{m} ours" for m in metrics})
    out = left.merge(right, on=on, how="left")  # the paper's row order, then rows only we have
    extra = right.merge(left[on], on=on, how="left", indicator=True).query("_merge == 'left_only'")
    out = pd.concat([out, extra.drop(columns="_merge")], ignore_index=True)
    cols = on + [f"{m} {w}" for m in metrics for w in ("paper", "ours") if f"{m} {w}" in out]
    return out[cols]


def instance_means(long: pd.DataFrame, method_map: dict[str, str], by=("scene",)) -> pd.DataFrame:
    """Mean miou / mf1 of ``long`` per ``by`` for the splatkit rows in ``method_map`` (ours -> paper name),
    plus an ``Average`` row (mean over all instances), with the paper's method names."""
    df = long[long["method"].isin(method_map)].assign(method=lambda d: d["method"].map(method_map))
    by = list(by)
    per = df.groupby(by + ["method"], sort=False)[["miou", "mf1"]].mean().reset_index()
    avg = df.groupby("method", sort=False)[["miou", "mf1"]].mean().reset_index()
    for col in by:
        avg[col] = "Average"
    return pd.concat([per, avg[per.columns]], ignore_index=True)


# ---------------------------------------------------------------------------------------------- figures
