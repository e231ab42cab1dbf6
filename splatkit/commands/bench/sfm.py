"""``splatkit bench sfm``: the command line of :func:`splatkit.bench.sfm.bench_sfm`."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

DESCRIPTION = "SfM (pycolmap) poses from raw folders vs the synthetic suite's true poses (--detect: change metrics)"
#: ``splatkit bench`` adds the DetectConfig flags and passes the parsed configuration as ``args.detect_config``.
DETECT_OPTIONS = True


def command_line() -> str:
    """The command as typed: ``splatkit`` and this process's arguments."""
    return shlex.join(["splatkit", *sys.argv[1:]])


def add_arguments(parser) -> None:
    parser.add_argument("--suite", default="datasets/synth-paslcd", help="suite root (default: %(default)s)")
    parser.add_argument("--out", default="runs/sfm",
                        help="output root: registered instances and runs go here, the tables to OUT/sfm*.md/json "
                             "(default: %(default)s)")
    parser.add_argument("--instances", nargs="*", default=None, help="Scene/Instance_k names (default: all)")
    parser.add_argument("--matcher", default="exhaustive", choices=["exhaustive", "sequential", "vocabtree"])
    parser.add_argument("--mapper", default="incremental", choices=["auto", "incremental", "global"],
                        help="reference reconstruction (see splatkit register --help; default: %(default)s)")
    parser.add_argument("--camera-model", default="SIMPLE_RADIAL",
                        help="COLMAP camera model estimated before undistortion (default: %(default)s)")
    parser.add_argument("--camera-sharing", choices=["auto", "single", "per_image"], default="auto",
                        help="which photos share one camera model (see splatkit register --help)")
    parser.add_argument("--max-features", type=int, default=8192, help="SIFT features per image (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=-1)
    parser.add_argument("--reuse-registrations", action="store_true",
                        help="keep instances already registered under OUT with the same matcher / mapper / camera "
                             "options instead of registering them again (the global mapper's model varies between "
                             "runs: this compares detect settings on the same poses, and resumes a stopped run)")
    parser.add_argument("--detect", action="store_true",
                        help="also run the change pipeline on the SfM and the true-pose instance with the detect "
                             "options below and compare their mIoU / F1 (OUT/sfm_detect.md, OUT/sfm_detect.json)")
    parser.add_argument("--true-runs", default=None,
                        help="root of the true-pose runs, DIR/<Scene>/<Instance> (default: OUT/true_runs); a "
                             "`splatkit bench suite` output folder made with the same detect options makes them "
                             "free (stage cache; its keys do not cover code changes, so only reuse runs made with "
                             "the current code)")


def run(args) -> int:
    from splatkit.bench.sfm import bench_sfm
    from splatkit.bench.sfm_detect import failures, write_detect_report

    if args.true_runs and not args.detect:
        raise ValueError("--true-runs needs --detect")
    rows = bench_sfm(
        args.suite,
        args.out,
        instances=args.instances,
        matcher=args.matcher,
        mapper=args.mapper,
        camera_model=args.camera_model,
        camera_sharing=args.camera_sharing,
        max_features=args.max_features,
        num_threads=args.threads,
        progress=True,
        detect=args.detect_config if args.detect else None,
        true_runs=args.true_runs,
        reuse=args.reuse_registrations,
    )
    print(f"wrote {Path(args.out) / 'sfm.json'} ({len(rows)} instances; columns: reference/inference)")
    if args.detect:
        print("\n" + write_detect_report(rows, args.out, args.detect_config, command_line()))
        print(f"tables: {Path(args.out) / 'sfm_detect.md'}, {Path(args.out) / 'sfm_detect.json'}")
    return 0 if not failures(rows) else 1
