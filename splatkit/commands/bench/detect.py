"""``splatkit bench detect``: the command line of :func:`splatkit.bench.detect.bench_detect`."""

from __future__ import annotations

from pathlib import Path

from splatkit.bench.detect import DEFAULT_INSTANCES, bench_detect, markdown_table
from splatkit.change import DetectConfig

DESCRIPTION = "the paper-length detect run per instance in a fresh process: wall time, stages, ms/step, peak RSS"
#: ``splatkit bench`` adds the DetectConfig flags (--ref-iters, --device, --backend, ...) as ``args.detect_config``.
DETECT_OPTIONS = True


def add_arguments(parser) -> None:
    parser.add_argument("--instances", nargs="+", default=list(DEFAULT_INSTANCES),
                        help="instance folders (default: %(default)s)")
    parser.add_argument("--out", default="runs/bench_detect",
                        help="run folders go to OUT/<Scene>_<Instance>, replaced on every run (default: %(default)s)")
    parser.add_argument("--json", default="benchmarks/results/detect/detect.json",
                        help="result JSON; the markdown table goes next to it (default: %(default)s)")
    parser.add_argument("--baseline", metavar="REV",
                        help="also run every instance with the code of git revision REV (a commit, tag or branch, "
                             "checked out in a temporary worktree), back to back with the current code, and "
                             "tabulate the speed-ups")


def run(args) -> int:
    config = getattr(args, "detect_config", None) or DetectConfig()
    table = bench_detect(args.instances, args.out, config, json_path=args.json, baseline=args.baseline)
    print(markdown_table(table))
    print(f"wrote {args.json} and {Path(args.json).with_suffix('.md')}")
    return 0
