"""Helpers the notebooks share, in three modules: :mod:`~splatkit.notebook.settings` (dataset, smoke or
full mode, cache folders, the banner), :mod:`~splatkit.notebook.runs` (cached pipeline runs and the
scores the paper's tables need) and :mod:`~splatkit.notebook.plots` (figures).

Every notebook starts with ``s = notebook.settings("<name>")``; no method logic lives here or in a
notebook: the pipeline is :mod:`splatkit.change`, called through the library.
"""

from splatkit.datasets.paslcd import load_instance
from splatkit.notebook.plots import (
    QUALITATIVE_COLUMNS,
    bar_chart,
    box_edges,
    error_overlay,
    plot_limited_views,
    pointcloud_figure,
    qualitative_panels,
    save_figure,
    show_grid,
)
from splatkit.notebook.runs import (
    Run,
    change_static_rows,
    continuous_scores,
    external_masks,
    final_row,
    gt_masks,
    instance_dirs,
    instance_means,
    limited_views,
    pairwise_rows,
    paper_vs_ours,
    run_instance,
    run_suite,
    score,
    seed_cache,
    unseen_scores,
    write_masks,
)
from splatkit.notebook.settings import (
    DEFAULT_SUITE_RUNS,
    FULL_DOWNSCALE,
    FULL_ITERATIONS,
    FULL_MAX_GAUSSIANS,
    ITERATIONS_ENV,
    PAPER_ITERATIONS,
    REAL_DATASETS,
    RUNS_ENV,
    SMOKE_ENV,
    SMOKE_ITERATIONS,
    SUITE_RUNS_ENV,
    Settings,
    is_smoke,
    iterations,
    print_banner,
    repo_root,
    settings,
    smoke_suite,
)

__all__ = [
    "DEFAULT_SUITE_RUNS", "FULL_DOWNSCALE", "FULL_ITERATIONS", "FULL_MAX_GAUSSIANS", "ITERATIONS_ENV",
    "PAPER_ITERATIONS", "QUALITATIVE_COLUMNS", "REAL_DATASETS", "RUNS_ENV", "Run", "SMOKE_ENV", "SMOKE_ITERATIONS",
    "SUITE_RUNS_ENV", "Settings", "bar_chart", "box_edges", "change_static_rows", "continuous_scores",
    "error_overlay", "external_masks", "final_row", "gt_masks", "instance_dirs", "instance_means", "is_smoke",
    "iterations", "limited_views", "load_instance", "pairwise_rows", "paper_vs_ours", "plot_limited_views",
    "pointcloud_figure", "print_banner", "qualitative_panels", "repo_root", "run_instance", "run_suite",
    "save_figure", "score", "seed_cache", "settings", "show_grid", "smoke_suite", "unseen_scores", "write_masks",
]
