"""The CLI's error promise: one line without a traceback for input errors, the traceback with --debug,
and a clean stop on SIGINT / SIGTERM."""

from __future__ import annotations

import argparse
import os
import signal

import pytest

import splatkit.cli as cli
from splatkit.errors import ConfigError, InputError, MissingInputError, RunLockedError, SplatkitError


def _parser_with(func):
    """The real top-level parser with one extra command ``boom`` whose handler is ``func``."""
    def build() -> argparse.ArgumentParser:
        parser = real_build()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        boom = sub.add_parser("boom")
        boom.add_argument("--out", default="RUNDIR")
        boom.set_defaults(func=func)
        return parser

    real_build = cli.build_parser
    return build


def _raiser(error: BaseException):
    def func(args):
        raise error
    return func


@pytest.mark.parametrize("error", [
    InputError("images/a.png: cannot read image; re-export it"),
    ConfigError("--ref-iters must be positive, got -5"),
    MissingInputError("sparse/0 not found; run `splatkit register`"),
    RunLockedError("run folder R is in use by pid 7"),
    FileNotFoundError("plain missing file x"),
    ValueError("plain bad value y"),
])
def test_input_errors_print_one_line_and_exit_1(monkeypatch, capsys, error):
    monkeypatch.setattr(cli, "build_parser", _parser_with(_raiser(error)))
    assert cli.main(["boom"]) == 1
    err = capsys.readouterr().err
    assert err == f"splatkit boom: error: {error}\n"
    assert "Traceback" not in err


def test_debug_re_raises_with_the_traceback(monkeypatch):
    monkeypatch.setattr(cli, "build_parser", _parser_with(_raiser(InputError("bad file z"))))
    with pytest.raises(InputError, match="bad file z"):
        cli.main(["--debug", "boom"])


def test_a_bug_is_not_dressed_as_an_input_error(monkeypatch):
    monkeypatch.setattr(cli, "build_parser", _parser_with(_raiser(KeyError("internal"))))
    with pytest.raises(KeyError):
        cli.main(["boom"])


def test_every_splatkit_error_keeps_its_builtin_base():
    assert issubclass(InputError, ValueError) and issubclass(ConfigError, ValueError)
    assert issubclass(MissingInputError, FileNotFoundError) and issubclass(RunLockedError, RuntimeError)
    assert all(issubclass(e, SplatkitError) for e in (InputError, ConfigError, MissingInputError, RunLockedError))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signals_stop_with_the_resume_message(monkeypatch, capsys, signum):
    def func(args):
        os.kill(os.getpid(), signum)
        raise AssertionError("the signal should have stopped the command")

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    monkeypatch.setattr(cli, "build_parser", _parser_with(func))
    assert cli.main(["boom", "--out", "my/run"]) == 128 + signum
    assert ("splatkit boom: interrupted; run the same command again to resume (finished stages are kept in "
            "my/run/cache)") in capsys.readouterr().err
    assert {s: signal.getsignal(s) for s in before} == before  # the caller's handlers are back


def _stopped_inside_a_kernel(args):
    # What CPython reports when the signal handler raises as a compiled (numba) kernel returns.
    try:
        raise cli.Stopped(signal.SIGTERM)
    except cli.Stopped as stop:
        raise SystemError("CPUDispatcher(<function _bin_kernel>) returned a result with an exception set") from stop


def test_a_stop_the_interpreter_wrapped_is_still_a_stop(monkeypatch, capsys):
    """SIGTERM landing inside a numba kernel surfaces as ``SystemError`` caused by ``Stopped``: still exit 143
    with the resume message and no traceback."""
    monkeypatch.setattr(cli, "build_parser", _parser_with(_stopped_inside_a_kernel))
    assert cli.main(["boom", "--out", "my/run"]) == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert "interrupted; run the same command again to resume" in err and "Traceback" not in err


def test_a_system_error_without_a_stop_keeps_its_traceback(monkeypatch):
    monkeypatch.setattr(cli, "build_parser", _parser_with(_raiser(SystemError("a defect, not a stop"))))
    with pytest.raises(SystemError, match="a defect"):
        cli.main(["boom"])
