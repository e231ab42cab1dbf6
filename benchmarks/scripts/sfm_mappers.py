"""Pose errors of the reference mappers side by side, from `splatkit bench sfm` outputs.

    python benchmarks/scripts/sfm_mappers.py OUT.md incremental=runs/sfm_mapper_incremental \\
        global=runs/sfm_mapper_global auto=runs/sfm_detect_auto

Each ``label=DIR`` is a ``splatkit bench sfm --out DIR`` folder (its ``sfm.json``). The table lists per
instance the registered images and the median rotation / centre errors of reference and inference
images (after a Sim(3) alignment to the true poses) per mapper, the mapper ``auto`` kept, and means.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from splatkit.metrics import to_markdown


def load(folder: Path) -> dict[str, dict]:
    return {row["instance"]: row for row in json.loads((folder / "sfm.json").read_text())}


def cell(row: dict | None) -> tuple[str, float, float]:
    """(table cell, mean of the ref/inf median rotation errors, inference centre error) of one row."""
    if row is None:
        return "-", np.nan, np.nan
    if "error" in row:
        return "failed", np.nan, np.nan
    ref, inf = row["reference"], row["inference"]
    rot = (ref["rotation_deg_median"] + inf["rotation_deg_median"]) / 2
    text = (f"{row['n_reference']}/{row['n_reference_total']}, {row['n_inference']}/{row['n_inference_total']}; "
            f"{ref['rotation_deg_median']:.2f}° / {inf['rotation_deg_median']:.2f}°")
    return text, rot, inf["center_rel_median"]


def main(argv: list[str]) -> int:
    out, runs = Path(argv[0]), dict(a.split("=", 1) for a in argv[1:])
    tables = {label: load(Path(d)) for label, d in runs.items()}
    names = sorted({n for t in tables.values() for n in t})
    rows, stats = [], {label: [] for label in tables}
    for name in names:
        row = {"instance": name}
        for label, t in tables.items():
            text, rot, _ = cell(t.get(name))
            row[label] = text
            stats[label].append(rot)
            if label == "auto" and name in t:
                row["auto kept"] = (t[name].get("reference_mapping") or {}).get("chosen", "?")
        rows.append(row)
    mean = {"instance": "mean rotation error (instances registered by all)"}
    ok = np.all([np.isfinite(v) for v in stats.values()], axis=0)
    for label, v in stats.items():
        mean[label] = f"{np.mean(np.asarray(v)[ok]):.2f}° over {int(ok.sum())}"
    failed = {"instance": "failed instances"}
    for label, v in stats.items():
        failed[label] = str(int(np.sum(~np.isfinite(v))))
    rows += [mean, failed]
    table = pd.DataFrame(rows).fillna("")
    text = (f"```\npython benchmarks/scripts/sfm_mappers.py {' '.join(argv)}\n```\n\n"
            "Per mapper: registered reference / inference images; median rotation error of the reference / "
            "inference images after a Sim(3) alignment to the true poses.\n\n" + to_markdown(table) + "\n")
    out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
