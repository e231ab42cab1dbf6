"""Another git revision of splatkit, checked out beside this one, to measure the same work with it.

A speed-up is claimed as a ratio measured in one run on one machine, never as two times taken on
different days. :func:`checkout` puts revision ``REV`` of this repository in a temporary git
worktree; :func:`run_cli` runs ``splatkit`` from it (a fresh interpreter whose ``splatkit`` is the
worktree's), and :func:`config_toml` writes a :class:`~splatkit.change.DetectConfig` as a
configuration file that revision accepts: the fields it knows (asked with ``detect --print-config``),
the others left out and listed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from splatkit.errors import ConfigError

#: The repository this splatkit was imported from.
REPO = Path(__file__).resolve().parents[2]


def _git(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(cwd), *args], capture_output=True, text=True, timeout=120)


@contextmanager
def checkout(rev: str) -> Iterator[tuple[Path, str]]:
    """Revision ``rev`` of this repository in a temporary worktree; removed when the block ends.

    Yields
    ------
    (path, commit)
        The worktree folder and the full commit hash ``rev`` names.

    Raises
    ------
    ConfigError
        splatkit does not run from a git checkout, or ``rev`` names no commit.
    """
    if not (REPO / ".git").exists():
        raise ConfigError(f"--baseline needs splatkit run from a git checkout; {REPO} is not one")
    found = _git("rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    if found.returncode != 0:
        raise ConfigError(f"--baseline {rev!r}: no such commit in {REPO} (give a commit, tag or branch)")
    commit = found.stdout.strip()
    parent = Path(tempfile.mkdtemp(prefix="splatkit-baseline-"))
    tree = parent / commit[:12]
    added = _git("worktree", "add", "--detach", str(tree), commit)
    if added.returncode != 0:
        raise ConfigError(f"--baseline {rev!r}: git worktree add failed: {added.stderr.strip()}")
    try:
        yield tree, commit
    finally:
        _git("worktree", "remove", "--force", str(tree))
        _git("worktree", "prune")
        shutil.rmtree(parent, ignore_errors=True)


def run_cli(tree: Path, argv: Sequence[str], *, check: bool = True) -> subprocess.CompletedProcess:
    """``splatkit ARGV`` with the code of worktree ``tree`` (paths in ``argv`` should be absolute)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run([sys.executable, "-m", "splatkit.cli", *argv], cwd=tree, env=env,
                          capture_output=True, text=True)
    if check and done.returncode != 0:
        raise RuntimeError(f"splatkit {' '.join(argv)} at {tree.name} failed (exit {done.returncode}):\n"
                           f"{done.stderr[-3000:]}")
    return done


def config_toml(config: Any, tree: Path) -> tuple[str, list[str]]:
    """``config`` as TOML for the revision in ``tree``, and the fields that revision does not know.

    A field the revision lacks is left out: its run has no such setting (it behaves as that
    revision always did). Nested tables (``[registration]``) are kept whole where the revision has them.
    """
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]

    from splatkit.change.config import toml_value

    known = tomllib.loads(run_cli(tree, ["detect", "--print-config"]).stdout)
    ours = tomllib.loads(config.to_toml())
    missing = sorted(set(ours) - set(known))
    kept = {k: v for k, v in ours.items() if k in known}
    lines = [f"{k} = {toml_value(v)}" for k, v in kept.items() if not isinstance(v, dict)]
    for name, table in ((k, v) for k, v in kept.items() if isinstance(v, dict)):
        missing += [f"{name}.{k}" for k in table if k not in known[name]]
        lines += [f"\n[{name}]"] + [f"{k} = {toml_value(v)}" for k, v in table.items() if k in known[name]]
    return "\n".join(lines) + "\n", missing


__all__ = ["checkout", "run_cli", "config_toml", "REPO"]
