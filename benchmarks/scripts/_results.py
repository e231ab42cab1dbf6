"""What the benchmark scripts that read a finished ``splatkit bench suite`` output share."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def suite_runs(runs: Path, marker: str) -> list[Path]:
    """The run folders ``runs/<Scene>/<Instance>`` that hold ``marker`` (a path inside a run), sorted."""
    depth = len(Path(marker).parts)
    return [path.parents[depth - 1] for path in sorted(Path(runs).glob(f"*/*/{marker}"))]


def write_result(out: Path, script: str, argv: Sequence[str], body: str) -> str:
    """Write ``out``: the exact command (``python benchmarks/scripts/<script> <argv>``), then ``body``."""
    text = f"```\npython benchmarks/scripts/{script} {' '.join(argv)}\n```\n\n{body}\n"
    Path(out).write_text(text)
    return text
