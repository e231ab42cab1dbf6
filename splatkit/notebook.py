"""Helpers the notebooks share: dataset choice, smoke mode, cached runs, figures and banners.

Every notebook starts with ``s = notebook.settings("<name>")`` and :func:`print_banner`; the
pipeline itself is :mod:`splatkit.change` (no method logic lives here or in a notebook).

Environment variables
---------------------
``SPLATKIT_SMOKE=1``
    Smoke mode (the notebook tests): a tiny two-instance synthetic suite, few iterations
    (:data:`SMOKE_ITERATIONS`), one trial, figures to a temporary folder instead of ``figures/``.
``SPLATKIT_NOTEBOOK_RUNS=DIR``
    Where runs (and the smoke suite) are cached; default ``<repo>/runs/notebooks``. The notebook
    tests point every notebook at one folder so they share one cached tiny run.
``SPLATKIT_ITERATIONS=REF,CHANGE,AUG``
    Iterations of the full-mode runs (default :data:`FULL_ITERATIONS`; the paper's are 7000,3000,3000).
``SPLATKIT_SUITE_RUNS=DIR``
    A ``splatkit bench suite`` output made with the full-mode settings (default ``<repo>/runs/suite_ds2_interp_seeds``,
    the README's suite command). Full-mode runs start from its stage caches (hard links), so the notebooks
    do not retrain what the benchmark trained; ``none`` turns this off, and a folder that does not exist
    is ignored with a warning.

Relative folders in these variables are taken relative to the repository root: a notebook kernel runs in
``notebooks/``, not where ``make notebooks`` was typed.

Full mode on the synthetic suite uses the suite benchmark's settings (:data:`FULL_ITERATIONS`,
:data:`FULL_DOWNSCALE`, :data:`FULL_MAX_GAUSSIANS`): the paper's iteration counts would take about 16 min
per instance and variant on a 2-core CPU (benchmarks/README.md).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from splatkit.change import DetectConfig, Pipeline, PipelineResult, render_masks
from splatkit.datasets.paslcd import Instance, iter_instance_dirs, load_instance
from splatkit.eval import evaluate_masks, summarize

SMOKE_ENV = "SPLATKIT_SMOKE"
RUNS_ENV = "SPLATKIT_NOTEBOOK_RUNS"
ITERATIONS_ENV = "SPLATKIT_ITERATIONS"
SUITE_RUNS_ENV = "SPLATKIT_SUITE_RUNS"
#: The README's suite benchmark output (its command's ``--out``), relative to the repository root.
DEFAULT_SUITE_RUNS = "runs/suite_ds2_interp_seeds"
#: (reference, change, augmentation) iterations of smoke runs.
SMOKE_ITERATIONS = (60, 30, 20)
#: Full-mode default on a CPU, the suite benchmark's: fewer than the paper's 7000 / 3000 / 3000
#: (override with SPLATKIT_ITERATIONS).
FULL_ITERATIONS = (1500, 750, 500)
#: Image downscale of full-mode runs on the synthetic suite (its images are 240x135: 120x68).
FULL_DOWNSCALE = 2.0
#: Gaussian budget of full-mode runs (the suite benchmark's ``--max-gaussians``).
FULL_MAX_GAUSSIANS = 30000
PAPER_ITERATIONS = (7000, 3000, 3000)
#: Real datasets looked for under ``<repo>/datasets``.
REAL_DATASETS = {"paslcd": "PASLCD", "madreal": "MAD-Real", "changesim": "ChangeSim"}


@dataclass(frozen=True)
class Settings:
    """What a notebook runs on.

    Attributes
    ----------
    name : str
        Notebook name (figures are ``<figures>/<name>.png``).
    smoke : bool
        Smoke mode (tiny suite, few iterations).
    dataset : str
        Human-readable dataset name for the banner.
    root : Path
        Dataset root (PASLCD layout for the PASLCD notebooks).
    real : bool
        True for the real dataset, False for a synthetic stand-in.
    runs : Path
        Cache folder of the runs.
    figures : Path
        Where figures go (``<repo>/figures`` in full mode, a folder under ``runs`` in smoke mode).
    config : DetectConfig
        Base configuration (the paper's method with this mode's iteration counts).
    downscale : float
        Image downscale of the loader (8 for the real PASLCD; :data:`FULL_DOWNSCALE` for the synthetic
        suite in full mode, 1 in smoke mode).
    suite_runs : Path or None
        Finished ``splatkit bench suite`` runs whose stage caches seed this notebook's runs.
    """

    name: str
    smoke: bool
    dataset: str
    root: Path
    real: bool
    runs: Path
    figures: Path
    config: DetectConfig
    downscale: float = 1.0
    suite_runs: Path | None = None


def repo_root(start: str | os.PathLike | None = None) -> Path:
    """The splatkit checkout (folder holding ``pyproject.toml`` and ``splatkit/``) above ``start`` or cwd."""
    here = Path(start or Path.cwd()).resolve()
    for d in (here, *here.parents):
        if (d / "pyproject.toml").is_file() and (d / "splatkit").is_dir():
            return d
    return Path(__file__).resolve().parent.parent


def is_smoke(env: dict | None = None) -> bool:
    """True when ``SPLATKIT_SMOKE`` is set to a true value (1, true, yes)."""
    return str((env or os.environ).get(SMOKE_ENV, "")).strip().lower() in ("1", "true", "yes", "on")


def iterations(smoke: bool, env: dict | None = None) -> tuple[int, int, int]:
    """(reference, change, augmentation) iterations for this mode."""
    if smoke:
        return SMOKE_ITERATIONS
    value = (env or os.environ).get(ITERATIONS_ENV)
    if not value:
        return FULL_ITERATIONS
    parts = tuple(int(v) for v in value.replace(" ", "").split(","))
    if len(parts) != 3 or min(parts) < 0:
        raise ValueError(f"{ITERATIONS_ENV} must be REF,CHANGE,AUG (three non-negative ints), got {value!r}")
    return parts  # type: ignore[return-value]


def smoke_suite(out: str | os.PathLike) -> Path:
    """The tiny synthetic suite with two instances (``Tiny/Instance_1|2``), generated once under ``out``.

    Instance_2's reference capture is under different lighting, as in the paslcd-like suite, so the
    lighting notebook has both conditions even in smoke mode.
    """
    from splatkit.synth.generate import SUITES, generate_scene

    root = Path(out)
    if all((root / "Tiny" / f"Instance_{k}" / "sparse" / "0").is_dir() for k in (1, 2)):
        return root
    root.mkdir(parents=True, exist_ok=True)
    generate_scene("Tiny", root, replace(SUITES["tiny"], instances=2), seed=0)
    return root


def _has_instances(root: Path) -> bool:
    try:
        return bool(iter_instance_dirs(root))
    except FileNotFoundError:
        return False


def settings(name: str, *, dataset: str = "paslcd", env: dict | None = None,
             start: str | os.PathLike | None = None) -> Settings:
    """Choose data, mode, caches and iteration counts for notebook ``name``.

    Parameters
    ----------
    name : str
        Notebook name, e.g. ``"01_paslcd_main_table"``.
    dataset : {"paslcd", "madreal", "changesim"}
        Which real dataset the notebook prefers. PASLCD-layout roots under ``datasets/`` are used when
        present (``datasets/PASLCD``); otherwise the synthetic suite (``datasets/synth-paslcd``,
        generated when missing), or the tiny suite in smoke mode. MAD-Real / ChangeSim notebooks get
        ``root`` = the real dataset folder when present, else the synthetic suite they convert.
    env : dict, optional
        Environment to read instead of ``os.environ`` (tests).
    start : path, optional
        Where to look for the repository (default: cwd).
    """
    env = env if env is not None else dict(os.environ)
    smoke = is_smoke(env)
    repo = repo_root(start)
    runs = _in_repo(env.get(RUNS_ENV) or "runs/notebooks", repo)
    ref, chg, aug = iterations(smoke, env)
    config = DetectConfig(ref_iterations=ref, change_iterations=chg, aug_iterations=aug,
                          max_gaussians="auto" if smoke else FULL_MAX_GAUSSIANS)
    figures = runs / "figures" if smoke else repo / "figures"
    real_dir = repo / "datasets" / REAL_DATASETS[dataset]
    if dataset == "paslcd" and not smoke and _has_instances(real_dir):
        root, label, real, downscale = real_dir, "PASLCD (real)", True, 8.0
    elif dataset != "paslcd" and not smoke and real_dir.is_dir():
        root, label, real, downscale = real_dir, f"{REAL_DATASETS[dataset]} (real)", True, 1.0
    elif smoke:
        root, label, real, downscale = smoke_suite(runs / "data" / "tiny2"), "synthetic tiny suite (smoke)", False, 1.0
    else:
        root = repo / "datasets" / "synth-paslcd"
        if not _has_instances(root):
            from splatkit.synth import generate_suite

            generate_suite("paslcd-like", root, seed=0)
        label, real, downscale = "synthetic PASLCD-like suite", False, FULL_DOWNSCALE
    if dataset != "paslcd" and not real:
        label = f"{label}, converted to the {REAL_DATASETS[dataset]} layout (no real {REAL_DATASETS[dataset]} found)"
    suite_runs = None if smoke or real else _suite_runs(env.get(SUITE_RUNS_ENV), repo)
    return Settings(name, smoke, label, root, real, runs / ("smoke" if smoke else "full"), figures, config,
                    downscale, suite_runs)


def _in_repo(folder: str | os.PathLike, repo: Path) -> Path:
    """``folder`` resolved, a relative one against the repository root."""
    path = Path(folder).expanduser()
    return (path if path.is_absolute() else repo / path).resolve()


def _suite_runs(value: str | None, repo: Path) -> Path | None:
    """The suite benchmark's run folder to seed full-mode runs from (``SPLATKIT_SUITE_RUNS``), if any."""
    if value is not None and value.lower() == "none":
        return None
    path = _in_repo(value or DEFAULT_SUITE_RUNS, repo)
    if path.is_dir():
        return path
    if value:  # the default folder may simply not have been made yet; a named one is a mistake
        warnings.warn(f"{SUITE_RUNS_ENV}={value}: no folder {path}; the notebooks train every stage themselves",
                      stacklevel=3)
    return None


def print_banner(s: Settings, reproduces: str) -> None:
    """Print which dataset and mode the notebook uses (the first lines of its output)."""
    c = s.config
    mode = "SMOKE (SPLATKIT_SMOKE=1: tiny data, few iterations; numbers are not meaningful)" if s.smoke else "full"
    lines = [
        f"splatkit notebook {s.name}: reproduces {reproduces}",
        f"dataset : {s.dataset}  [{s.root}]",
        f"mode    : {mode}",
        f"iters   : reference {c.ref_iterations}, change {c.change_iterations}, augmentation {c.aug_iterations}"
        f" (paper: {', '.join(map(str, PAPER_ITERATIONS))}); features {c.features}",
        f"runs    : {s.runs}   figures: {s.figures}",
    ]
    if not s.smoke:
        lines.insert(4, f"images  : downscale {s.downscale:g}; Gaussian budget {c.max_gaussians}")
    if s.suite_runs:
        lines.append(f"seeded  : stage caches of {s.suite_runs} (SPLATKIT_SUITE_RUNS)")
    width = max(map(len, lines))
    print("=" * width, *lines, "=" * width, sep="\n")


# ---------------------------------------------------------------------------------------------- runs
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
    return run.table.iloc[-1].to_dict()


def run_suite(s: Settings, config: DetectConfig | None = None, *, tag: str = "base", pattern: str = "*",
              progress: bool = False) -> tuple[list[Run], pd.DataFrame]:
    """:func:`run_instance` on every instance; returns the runs and the long table of
    :func:`splatkit.bench.suite.suite_table` (scene, instance, method, miou, mf1, mean_fp, mean_fn)."""
    from splatkit.bench.suite import suite_table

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
        save_mask(folder / f"{Path(v.name).stem}.png", np.asarray(m) >= 0.5)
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
    lifted = run_instance(s, inst, lifted_cfg, tag="external").table.set_index("method")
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
    alpha_ok = r.maps.alpha >= 0.5 if run.config.alpha_filter else np.ones_like(r.maps.alpha, bool)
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
        preds = {v.name: m >= 0.5 for v, m in zip(views, maps)}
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
def error_overlay(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(H, W, 3) colouring of a prediction: true positives white, false positives green, false negatives red."""
    p, g = np.asarray(pred) >= 0.5, np.asarray(gt) >= 0.5
    out = np.zeros(p.shape + (3,), np.float32)
    out[p & g] = 1.0
    out[p & ~g] = (0.1, 0.85, 0.2)
    out[~p & g] = (0.9, 0.1, 0.1)
    return out


def qualitative_panels(run: Run, i: int) -> list[np.ndarray]:
    """The paper's qualitative columns for inference view ``i``: inference, rendered reference, M_S, M_F,
    M_FS, ours, ground truth (zeros without), and ours coloured by error (FP green, FN red)."""
    r, v = run.result, run.instance.inference[i]
    gt = v.gt_mask()
    gt = np.zeros(r.maps.binary[i].shape, bool) if gt is None else gt
    m = r.inf_masks
    return [v.image(), r.rendered[i], m.structure[i], m.feature[i], m.combined[i], r.maps.binary[i],
            gt.astype(np.float32), error_overlay(r.maps.binary[i], gt)]


#: Column titles of :func:`qualitative_panels`.
QUALITATIVE_COLUMNS = ("inference", "rendered ref", "M_S", "M_F", "M_FS", "ours", "gt", "ours: FP green / FN red")


def bar_chart(table: pd.DataFrame, x: str, columns: list[str], *, ylabel: str = "", title: str = ""):
    """Grouped bars: one group per row of ``table`` (labelled by column ``x``), one bar per column."""
    import matplotlib.pyplot as plt

    n, k = len(table), len(columns)
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * n * max(k, 2) / 2 + 1.5), 3.2))
    width = 0.8 / k
    for j, col in enumerate(columns):
        ax.bar(np.arange(n) + (j - (k - 1) / 2) * width, table[col].astype(float), width, label=col)
    ax.set_xticks(np.arange(n))
    ax.set_xticklabels(table[x].astype(str), rotation=30 if n > 4 else 0, ha="right" if n > 4 else "center",
                       fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return fig


def plot_limited_views(df: pd.DataFrame):
    """Seen (Ours, Feature Diff) and unseen (Ours) mIoU against the number of seen views, mean ± std."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(7.5, 3), sharey=True)
    for ax, split in zip(axes, ("seen", "unseen")):
        sub = df[df["split"] == split]
        for method, group in sub.groupby("method"):
            stats = group.groupby("n_seen")["miou"].agg(["mean", "std"]).fillna(0)
            ax.errorbar(stats.index, stats["mean"], yerr=stats["std"], marker="o", capsize=3, label=method)
        if split == "unseen":  # the paper compares unseen Ours with seen Feature Diff
            fd = df[(df["split"] == "seen") & (df["method"] == "Feature Diff")].groupby("n_seen")["miou"].mean()
            ax.plot(fd.index, fd.values, "--", color="gray", label="Feature Diff (seen)")
        ax.set_title(f"{split} views", fontsize=10)
        ax.set_xlabel("seen inference views")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("mIoU")
    fig.tight_layout()
    return fig


def show_grid(rows, *, columns=None, row_labels=None, title: str | None = None, scale: float = 1.6):
    """Image rows as one matplotlib figure (images (H, W, 3) or masks (H, W), one column each).

    Parameters
    ----------
    rows : list of lists of arrays
    columns : list of str, optional
        Column titles (first row).
    row_labels : list of str, optional
        Row labels (left).
    """
    import matplotlib.pyplot as plt

    n_rows, n_cols = len(rows), max(len(r) for r in rows)
    h, w = np.asarray(rows[0][0]).shape[:2]
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(scale * n_cols * w / h, scale * n_rows), squeeze=False)
    for i, row in enumerate(rows):
        for j in range(n_cols):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            for spine in ax.spines.values():
                spine.set_visible(False)
            if j < len(row):
                img = np.asarray(row[j], dtype=np.float32)
                ax.imshow(np.clip(img, 0, 1), cmap="gray" if img.ndim == 2 else None, vmin=0, vmax=1,
                          interpolation="nearest")
            if i == 0 and columns and j < len(columns):
                ax.set_title(columns[j], fontsize=9)
            if j == 0 and row_labels and i < len(row_labels):
                ax.set_ylabel(row_labels[i], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def _box_edges(center, rotation, extent) -> np.ndarray:
    """(12, 2, 3) end points of the edges of an oriented box (Open3D's box line set)."""
    import open3d as o3d

    box = o3d.geometry.OrientedBoundingBox(np.asarray(center, np.float64), np.asarray(rotation, np.float64),
                                           np.asarray(extent, np.float64))
    lines = o3d.geometry.LineSet.create_from_oriented_bounding_box(box)
    return np.asarray(lines.points)[np.asarray(lines.lines)]


def pointcloud_figure(pointcloud_ply, lineset_ply, true_boxes=None, *, views=((90, -90), (30, -60)),
                      max_points: int = 20000, seed: int = 0):
    """Offscreen "viewer screenshot" of the ``pointcloud`` and ``instances`` exports, read back from their files.

    Parameters
    ----------
    pointcloud_ply, lineset_ply : path
        Files of ``splatkit export --format pointcloud`` / ``instances`` (read with Open3D, as a viewer would).
    true_boxes : list of dict, optional
        :func:`splatkit.change_instances.true_change_boxes`, drawn dashed grey.
    views : sequence of (elevation, azimuth)
        One matplotlib 3D panel per view, in degrees (default: top-down and oblique).
    max_points : int
        Points drawn (a seeded random subset of larger clouds).
    """
    import matplotlib.pyplot as plt
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(pointcloud_ply))
    xyz, rgb = np.asarray(cloud.points), np.asarray(cloud.colors)
    if len(xyz) > max_points:
        keep = np.random.default_rng(seed).choice(len(xyz), max_points, replace=False)
        xyz, rgb = xyz[keep], rgb[keep]
    lines = o3d.io.read_line_set(str(lineset_ply))
    ends, colours = np.asarray(lines.points), np.asarray(lines.colors)
    segments = ends[np.asarray(lines.lines)] if len(lines.lines) else np.zeros((0, 2, 3))
    fig = plt.figure(figsize=(5.0 * len(views), 4.4))
    for k, (elev, azim) in enumerate(views):
        ax = fig.add_subplot(1, len(views), k + 1, projection="3d")
        ax.scatter(*xyz.T, c=rgb if len(rgb) else None, s=1.5, depthshade=False, linewidths=0)
        for j, seg in enumerate(segments):
            ax.plot(*seg.T, color=colours[j] if len(colours) else "cyan", lw=1.2)
        for box in true_boxes or []:
            for seg in _box_edges(box["center"], box["rotation"], box["extent"]):
                ax.plot(*seg.T, color="0.6", lw=0.8, ls="--")
        ax.view_init(elev=elev, azim=azim)
        ax.set_axis_off()
        if len(xyz):  # frame the bulk of the scene, not the few far-away floaters
            lo, hi = np.percentile(xyz, 1, axis=0), np.percentile(xyz, 99, axis=0)
            ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
            ax.set_box_aspect(np.maximum(hi - lo, 1e-6))
    fig.suptitle("Gaussian centres coloured by change; change instances (colour) and true boxes (dashed)",
                 fontsize=9)
    fig.tight_layout()
    return fig


def save_figure(fig, s: Settings, suffix: str = "") -> Path:
    """Save ``fig`` as ``<s.figures>/<s.name><suffix>.png`` (``figures/`` only in full mode) and return the path."""
    path = s.figures / f"{s.name}{suffix}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=130, bbox_inches="tight")
    os.replace(tmp, path)
    print(f"figure: {path}")
    return path


__all__ = [
    "FULL_DOWNSCALE", "FULL_ITERATIONS", "FULL_MAX_GAUSSIANS", "PAPER_ITERATIONS", "QUALITATIVE_COLUMNS", "Run",
    "SMOKE_ITERATIONS", "Settings", "bar_chart", "change_static_rows", "continuous_scores", "error_overlay",
    "external_masks", "final_row", "gt_masks", "instance_dirs", "instance_means", "is_smoke", "iterations",
    "limited_views", "pairwise_rows", "paper_vs_ours", "plot_limited_views", "pointcloud_figure",
    "print_banner", "qualitative_panels", "repo_root", "run_instance", "run_suite", "save_figure", "score",
    "seed_cache", "settings", "show_grid", "smoke_suite", "unseen_scores", "write_masks",
]
