"""Start ``splatkit`` commands as processes a test can SIGKILL at chosen moments, without paying the imports each time.

A server process (``python tests/killable.py``) imports what ``splatkit detect`` needs once, then forks one
child per command: the child runs :func:`splatkit.cli.main` as the ``splatkit`` executable would, with its
output in a log file, and is an ordinary process to kill. The server only imports (one single-threaded
Adam step included, the fused-Adam probe of :mod:`splatkit.train`): no numba or OpenMP thread pool
exists yet to be forked half-alive.

A child may hold one write half done: when it writes the file named ``hold`` (a file name, no folder)
through :func:`splatkit.io.atomic_output`, the content goes to the temporary file as usual, which is then
cut to half its size; the temporary path is written to ``marker`` and the child waits to be killed, before
the rename. That is the state a kill in the middle of the write leaves: a partial temporary file, and
under the final name the previous content or nothing. ``hold="-"`` holds nothing and appends the name of
every file written through ``atomic_output`` to ``marker`` (the write moments one can choose from).

Protocol (one JSON object per line): the test sends ``{"argv": [...], "log": PATH, "hold": NAME or null,
"marker": PATH or null}`` and reads back ``{"pid": PID}``; it sends ``{"wait": PID}`` and reads back
``{"returncode": RC}`` (negative: killed by that signal, as :mod:`subprocess` reports it).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path


def _holding(atomic_output, hold: str, marker: Path):
    @contextlib.contextmanager
    def held_atomic_output(path, tmp=None, **options):
        with atomic_output(path, tmp, **options) as tmp_path:
            yield tmp_path
            if hold == "-":
                with marker.open("a", encoding="utf-8") as log:
                    log.write(Path(path).name + "\n")
            elif Path(path).name == hold:
                with open(tmp_path, "r+b") as f:
                    f.truncate(f.seek(0, 2) // 2)
                part = marker.with_name(marker.name + ".part")
                part.write_text(str(tmp_path), encoding="utf-8")
                os.replace(part, marker)  # the test sees the marker whole or not at all
                time.sleep(3600)

    return held_atomic_output


def _child(request: dict) -> None:
    """Run one command in this (forked) process; never returns."""
    code = 1
    try:
        log = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(log, 1)
        os.dup2(log, 2)
        sys.stdin = open(os.devnull)
        import splatkit.io

        if request.get("hold"):
            # every writer looks atomic_output up in splatkit.io when it is called or first imported
            splatkit.io.atomic_output = _holding(splatkit.io.atomic_output, request["hold"], Path(request["marker"]))
        for name, module in list(sys.modules.items()):
            if name.startswith("splatkit.") and getattr(module, "atomic_output", None) is not None:
                module.atomic_output = splatkit.io.atomic_output  # type: ignore[attr-defined]
        from splatkit.cli import main

        code = main(request["argv"])
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else int(exit_.code is not None)
    except BaseException:  # noqa: BLE001 - the log is the report
        import traceback

        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def serve() -> None:
    """Import once, then fork a child per request read from stdin."""
    import numba  # noqa: F401
    import open3d  # noqa: F401
    import pycolmap  # noqa: F401
    import torch  # noqa: F401

    import splatkit.change.pipeline  # noqa: F401
    import splatkit.cli  # noqa: F401
    import splatkit.commands.detect  # noqa: F401
    import splatkit.export  # noqa: F401

    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        request = json.loads(line)
        if "wait" in request:
            _, status = os.waitpid(request["wait"], 0)
            print(json.dumps({"returncode": -os.WTERMSIG(status) if os.WIFSIGNALED(status)
                              else os.WEXITSTATUS(status)}), flush=True)
            continue
        pid = os.fork()
        if pid == 0:
            try:
                _child(request)
            finally:
                os._exit(1)  # never back into this loop, whatever _child raised
        print(json.dumps({"pid": pid}), flush=True)


class Server:
    """The test's end: ``start`` a command, ``kill`` it, ``wait`` for its return code."""

    def __init__(self, env: dict | None = None):
        self.proc = subprocess.Popen([sys.executable, __file__], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, env=env)
        self.running: set[int] = set()
        assert self._read() == {"ready": True}

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        assert line, f"the fork server ended (exit {self.proc.poll()})"
        return json.loads(line)

    def _send(self, request: dict) -> dict:
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def start(self, argv: list[str], log: Path, hold: str | None = None, marker: Path | None = None) -> int:
        request = {"argv": argv, "log": str(log), "hold": hold, "marker": str(marker) if marker else None}
        pid = self._send(request)["pid"]
        self.running.add(pid)
        return pid

    def wait(self, pid: int) -> int:
        self.running.discard(pid)
        return self._send({"wait": pid})["returncode"]

    def run(self, argv: list[str], log: Path) -> int:
        return self.wait(self.start(argv, log))

    def kill(self, pid: int) -> int:
        os.kill(pid, signal.SIGKILL)
        return self.wait(pid)

    def close(self) -> None:
        """Kill what still runs (a held child left by a failed test would keep its run lock), then stop."""
        for pid in list(self.running):
            self.kill(pid)
        self.proc.stdin.close()
        self.proc.wait(30)


if __name__ == "__main__":
    serve()
