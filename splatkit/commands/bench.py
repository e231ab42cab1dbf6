"""``splatkit bench KIND``: benchmarks whose output is a table and a JSON file.

Each benchmark is a module of :mod:`splatkit.bench` with ``DESCRIPTION``, ``add_arguments(parser)``
and ``run(args) -> int``; modules without them (helpers) are ignored. A benchmark that runs the change
pipeline sets ``DETECT_OPTIONS = True``: this command then adds the DetectConfig flags and hands it the
parsed configuration as ``args.detect_config``.
"""

from __future__ import annotations

import importlib
import pkgutil

import splatkit.bench
from splatkit.commands.detect import add_detect_options, config_from_args


def _runner(module):
    def run(args):
        if getattr(module, "DETECT_OPTIONS", False):
            args.detect_config = config_from_args(args)
        return module.run(args)

    return run


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="run a benchmark (raster, suite, ...) and write a table + JSON",
                                   description=__doc__)
    kinds = parser.add_subparsers(dest="bench_kind", metavar="KIND")
    for info in sorted(pkgutil.iter_modules(splatkit.bench.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"splatkit.bench.{info.name}")
        if not all(hasattr(module, a) for a in ("DESCRIPTION", "add_arguments", "run")):
            continue
        sub = kinds.add_parser(info.name, help=module.DESCRIPTION, description=module.DESCRIPTION)
        module.add_arguments(sub)
        if getattr(module, "DETECT_OPTIONS", False):
            add_detect_options(sub)
        sub.set_defaults(func=_runner(module))
    parser.set_defaults(func=lambda args: parser.print_help() or 2)
