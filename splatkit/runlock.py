"""An advisory lock on a run folder, so two processes never write the same run at once.

The lock is ``RUN/.lock``, held with ``fcntl.flock`` on an open file descriptor: the kernel releases
it when the holder exits, however it exits (SIGKILL included), so a lock file left by a dead process
never blocks a new run. The file records who holds it (pid, host, start time) for the message a
second process prints. It is left in place, emptied, on release: deleting it would let a process
that opened the old file lock it while a third one locks a new file of the same name.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from splatkit.errors import InputError, RunLockedError

LOCK_NAME = ".lock"


@contextmanager
def run_lock(run_dir: str | os.PathLike) -> Iterator[Path]:
    """Hold ``run_dir/.lock`` for the duration of the ``with`` block.

    Parameters
    ----------
    run_dir : path
        The run folder (created if missing).

    Yields
    ------
    Path
        The lock file.

    Raises
    ------
    RunLockedError
        Another live process holds the lock (its pid, host and start time are named).
    InputError
        The lock file cannot be created (a read-only or full disk; the path is named).
    """
    run_dir = Path(run_dir)
    path = run_dir / LOCK_NAME
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as err:
        raise InputError(f"cannot create the run lock {path} ({err.strerror}); choose a writable --out folder") from err
    try:
        _acquire(fd, run_dir, path)
        _write_holder(fd, path)
        try:
            yield path
        finally:
            os.ftruncate(fd, 0)  # released: the next reader finds no holder
    finally:
        os.close(fd)  # closing the descriptor releases the flock


def _acquire(fd: int, run_dir: Path, path: Path) -> None:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise RunLockedError(_locked_message(run_dir, path, read_holder(path))) from None


def _write_holder(fd: int, path: Path) -> None:
    holder = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    try:
        os.ftruncate(fd, 0)  # a stale record of a dead holder is replaced
        os.pwrite(fd, (json.dumps(holder) + "\n").encode(), 0)
    except OSError as err:
        raise InputError(f"cannot write the run lock {path} ({err.strerror}); free disk space or choose a writable "
                         "--out folder") from err


def read_holder(path: str | os.PathLike) -> dict:
    """The ``pid``, ``host`` and ``started`` recorded in a lock file (empty when unreadable or released)."""
    try:
        holder = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
    return holder if isinstance(holder, dict) else {}


def _pid_alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, TypeError, OverflowError):
        return True  # another user's process, or a record we cannot judge: assume it runs
    return True


def _locked_message(run_dir: Path, path: Path, holder: dict) -> str:
    who = f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, started {holder.get('started', '?')}"
    message = f"run folder {run_dir} is in use by another splatkit process ({who})"
    if holder.get("host") == socket.gethostname() and not _pid_alive(holder.get("pid")):
        message += "; that pid has exited, so a process it started still holds the lock: stop it"
    return (f"{message}; wait for it to finish or stop it, or give another --out folder "
            f"(the lock is {path}, released automatically when its holder exits)")
