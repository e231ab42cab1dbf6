"""Notebook settings: which dataset, smoke or full mode, where runs are cached, the banner.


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
    A ``splatkit bench suite`` output made with the full-mode settings (default ``<repo>/runs/suite``,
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

from splatkit.change import DetectConfig
from splatkit.datasets.paslcd import iter_instance_dirs

SMOKE_ENV = "SPLATKIT_SMOKE"
RUNS_ENV = "SPLATKIT_NOTEBOOK_RUNS"
ITERATIONS_ENV = "SPLATKIT_ITERATIONS"
SUITE_RUNS_ENV = "SPLATKIT_SUITE_RUNS"
#: The README's suite benchmark output (its command's ``--out``), relative to the repository root.
DEFAULT_SUITE_RUNS = "runs/suite"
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
    return Path(__file__).resolve().parents[2]  # splatkit/notebook/settings.py -> the checkout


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


def shown(path: Path) -> Path:
    """``path`` as printed in notebook output: relative to the repository root when inside it, so an executed
    notebook does not record the machine it ran on."""
    try:
        return Path(path).resolve().relative_to(repo_root())
    except ValueError:
        return Path(path)


def print_banner(s: Settings, reproduces: str) -> None:
    """Print which dataset and mode the notebook uses (the first lines of its output)."""
    c = s.config
    mode = "SMOKE (SPLATKIT_SMOKE=1: tiny data, few iterations; numbers are not meaningful)" if s.smoke else "full"
    lines = [
        f"splatkit notebook {s.name}: reproduces {reproduces}",
        f"dataset : {s.dataset}  [{shown(s.root)}]",
        f"mode    : {mode}",
        f"iters   : reference {c.ref_iterations}, change {c.change_iterations}, augmentation {c.aug_iterations}"
        f" (paper: {', '.join(map(str, PAPER_ITERATIONS))}); features {c.features}",
        f"runs    : {shown(s.runs)}   figures: {shown(s.figures)}",
    ]
    if not s.smoke:
        lines.insert(4, f"images  : downscale {s.downscale:g}; Gaussian budget {c.max_gaussians}")
    if s.suite_runs:
        lines.append(f"seeded  : stage caches of {shown(s.suite_runs)} (SPLATKIT_SUITE_RUNS)")
    width = max(map(len, lines))
    print("=" * width, *lines, "=" * width, sep="\n")


# ---------------------------------------------------------------------------------------------- runs
