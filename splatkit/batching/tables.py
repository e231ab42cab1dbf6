"""The suite tables of a batch: per instance, per scene, per lighting instance, in the paper's layout (Table 3).

``suite_long.csv`` (one row per instance and method), ``suite.md`` (the paper's table and the relative
loss of each lighting instance against Instance_1: Instance_2, different lighting, and Instance_3, harsh
relighting, where the suite has it) and ``suite.json`` (both, with stage
seconds and provenance).
"""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from splatkit.synth.lighting import LIGHTING_CHANGE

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


#: The lighting change of each instance (none / mild / harsh; :data:`splatkit.synth.lighting.LIGHTING_CHANGE`).
LIGHTING = LIGHTING_CHANGE
LIGHTING_TITLES = {"mild": "different lighting (Instance_2 vs Instance_1, %)",
                   "harsh": "harsh relighting (Instance_3 vs Instance_1, %)"}


def lighting_losses(long: pd.DataFrame, metrics: tuple[str, ...] = ("miou", "mf1")) -> pd.DataFrame:
    """Per method and lighting: the mean score and its relative loss (%) against the same-lighting instance.

    Only scenes that have both the instance and Instance_1 count, so each loss compares like with like.

    Parameters
    ----------
    long : DataFrame
        One row per (scene, instance, method) with the ``metrics`` columns (``suite_long.csv``).
    metrics : tuple of str
        Score columns.

    Returns
    -------
    DataFrame
        Columns ``method``, ``lighting`` (the change: none / mild / harsh), ``scenes`` (how many scenes have both
        this instance and Instance_1), each metric's mean over those scenes and ``d_<metric>_pct``,
        ``100 (none - other) / none`` over the same scenes (0 for ``none``).
    """
    rows = []
    for (method, instance), group in long[long["instance"].isin(LIGHTING)].groupby(["method", "instance"]):
        same = long[(long["method"] == method) & (long["instance"] == "Instance_1")].set_index("scene")
        other = group.set_index("scene")
        scenes = sorted(set(same.index) & set(other.index))
        if not scenes:
            continue
        row: dict[str, object] = {"method": method, "lighting": LIGHTING[instance], "scenes": len(scenes)}
        for k in metrics:
            base, value = float(same.loc[scenes, k].mean()), float(other.loc[scenes, k].mean())
            row[k] = value
            row[f"d_{k}_pct"] = 100 * (base - value) / base if base > 0 else float("nan")
        rows.append(row)
    order = {v: i for i, v in enumerate(LIGHTING.values())}
    out = pd.DataFrame(rows)
    return out.sort_values(["method", "lighting"], key=lambda c: c.map(order) if c.name == "lighting" else c,
                           ignore_index=True) if not out.empty else out


def lighting_loss(long: pd.DataFrame, lighting: str = "mild") -> pd.DataFrame:
    """Relative mIoU / F1 loss (%) of one lighting against Instance_1, per method (the paper's robustness table).

    ``lighting="mild"`` is Instance_2 (PASLCD's different lighting), ``"harsh"`` Instance_3. Columns
    ``method``, ``d_miou_pct``, ``d_mf1_pct``; empty when the suite lacks either instance.
    """
    if lighting not in LIGHTING_TITLES:
        raise ValueError(f"lighting must be one of {', '.join(LIGHTING_TITLES)}, got {lighting!r}")
    table = lighting_losses(long)
    if table.empty:
        return table
    return table[table["lighting"] == lighting][["method", "d_miou_pct", "d_mf1_pct"]].reset_index(drop=True)


def flat_columns(table: pd.DataFrame) -> pd.DataFrame:
    """``paper_table`` with ``"method metric"`` columns and the index as columns (for CSV and markdown)."""
    flat = table.copy()
    flat.columns = [f"{m} {k}" for m, k in flat.columns]
    return flat.reset_index().rename(columns={"level_0": "scene", "level_1": "instance"})


def lighting_table(long: pd.DataFrame) -> pd.DataFrame:
    """One row per method, a column group per lighting change (none / mild / harsh): mean mIoU and F1 over the
    scenes that have the instance and Instance_1, and the relative mIoU loss (%) against no change.

    Columns are ``"<lighting> <metric>"`` (``metric``: miou, mf1, d_miou_pct), methods in the run's order;
    empty when the suite has no lighting instance.
    """
    table = lighting_losses(long)
    if table.empty:
        return table
    order = {v: i for i, v in enumerate(LIGHTING.values())}
    lightings = sorted(table["lighting"].unique(), key=order.__getitem__)
    wide = table.pivot(index="method", columns="lighting", values=["miou", "mf1", "d_miou_pct"])
    wide = wide.reindex(index=list(dict.fromkeys(long["method"])),
                        columns=[(k, light) for light in lightings for k in ("miou", "mf1", "d_miou_pct")])
    wide.columns = [f"{light} {k}" for k, light in wide.columns]
    return wide.reset_index()


def suite_markdown(long: pd.DataFrame) -> str:
    """The markdown of ``suite.md``."""
    from splatkit.eval import to_markdown

    md = "## mIoU / F1 per scene and instance\n\n" + to_markdown(flat_columns(paper_table(long)).round(3))
    by_lighting = lighting_table(long)
    if len(by_lighting.columns) > 4:  # more than the group of Instance_1
        md += ("\n\n## By lighting change (none / mild / harsh): mean over scenes, and mIoU loss (%) against none"
               "\n\n") + to_markdown(
            by_lighting.round(3))
    for lighting, title in LIGHTING_TITLES.items():
        loss = lighting_loss(long, lighting)
        if not loss.empty:
            md += f"\n\n## Relative loss under {title}\n\n" + to_markdown(loss.round(1))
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
        result["lighting_loss"] = lighting_losses(long).to_dict(orient="records")
        write_text_atomic(out / "suite.md", suite_markdown(long) + "\n")
    write_json_atomic(out / "suite.json", result)
    return result


__all__ = ["suite_table", "paper_table", "lighting_loss", "lighting_losses", "lighting_table", "LIGHTING",
           "flat_columns", "suite_markdown", "write_suite_tables", "split_name", "METRICS"]
