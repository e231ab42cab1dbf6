"""``splatkit bench train``: the command line of :func:`splatkit.bench.train.bench_train`."""

from __future__ import annotations

from pathlib import Path

DESCRIPTION = "per-step time breakdown of fit (before/after the step optimisations) on a synthetic instance"


def add_arguments(parser) -> None:
    from splatkit.bench.train import DEFAULT_COUNTS, DEFAULT_INSTANCE, MODES

    parser.add_argument("--instance", default=DEFAULT_INSTANCE, help="instance folder (default: %(default)s)")
    parser.add_argument("--counts", type=int, nargs="+", default=list(DEFAULT_COUNTS), help="Gaussian counts")
    parser.add_argument("--steps", type=int, default=20, help="steps per measurement")
    parser.add_argument("--repeats", type=int, default=3, help="fit timings per case (median)")
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    parser.add_argument("--model", default=None, help="a trained PLY instead of the synthetic model")
    parser.add_argument("--change", action="store_true", help="train with the change stream (stage 3)")
    parser.add_argument("--downscale", type=float, default=1.0,
                        help="load the views at 1/DOWNSCALE of their size (2: the suite's 120x68); run with "
                             "NUMBA_NUM_THREADS=1 to time a Ray task's one thread (default: %(default)s)")
    parser.add_argument("--out", default="benchmarks/results/train_step", help="output stem (.json, .md)")
    parser.add_argument("--baseline", metavar="REV", default=None,
                        help="measure the code of git revision REV (a temporary worktree) beside the current code, "
                             "alternating, and tabulate the speed-ups (--modes is then 'after' for both)")
    parser.add_argument("--rounds", type=int, default=2, help="with --baseline: rounds of the two codes (default 2)")


def command_line(args) -> str:
    """The ``splatkit bench train`` command recorded with the results (instance, counts, steps, repeats, ...)."""
    from splatkit.bench.train import DEFAULT_INSTANCE

    return "splatkit bench train " + " ".join(
        ([f"--instance {args.instance}"] if args.instance != DEFAULT_INSTANCE else [])
        + [f"--counts {' '.join(map(str, args.counts))}", f"--steps {args.steps}", f"--repeats {args.repeats}"]
        + (["--change"] if args.change else []) + ([f"--model {args.model}"] if args.model else [])
        + ([f"--downscale {args.downscale:g}"] if args.downscale != 1 else [])
        + ([f"--baseline {args.baseline}", f"--rounds {args.rounds}"] if args.baseline else []))


def run(args) -> int:
    from splatkit.bench.train import bench_train

    bench_train(args.instance, args.counts, steps=args.steps, repeats=args.repeats, modes=args.modes,
                model=args.model, change=args.change, out=args.out, command=command_line(args), progress=True,
                baseline=args.baseline, rounds=args.rounds, downscale=args.downscale)
    out = Path(args.out)
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0
