"""``splatkit bench lighting``: relative mIoU / F1 loss per method under mild and harsh relighting.

Reads the ``suite_long.csv`` of one or more ``splatkit bench suite`` outputs (e.g. a suite written by
``splatkit synth --lighting harsh``, run with the relighting option off and on) and
tabulates, per run and method, the mean over scenes of each lighting instance and its relative loss
against Instance_1 (same lighting): Instance_2 is PASLCD's different lighting (mild), Instance_3 the
harsh relighting (:func:`splatkit.synth.lighting.harsh_lighting`). Only scenes that have every compared
instance count, so the losses compare like with like.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from splatkit.batching.tables import LIGHTING, lighting_losses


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
