"""The suite tables of a batch: per instance, per scene, per lighting instance, in the paper's layout (Table 3).

``suite_long.csv`` (one row per instance and method), ``suite.md`` (the paper's table and the relative
loss of Instance_2, different lighting, against Instance_1) and ``suite.json`` (both, with stage
seconds and provenance).
"""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

METRICS = ("miou", "mf1", "mean_fp", "mean_fn")


def split_name(name: str) -> tuple[str, str]:
    """``"Scene/Instance_1"`` -> ``("Scene", "Instance_1")``; a name without ``/`` is a scene of one instance."""
    scene, _, instance = name.rpartition("/")
    return (scene, instance) if scene else (instance, "")


def suite_table(summaries: list[dict]) -> pd.DataFrame:
    """Long table: one row per (instance, method) with miou, mf1, mean_fp and mean_fn."""
    rows = []
    for s in summaries:
        scene, inst = split_name(s["instance"])
        for m in s.get("methods", []):
            rows.append({"scene": scene, "instance": inst, "method": m["method"], **{k: m[k] for k in METRICS}})
    return pd.DataFrame(rows)


def paper_table(long: pd.DataFrame) -> pd.DataFrame:
    """Wide table of the paper's shape: rows scene/instance (+ averages), columns method x {mIoU, F1}."""
    wide = long.pivot_table(index=["scene", "instance"], columns="method", values=["miou", "mf1"], sort=False)
    methods = list(dict.fromkeys(long["method"]))  # the paper's row order, as the run reports them
    wide = wide.swaplevel(0, 1, axis=1).reindex(columns=[(m, k) for m in methods for k in ("miou", "mf1")])
    means = [long.groupby("method")[["miou", "mf1"]].mean().stack().rename(("Average", "all"))]
    for inst, group in long.groupby("instance"):
        means.append(group.groupby("method")[["miou", "mf1"]].mean().stack().rename(("Average", inst)))
    return pd.concat([wide, pd.DataFrame(means)])


def lighting_loss(long: pd.DataFrame) -> pd.DataFrame:
    """Relative mIoU / F1 loss (%) of Instance_2 against Instance_1, per method (the paper's robustness table)."""
    avg = long.groupby(["method", "instance"])[["miou", "mf1"]].mean().unstack("instance")
    if ("miou", "Instance_1") not in avg or ("miou", "Instance_2") not in avg:
        return pd.DataFrame()
    out = pd.DataFrame({
        f"d_{k}_pct": 100 * (avg[(k, "Instance_1")] - avg[(k, "Instance_2")]) / avg[(k, "Instance_1")]
        for k in ("miou", "mf1")
    })
    return out.reset_index()


def flat_columns(table: pd.DataFrame) -> pd.DataFrame:
    """``paper_table`` with ``"method metric"`` columns and the index as columns (for CSV and markdown)."""
    flat = table.copy()
    flat.columns = [f"{m} {k}" for m, k in flat.columns]
    return flat.reset_index().rename(columns={"level_0": "scene", "level_1": "instance"})


def suite_markdown(long: pd.DataFrame) -> str:
    """The markdown of ``suite.md``."""
    from splatkit.eval import to_markdown

    md = "## mIoU / F1 per scene and instance\n\n" + to_markdown(flat_columns(paper_table(long)).round(3))
    loss = lighting_loss(long)
    if not loss.empty:
        md += "\n\n## Relative loss under different lighting (Instance_2 vs Instance_1, %)\n\n" + to_markdown(
            loss.round(1))
    return md


def write_suite_tables(summaries: list[dict], out: str | os.PathLike, *, root: str, seconds: float, config=None,
                       failed: dict[str, str] | None = None) -> dict:
    """Write ``suite_long.csv``, ``suite.md`` and ``suite.json`` into ``out``; returns what ``suite.json`` holds.

    Parameters
    ----------
    summaries : list of dict
        ``metrics.json`` contents, ``"instance"`` being the name the tables use.
    root : str
        The dataset root (recorded).
    seconds : float
        Wall time of the batch (recorded).
    config : DetectConfig, optional
        The batch's configuration (recorded with the provenance).
    failed : dict, optional
        Instance -> error of the tasks that failed (recorded).
    """
    from splatkit.io import write_json_atomic, write_text_atomic
    from splatkit.provenance import provenance

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    long = suite_table(summaries)
    write_text_atomic(out / "suite_long.csv", long.to_csv(index=False))
    prov = provenance(config)
    result = {"git_commit": prov["git_commit"], "git_dirty": prov["git_dirty"],
              "root": str(root), "n_instances": len(summaries), "seconds": round(seconds, 1),
              "long": long.to_dict(orient="records"), "lighting_loss": [],
              "stage_seconds": {s["instance"]: s.get("stage_seconds") for s in summaries},
              "failed": failed or {}, "provenance": prov}
    if not long.empty:
        result["lighting_loss"] = lighting_loss(long).to_dict(orient="records")
        write_text_atomic(out / "suite.md", suite_markdown(long) + "\n")
    write_json_atomic(out / "suite.json", result)
    return result


__all__ = ["suite_table", "paper_table", "lighting_loss", "flat_columns", "suite_markdown", "write_suite_tables",
           "split_name", "METRICS"]
