"""Hard stops: SIGTERM and SIGKILL of a running ``splatkit detect``, and the run-folder lock.

A stopped run resumes from its finished stages (``RUN/cache``) and ends with the same masks and
metrics as an uninterrupted run. The run here is the tiny synthetic scene at a few iterations, so
the whole file stays near a minute; ``KILL_POINTS`` are the stage files after which a run is killed
(a longer manual search kills at random moments: see ``docs/RELIABILITY.md``).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from splatkit.errors import InputError, RunLockedError
from splatkit.runlock import read_holder, run_lock

#: Stage files of ``RUN/cache`` after whose appearance a run is SIGKILLed (then resumed).
KILL_POINTS = ("candidates.json",)
#: The run is first stopped with SIGTERM once this stage file exists (after the reference stage).
TERM_POINT = "reference.json"
DETECT_OPTIONS = ["--ref-iters", "20", "--change-iters", "10", "--aug-iters", "10", "--downscale", "2", "--quiet"]
RESUME_MESSAGE = "interrupted; run the same command again to resume (finished stages are kept in"


def _detect_command(instance: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "splatkit.cli", "detect", str(instance), "--out", str(out), *DETECT_OPTIONS]


def _run(instance: Path, out: Path) -> subprocess.CompletedProcess:
    done = subprocess.run(_detect_command(instance, out), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def _start_and_signal(instance: Path, out: Path, stage_file: str, signum: int) -> subprocess.CompletedProcess:
    """Start a run, send ``signum`` once ``out/cache/stage_file`` exists; the finished process."""
    proc = subprocess.Popen(_detect_command(instance, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    target = out / "cache" / stage_file
    deadline = time.monotonic() + 600
    while not target.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, f"the run ended before {stage_file} could be signalled: {proc.stderr.read()[-2000:]}"
    proc.send_signal(signum)
    stdout, stderr = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def _outputs(run: Path) -> dict:
    """What must not depend on interruptions: the binary masks' bytes and the metrics of every method."""
    masks = {p.name: p.read_bytes() for p in sorted((run / "masks" / "binary").glob("*.png"))}
    assert masks, f"no masks in {run}"
    return {"masks": masks, "methods": json.loads((run / "metrics.json").read_text())["methods"]}


@pytest.fixture(scope="module")
def instance(tiny_suite) -> Path:
    return tiny_suite / "Tiny" / "Instance_1"


@pytest.fixture(scope="module")
def uninterrupted(instance, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("uninterrupted") / "run"
    _run(instance, out)
    return _outputs(out)


def test_stopped_and_killed_run_resumes_to_the_same_outputs(instance, uninterrupted, tmp_path):
    """SIGTERM after the first stage (clean stop, resume message, no native dump), SIGKILL at each of
    ``KILL_POINTS`` after that, then one more run: masks and metrics equal the uninterrupted run's."""
    out = tmp_path / "run"
    stopped = _start_and_signal(instance, out, TERM_POINT, signal.SIGTERM)
    assert stopped.returncode == 128 + signal.SIGTERM, stopped.stderr[-2000:]
    assert RESUME_MESSAGE in stopped.stderr and str(out) in stopped.stderr
    assert "stack trace" not in stopped.stderr and "*** SIGTERM" not in stopped.stderr  # glog's native dump
    assert "Traceback" not in stopped.stderr
    for stage_file in KILL_POINTS:
        killed = _start_and_signal(instance, out, stage_file, signal.SIGKILL)
        assert killed.returncode == -signal.SIGKILL
    _run(instance, out)
    assert _outputs(out) == uninterrupted
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")], "a half-written stage file was left behind"


# --------------------------------------------------------------------------------------------------- lock


def _hold_lock(run_dir: str, ready, release) -> None:
    with run_lock(run_dir):
        ready.set()
        release.wait(30)


def test_second_process_on_a_run_folder_is_refused_then_lock_is_released(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(str(tmp_path), ready, release))
    holder.start()
    try:
        assert ready.wait(60)
        with pytest.raises(RunLockedError, match=rf"{tmp_path}.*pid {holder.pid} .*another --out folder"):
            with run_lock(tmp_path):
                pass
        assert read_holder(tmp_path / ".lock")["pid"] == holder.pid
    finally:
        release.set()
        holder.join(30)
    with run_lock(tmp_path):  # released on exit
        assert read_holder(tmp_path / ".lock")["pid"] == os.getpid()
    assert read_holder(tmp_path / ".lock") == {}  # emptied on release


def test_lock_of_a_killed_process_is_taken_over(tmp_path):
    """SIGKILL leaves the lock file with the dead pid in it; the kernel released the flock, so the next run proceeds."""
    code = ("import sys, time\nfrom splatkit.runlock import run_lock\n"
            f"with run_lock({str(tmp_path)!r}):\n    print('locked', flush=True)\n    time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    with pytest.raises(RunLockedError):
        with run_lock(tmp_path):
            pass
    proc.kill()
    proc.wait(30)
    assert read_holder(tmp_path / ".lock")["pid"] == proc.pid  # the stale record is still there
    with run_lock(tmp_path):
        assert read_holder(tmp_path / ".lock")["pid"] == os.getpid()


def test_unwritable_run_folder_names_the_lock_file(tmp_path, monkeypatch):
    """EACCES on the lock file (simulated: the tests may run as root) names the file and the fix."""
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("splatkit.runlock.os.open", refuse)
    with pytest.raises(InputError, match=r"run/\.lock \(Permission denied\); choose a writable --out folder"):
        with run_lock(tmp_path / "run"):
            pass
