"""Hard stops: SIGTERM and SIGKILL of a running ``splatkit detect``, and the run-folder lock.

A stopped run resumes from its finished stages (``RUN/cache``) and ends with the same masks and
metrics as an uninterrupted run. The run here is the tiny synthetic scene at a few iterations. The
SIGKILLs go to commands forked from a server that imported splatkit once (``tests/killable.py``), so
the many restarts cost the work resumed, not the imports; SIGTERM goes to the real ``splatkit`` process.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from killable import Server

from splatkit.errors import InputError, RunLockedError
from splatkit.runlock import read_holder, run_lock


@dataclass(frozen=True)
class Kill:
    """A moment to SIGKILL a run at: in the middle of writing ``file`` (``when="write"``: half of it in its
    temporary file, not renamed), or inside the work of ``stage`` (``when="during"``: ``fraction`` of the
    uninterrupted run's time for that stage after the start, a seeded random draw)."""

    when: str
    file: str = ""
    stage: str = ""
    fraction: float = 0.0


_draws = random.Random(25)


def _during(stage: str) -> Kill:
    # At most half the stage's time: the run, which also loads the finished stages first, is still inside it.
    return Kill("during", stage=stage, fraction=_draws.uniform(0.1, 0.5))


#: The SIGKILL moments of one run, in the order the run reaches them; each kill is resumed by the next
#: start. A stage's writes come before the kill inside it, so a kill that lands late still leaves every later
#: moment ahead of the run: the stage models and candidate masks of ``RUN/cache`` and a stage stamp
#: mid-write, every stage mid-work, and the outputs (a mask, the change-coloured model, the metrics) mid-write.
KILL_POINTS = (
    Kill("write", "reference.ply"), Kill("write", "reference.json"), _during("reference"),
    Kill("write", "inference_masks.npz"), Kill("write", "candidates.json"), _during("candidates"),
    Kill("write", "change.ply"), _during("change"),
    Kill("write", "augmented.ply"), _during("augment"),
    Kill("write", "test_002.png"), Kill("write", "change_3dgs.ply"), Kill("write", "metrics.json"),
)
#: The run is first stopped with SIGTERM once this stage file exists (after the reference stage).
TERM_POINT = "reference.json"
DETECT_OPTIONS = ["--ref-iters", "20", "--change-iters", "10", "--aug-iters", "10", "--downscale", "2",
                  "--feature-size", "224", "--quiet"]
RESUME_MESSAGE = "interrupted; run the same command again to resume (finished stages are kept in"


def _detect_args(instance: Path, out: Path) -> list[str]:
    return ["detect", str(instance), "--out", str(out), *DETECT_OPTIONS]


def _outputs(run: Path) -> dict:
    """What must not depend on interruptions: the binary masks' bytes and the metrics of every method."""
    masks = {p.name: p.read_bytes() for p in sorted((run / "masks" / "binary").glob("*.png"))}
    assert masks, f"no masks in {run}"
    return {"masks": masks, "methods": json.loads((run / "metrics.json").read_text())["methods"]}


def _stage_seconds(run: Path) -> dict[str, float]:
    return json.loads((run / "metrics.json").read_text())["stage_seconds"]


def _ended(pid: int) -> bool:
    """Whether the server's child ``pid`` has exited (a zombie until the server waits for it)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def _wait_for(path: Path, pid: int, log: Path, what: str) -> None:
    deadline = time.monotonic() + 300
    while not path.exists():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        if _ended(pid):
            pytest.fail(f"the run ended before {what}: {log.read_text()[-2000:]}")
        time.sleep(0.01)


@pytest.fixture(scope="module")
def instance(tiny_suite) -> Path:
    return tiny_suite / "Tiny" / "Instance_1"


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    s.close()


@pytest.fixture(scope="module")
def uninterrupted(instance, server, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("uninterrupted") / "run"
    log = out.parent / "log.txt"
    assert server.run(_detect_args(instance, out), log) == 0, log.read_text()[-2000:]
    return out


def test_stopped_run_exits_cleanly_with_the_resume_message(instance, tmp_path):
    """SIGTERM to the real ``splatkit detect`` process after the first stage: exit 143, the resume message, no
    native stack dump (pycolmap's glog handler) and no traceback."""
    out = tmp_path / "run"
    command = [sys.executable, "-m", "splatkit.cli", *_detect_args(instance, out)]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    target = out / "cache" / TERM_POINT
    deadline = time.monotonic() + 300
    while not target.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, f"the run ended before {TERM_POINT}: {proc.stderr.read()[-2000:]}"
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, stderr[-2000:]
    assert RESUME_MESSAGE in stderr and str(out) in stderr
    assert "stack trace" not in stderr and "*** SIGTERM" not in stderr  # glog's native dump
    assert "Traceback" not in stderr


def test_run_killed_at_every_stage_and_write_resumes_to_the_same_outputs(instance, server, uninterrupted, tmp_path):
    """SIGKILL at each of ``KILL_POINTS`` in turn, each kill resumed by the next start, then one more run: the
    masks and metrics equal the uninterrupted run's, and no half-written file was read or left behind."""
    out, stage_seconds = tmp_path / "run", _stage_seconds(uninterrupted)
    for i, point in enumerate(KILL_POINTS):
        log, marker = tmp_path / f"kill_{i}.log", tmp_path / f"kill_{i}.marker"
        if point.when == "write":
            pid = server.start(_detect_args(instance, out), log, hold=point.file, marker=marker)
            _wait_for(marker, pid, log, f"the write of {point.file}")
            partial = Path(marker.read_text())
            assert partial.is_file() and not partial.with_name(point.file).exists(), \
                f"{point.file}: the partial write should sit in {partial.name} only"
        else:
            pid = server.start(_detect_args(instance, out), log)
            time.sleep(point.fraction * stage_seconds[point.stage])
        assert server.kill(pid) == -signal.SIGKILL, f"{point} did not kill the run: {log.read_text()[-2000:]}"
    log = tmp_path / "final.log"
    assert server.run(_detect_args(instance, out), log) == 0, log.read_text()[-2000:]
    assert _outputs(out) == _outputs(uninterrupted)
    assert not [p for p in out.rglob("*") if ".tmp" in p.name], "a half-written file was left behind"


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
