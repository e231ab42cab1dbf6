"""``splatkit bench detect``: the paper-length detection run per instance, timed from a fresh start.

Each instance runs :func:`splatkit.api.detect` in a fresh run folder (no stage cache to reuse) and
in its own child process (``multiprocessing`` spawn), so that every run pays its own start-up
(numba's cached kernels aside) and its peak resident memory is its own. Per instance it records:

* ``wall_s``: seconds of the whole ``detect`` call (loading, the four stages with the candidate
  masks, the final render, metrics and outputs); ``import_s`` the child's imports before it,
  ``process_s`` the parent's view of the child's whole life;
* ``stage_seconds`` and ``ms_per_step``: each training stage's seconds over its iterations (the
  stage's other work, e.g. the hull seeds of the change stage, included);
* ``peak_rss_mib``: ``getrusage`` max RSS of the child process; on CUDA also the peak of torch's
  allocator (``peak_cuda_mib``);
* the metrics of every method (mIoU, mF1) from the run's ``metrics.json``;
* the resolved device and rasterizer backend, and the load average before / after.

The JSON carries :func:`splatkit.provenance.provenance` of the configuration; a markdown table is
written next to it. Both are rewritten after every run (``"complete": false`` until the last one),
so a comparison stopped part way keeps the runs that finished. ``--baseline REV`` measures every
instance with the code of git revision REV too, back to back with the current code, and tabulates
the speed-ups (:func:`speed_ratios`).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import resource
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import pandas as pd

from splatkit.change import DetectConfig

DEFAULT_INSTANCES = ("datasets/synth-paslcd/Cantina/Instance_1", "datasets/synth-paslcd/Pots/Instance_1")
#: Training stages and the DetectConfig field holding their iteration count.
STEP_STAGES = {"reference": "ref_iterations", "change": "change_iterations", "augment": "aug_iterations"}
#: The authors' MV-3DCD runtime per PASLCD instance on a GPU (O-SCD project page, offline comparison).
AUTHORS_SECONDS = 479


def bench_detect(instances: Sequence[str | os.PathLike], out: str | os.PathLike, config: DetectConfig, *,
                 json_path: str | os.PathLike | None = None, baseline: str | None = None) -> pd.DataFrame:
    """Run and measure the detection of each instance, each in a fresh process and run folder.

    With ``baseline``, every instance is also run with the code of that git revision
    (:mod:`splatkit.bench.baseline`), the two runs back to back and in alternating order, after one
    short warm-up run of each code (numba compiles or loads its kernels there, not in a measured run).

    Parameters
    ----------
    instances : sequence of path
        PASLCD-layout instance folders.
    out : path
        Parent of the run folders ``OUT/<Scene>_<Instance>``; an existing one is deleted first.
    config : DetectConfig
        The run's settings (device, backend and iteration counts included).
    json_path : path, optional
        Where to write the JSON (results + provenance); ``.md`` next to it gets the table.
    baseline : str, optional
        A git revision (commit, tag, branch) to measure beside the current code; its runs go to
        ``OUT/baseline/``.

    Returns
    -------
    pandas.DataFrame
        One row per instance and code (see :func:`flat_row` for the columns).
    """
    from splatkit.errors import MissingInputError

    dirs = [Path(i) for i in instances]
    missing = [str(d) for d in dirs if not d.is_dir()]
    if missing:
        raise MissingInputError(f"bench detect: instance folder(s) not found: {', '.join(missing)} "
                                "(generate the synthetic suite with `splatkit synth --out datasets/synth-paslcd`)")
    from splatkit.provenance import git_state

    out = Path(out)
    n_runs = len(dirs) * (1 if baseline is None else 2)
    code = git_state()  # the code that runs: a commit made while the benchmark runs is not it

    def record(rows: list[dict], compared: dict[str, Any] | None) -> None:
        if json_path is not None:
            table = pd.DataFrame([flat_row(r) for r in rows])
            _write(Path(json_path), rows, table, config, code, compared, complete=len(rows) == n_runs)

    if baseline is None:
        rows: list[dict] = []
        for d in dirs:
            rows.append({**measure_instance(d, out / _run_name(d), config), "code": CURRENT})
            record(rows, None)
    else:
        rows = _with_baseline(dirs, out, config, baseline, record)
    return pd.DataFrame([flat_row(r) for r in rows])


#: The ``code`` of the rows measured with the code running this benchmark.
CURRENT = "current"
#: Iterations of each stage in the warm-up runs before a comparison.
WARM_UP_ITERATIONS = 3


def _with_baseline(dirs: list[Path], out: Path, config: DetectConfig, rev: str,
                   record: Callable[[list[dict], dict[str, Any]], None]) -> list[dict]:
    """Rows of the current code and of revision ``rev`` per instance; ``record(rows, compared)`` after each run."""
    from dataclasses import replace

    from splatkit.bench.baseline import checkout, config_toml, run_cli
    from splatkit.io import write_text_atomic

    with checkout(rev) as (tree, commit):
        toml, missing = config_toml(config, tree)
        config_path = write_text_atomic(out.resolve() / "baseline" / "config.toml", toml)
        code = f"baseline {commit[:12]}"

        def baseline_run(d: Path, run_dir: Path, options: Sequence[str]) -> dict[str, Any]:
            result = run_dir.parent / f"{run_dir.name}.json"
            run_cli(tree, ["bench", "detect", "--instances", str(d.resolve()), "--out", str(run_dir.parent.resolve()),
                           "--json", str(result.resolve()), "--config", str(config_path), "--quiet", *options])
            (row,) = json.loads(result.read_text(encoding="utf-8"))["results"]
            # the paths as the caller gave them (the worktree's run needed them absolute)
            return {**row, "instance_dir": str(d), "run_dir": str(run_dir), "code": code, "git_commit": commit}

        n = WARM_UP_ITERATIONS
        measure_instance(dirs[0], out / "warm_up" / "current",
                         replace(config, ref_iterations=n, change_iterations=n, aug_iterations=n))
        baseline_run(dirs[0], out / "warm_up" / _run_name(dirs[0]),
                     [f"--ref-iters={n}", f"--change-iters={n}", f"--aug-iters={n}"])
        shutil.rmtree(out / "warm_up", ignore_errors=True)
        compared = {"rev": rev, "commit": commit, "code": code, "fields_not_in_baseline": missing}
        rows: list[dict] = []
        for i, d in enumerate(dirs):
            for which in (CURRENT, code) if i % 2 == 0 else (code, CURRENT):
                if which == CURRENT:
                    rows.append({**measure_instance(d, out / _run_name(d), config), "code": CURRENT})
                else:
                    rows.append(baseline_run(d, out / "baseline" / _run_name(d), []))
                record(rows, compared)
    return rows


def measure_instance(instance_dir: Path, run_dir: Path, config: DetectConfig) -> dict[str, Any]:
    """One fresh run of ``instance_dir`` into ``run_dir`` in a spawned child; the child's measurements."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    load_before = _load()
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        row = pool.submit(_child_run, str(instance_dir), str(run_dir), config).result()
    row["process_s"] = time.perf_counter() - start
    row["load_1min"] = [load_before, _load()]
    return row


def _child_run(instance_dir: str, run_dir: str, config: DetectConfig) -> dict[str, Any]:
    """In the child: import, detect, and report times, peak memory, metrics (plain, picklable values)."""
    start = time.perf_counter()
    import torch

    from splatkit.api import detect
    from splatkit.raster import resolve_backend
    from splatkit.train import resolve_device

    device = resolve_device(config.device)
    backend = resolve_backend(config.backend, device)
    imported = time.perf_counter()
    result = detect(instance_dir, out=run_dir, config=config, progress=False)
    wall = time.perf_counter() - imported
    stages = {k: float(v) for k, v in result.stage_seconds.items()}
    row: dict[str, Any] = {
        "instance": _instance_name(Path(instance_dir)),
        "instance_dir": instance_dir,
        "run_dir": run_dir,
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else _cpu_name(),
        "backend": backend,
        "wall_s": wall,
        "import_s": imported - start,
        "stage_seconds": stages,
        "ms_per_step": {stage: 1e3 * stages[stage] / getattr(result.config, field)
                        for stage, field in STEP_STAGES.items()
                        if stage in stages and getattr(result.config, field) > 0},
        "peak_rss_mib": _peak_rss_mib(),
        "n_gaussians": result.summary.get("n_gaussians"),
        "psnr": result.summary.get("psnr"),
        "methods": [{"method": m["method"], "miou": m["miou"], "mf1": m["mf1"]}
                    for m in result.summary.get("methods", [])],
    }
    if device.type == "cuda":
        row["peak_cuda_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    return row


def flat_row(row: dict[str, Any]) -> dict[str, Any]:
    """The table row of one measurement: times, memory, and ``miou <method>`` / ``mf1 <method>`` columns."""
    flat = {"instance": row["instance"], "code": row.get("code", CURRENT),
            **{k: row[k] for k in ("device", "backend", "wall_s", "peak_rss_mib", "n_gaussians")}}
    flat.update({f"{stage}_s": s for stage, s in row["stage_seconds"].items()})
    flat.update({f"{stage}_ms_per_step": ms for stage, ms in row["ms_per_step"].items()})
    for m in row["methods"]:
        flat[f"miou {m['method']}"] = m["miou"]
        flat[f"mf1 {m['method']}"] = m["mf1"]
    if row["methods"]:
        flat["final_method"] = row["methods"][-1]["method"]
    return flat


def markdown_table(table: pd.DataFrame) -> str:
    """The headline columns of :func:`bench_detect`'s table as GitHub markdown."""
    from splatkit.eval import to_markdown

    if table.empty:
        return "(no instances)"
    cols = ["instance", "code", "device", "backend", "wall_s", *[f"{s}_s" for s in ("reference", "candidates", "change",
                                                                             "augment", "render")],
            *[f"{s}_ms_per_step" for s in STEP_STAGES], "peak_rss_mib"]
    final = table["final_method"].iloc[0] if "final_method" in table else None
    metric_cols = [c for c in (f"miou {final}", f"mf1 {final}", "miou Feature Diff") if c in table]
    shown = table[[c for c in cols if c in table] + metric_cols].copy()
    for c in shown.columns:
        if c.endswith("_s") or c.endswith("_mib") or c.endswith("_ms_per_step"):
            shown[c] = shown[c].map(lambda v: "" if pd.isna(v) else f"{v:.1f}")  # to_markdown prints 4 decimals
    return to_markdown(shown)


def speed_ratios(table: pd.DataFrame) -> pd.DataFrame:
    """Per instance, the baseline's seconds over the current code's (wall and each stage) and the mIoU shift.

    Empty when the table has no baseline rows.
    """
    base = table[table["code"] != CURRENT]
    rows = []
    for instance, ours in table[table["code"] == CURRENT].groupby("instance", sort=False):
        theirs = base[base["instance"] == instance]
        if theirs.empty:
            continue
        a, b = ours.iloc[0], theirs.iloc[0]
        row = {"instance": instance, "wall speed-up": b["wall_s"] / a["wall_s"]}
        for stage in ("reference", "candidates", "change", "augment"):
            col = f"{stage}_s"
            if col in table and a[col] > 0:
                row[f"{stage} speed-up"] = b[col] / a[col]
        final = a.get("final_method")
        if isinstance(final, str) and f"miou {final}" in table:
            row["final mIoU current - baseline"] = a[f"miou {final}"] - b[f"miou {final}"]
        rows.append(row)
    return pd.DataFrame(rows)


def _write(path: Path, rows: list[dict], table: pd.DataFrame, config: DetectConfig, code: dict[str, Any],
           compared: dict[str, Any] | None = None, *, complete: bool = True) -> None:
    """The JSON and its markdown table; ``code`` is the :func:`~splatkit.provenance.git_state` at the start."""
    from splatkit.io import write_json_atomic, write_text_atomic
    from splatkit.provenance import provenance

    prov = provenance(config, git=code)
    iterations = {stage: getattr(config, field) for stage, field in STEP_STAGES.items()}
    settings: dict[str, Any] = {"iterations": iterations,
                                "device": config.device, "backend": config.backend, "downscale": config.downscale,
                                "authors_seconds_per_instance": AUTHORS_SECONDS}
    if compared is not None:
        settings["baseline"] = compared
    write_json_atomic(path, {"benchmark": "detect", "complete": complete, "settings": settings, "results": rows,
                             "provenance": prov, "git_commit": prov["git_commit"], "git_dirty": prov["git_dirty"]})
    load = ", ".join(f"{r['instance']} ({r.get('code', CURRENT)}): {_fmt(r['load_1min'][0])} / "
                     f"{_fmt(r['load_1min'][1])}" for r in rows)
    commit = prov.get("git_commit") or "unknown"
    lines = [
        "# Detection run per instance (fresh process and run folder each)", "",
        f"Command: `{prov['machine'].get('argv', '')}`", "",
        f"Settings: {' / '.join(map(str, iterations.values()))} iterations ({' / '.join(iterations)}), "
        f"device {config.device}, backend {config.backend}, "
        f"downscale {config.downscale}. Commit {commit[:12]}{' (dirty)' if prov.get('git_dirty') else ''}; "
        f"device {rows[0]['device_name'] if rows else '-'}.", "",
        *([] if complete else ["**Partial:** the benchmark stopped or is still running; the runs that finished.", ""]),
        markdown_table(table), "",
        f"wall_s: the whole `detect` call; stage seconds per stage; ms/step = stage seconds / iterations; "
        f"peak RSS of the run's process. The authors' MV-3DCD takes {AUTHORS_SECONDS} s per PASLCD instance "
        "on a GPU.", "",
        f"Load average (1 min) before / after each instance: {load}.",
    ]
    if compared is not None:
        from splatkit.eval import to_markdown

        ratios = speed_ratios(table)
        lines += ["", f"## Against the baseline {compared['commit'][:12]} (`--baseline {compared['rev']}`)", "",
                  "Both codes run back to back per instance, in alternating order, after one warm-up run of each. "
                  "Speed-up = baseline seconds / current seconds.", "",
                  to_markdown(ratios.round(3)) if not ratios.empty else "(no pairs)"]
        if compared["fields_not_in_baseline"]:
            lines += ["", "Settings the baseline does not have (its runs behave as that revision always did): "
                      + ", ".join(compared["fields_not_in_baseline"]) + "."]
    write_text_atomic(path.with_suffix(".md"), "\n".join(lines) + "\n")


def _run_name(instance_dir: Path) -> str:
    return _instance_name(instance_dir).replace("/", "_")


def _instance_name(instance_dir: Path) -> str:
    resolved = instance_dir.resolve()
    return f"{resolved.parent.name}/{resolved.name}"


def _peak_rss_mib() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024  # bytes on macOS, KiB on Linux


def _load() -> float | None:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def _cpu_name() -> str:
    import platform

    return f"{platform.processor() or platform.machine()} x{os.cpu_count()}"


__all__ = ["bench_detect", "measure_instance", "flat_row", "markdown_table", "speed_ratios", "DEFAULT_INSTANCES",
           "CURRENT"]
