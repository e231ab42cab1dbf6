"""The ``splatkit`` command.

Each sub-command lives in its own module under :mod:`splatkit.commands` and exposes
``add_parser(subparsers)``; the parser it registers sets ``func`` to the handler. Modules are
discovered, so adding a command never touches this file.

Errors caused by the user's input (:class:`~splatkit.errors.SplatkitError`, and the builtin
``FileNotFoundError`` / ``ValueError`` they derive from) print one line, ``splatkit CMD: error:
MESSAGE``, and exit 1; ``splatkit --debug CMD ...`` shows the traceback instead. SIGINT and SIGTERM
stop the command with a message saying how to resume, exit 130 / 143.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import splatkit
import splatkit.commands
from splatkit.errors import SplatkitError

#: Commands that never read a COLMAP model, so need not load pycolmap before the signal handlers.
_WITHOUT_PYCOLMAP = frozenset({"eval", "view", "stats"})
#: Errors caused by the user's input: one line, no traceback.
_INPUT_ERRORS = (SplatkitError, FileNotFoundError, ValueError)
#: The signals that stop a command cleanly.
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stopped(BaseException):
    """Raised in the main thread by SIGINT or SIGTERM (a BaseException: ``except Exception`` lets it pass)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="splatkit",
        description="Find what changed in a scene between two photo captures with a change-aware 3DGS "
        "(MV-3DCD, CVPR 2025).",
    )
    parser.add_argument("--version", action="version", version=f"splatkit {splatkit.__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="show the full traceback of an error instead of its one-line message")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(splatkit.commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"splatkit.commands.{info.name}")
        module.add_parser(sub)
    return parser


def _load_pycolmap() -> None:
    """Import pycolmap now, so that the handlers installed next replace the ones it installs.

    Importing pycolmap installs glog's failure signal handler, which answers SIGTERM with a native
    stack dump; Python's handler set after the import takes its place. open3d goes first: the other
    order corrupts the heap once Open3D ray casting runs in the same process.
    """
    try:
        import open3d  # noqa: F401
        import pycolmap  # noqa: F401
    except ImportError:
        pass  # a command that needs them reports the missing package itself


def _raise_stopped(signum, frame) -> None:
    signal.signal(signum, signal.SIG_DFL)  # a second signal stops at once
    raise Stopped(signum)


@contextmanager
def _stop_handlers() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Stopped` inside the block; the previous handlers come back after."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return
    previous = {s: signal.getsignal(s) for s in _STOP_SIGNALS}
    for s in _STOP_SIGNALS:
        signal.signal(s, _raise_stopped)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)


def _stop_signal(err: BaseException) -> int | None:
    """The signal behind ``err``, or None when it is not a stop.

    A signal that arrives while a compiled kernel runs raises :class:`Stopped` as the kernel
    returns, and the interpreter reports that as a ``SystemError`` whose cause is the
    ``Stopped``; the chain of causes and contexts is searched for it.
    """
    seen: set[int] = set()
    current: BaseException | None = err
    while current is not None and id(current) not in seen:
        if isinstance(current, Stopped):
            return current.signum
        if isinstance(current, KeyboardInterrupt):
            return int(signal.SIGINT)
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return None


def _resume_hint(args) -> str:
    run = getattr(args, "out", None) or "RUN"
    return f"interrupted; run the same command again to resume (finished stages are kept in {run}/cache)"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    if args.command not in _WITHOUT_PYCOLMAP:
        _load_pycolmap()
    try:
        with _stop_handlers():
            return int(args.func(args) or 0)
    except BaseException as err:
        signum = _stop_signal(err)
        if args.debug or (signum is None and not isinstance(err, _INPUT_ERRORS)):
            raise
        if signum is not None:
            print(f"\nsplatkit {args.command}: {_resume_hint(args)}", file=sys.stderr)
            return 128 + signum
        # Input errors carry a message naming the file and the fix; a traceback would bury it.
        print(f"splatkit {args.command}: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
