"""``splatkit bench KIND``: benchmarks whose output is a table and a JSON file.

Each benchmark has a command-line module here, :mod:`splatkit.commands.bench`, with ``DESCRIPTION``,
``add_arguments(parser)`` and ``run(args) -> int``, which parses the flags, calls the typed function of
its library module :mod:`splatkit.bench` and prints; modules without them (helpers) are ignored. A
benchmark that runs the change pipeline sets ``DETECT_OPTIONS = True``: this command then adds the
DetectConfig flags and hands it the parsed configuration as ``args.detect_config``.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType

from splatkit.commands.detect import add_detect_options, config_from_args

_HOOKS = ("DESCRIPTION", "add_arguments", "run")


def _runner(module: ModuleType):
    def run(args):
        if getattr(module, "DETECT_OPTIONS", False):
            args.detect_config = config_from_args(args)
        return module.run(args)

    return run


def _benchmarks() -> dict[str, ModuleType]:
    """Benchmark name -> its command-line module (of this package)."""
    found = {}
    for info in pkgutil.iter_modules(__path__):
        module = importlib.import_module(f"{__name__}.{info.name}")
        if all(hasattr(module, a) for a in _HOOKS):
            found[info.name.replace("_", "-")] = module  # module change_types: splatkit bench change-types
    return found


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="run a benchmark (raster, suite, ...) and write a table + JSON",
                                   description=__doc__)
    kinds = parser.add_subparsers(dest="bench_kind", metavar="KIND")
    for name, module in sorted(_benchmarks().items()):
        sub = kinds.add_parser(name, help=module.DESCRIPTION, description=module.DESCRIPTION)
        module.add_arguments(sub)
        if getattr(module, "DETECT_OPTIONS", False):
            add_detect_options(sub)
        sub.set_defaults(func=_runner(module))
    parser.set_defaults(func=lambda args: parser.print_help() or 2)


__all__ = ["add_parser"]
