"""``splatkit bench lighting``: relative mIoU / F1 loss per method under mild and harsh relighting.

Reads the ``suite_long.csv`` of one or more ``splatkit bench suite`` outputs (e.g. a suite written by
``splatkit synth --lighting harsh``, run with the relighting option off and on) and
tabulates, per run and method, the mean over scenes of each lighting instance and its relative loss
against Instance_1 (same lighting): Instance_2 is PASLCD's different lighting (mild), Instance_3 the
harsh relighting (:func:`splatkit.synth.scene.harsh_lighting`). Only scenes that have every compared
instance count, so the losses compare like with like.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

#: Lighting of each instance of the synthetic suite, against its inference capture.
LIGHTING = {"Instance_1": "same", "Instance_2": "mild", "Instance_3": "harsh"}


def lighting_losses(long: pd.DataFrame, metrics: tuple[str, ...] = ("miou", "mf1")) -> pd.DataFrame:
    """Per method and lighting: the mean score and its relative loss (%) against the same-lighting instance.

    Parameters
    ----------
    long : DataFrame
        One row per (scene, instance, method) with the ``metrics`` columns (``suite_long.csv``).
    metrics : tuple of str
        Score columns.

    Returns
    -------
    DataFrame
        Columns ``method``, ``lighting`` (same / mild / harsh), ``scenes`` (how many scenes have both
        this instance and Instance_1), each metric's mean over those scenes and ``d_<metric>_pct``,
        ``100 (same - other) / same`` over the same scenes (0 for ``same``).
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
            row[k] = round(value, 4)
            row[f"d_{k}_pct"] = round(100 * (base - value) / base, 1) if base > 0 else float("nan")
        rows.append(row)
    order = {v: i for i, v in enumerate(LIGHTING.values())}
    out = pd.DataFrame(rows)
    return out.sort_values(["method", "lighting"], key=lambda c: c.map(order) if c.name == "lighting" else c,
                           ignore_index=True) if not out.empty else out


def long_of(path: str | Path) -> pd.DataFrame:
    """The long suite table of a suite output folder (its ``suite_long.csv``) or of a CSV file."""
    p = Path(path)
    return pd.read_csv(p / "suite_long.csv" if p.is_dir() else p)


def bench_lighting(runs: list[str | Path]) -> pd.DataFrame:
    """:func:`lighting_losses` of every suite output in ``runs``, with a ``run`` column (the folder's name)."""
    tables = []
    for path in runs:
        table = lighting_losses(long_of(path))
        table.insert(0, "run", Path(path).name if Path(path).is_dir() else Path(path).parent.name)
        tables.append(table)
    return pd.concat(tables, ignore_index=True)


__all__ = ["LIGHTING", "lighting_losses", "long_of", "bench_lighting"]
