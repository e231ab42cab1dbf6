"""Where a result came from: git commit, resolved configuration, versions and machine load.

Every benchmark result file carries :func:`provenance` so that it can be read on its own, without
a story of which code produced it.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parent.parent


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(_REPO), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_state() -> dict[str, Any]:
    """``{"git_commit": 40-hex or None, "git_dirty": bool or None}`` of the splatkit checkout.

    ``git_dirty`` is true when tracked files under ``splatkit/`` differ from the commit: only the
    library's own code decides what a result measured.
    """
    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return {"git_commit": None, "git_dirty": None}
    status = _git("status", "--porcelain", "--untracked-files=no", "--", "splatkit")
    return {"git_commit": commit, "git_dirty": bool(status)}


def versions() -> dict[str, str]:
    """Versions of Python and of the libraries whose numerics a result depends on."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for name in ("splatkit-cd", "torch", "numpy", "numba", "pycolmap", "kornia", "scikit-image"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            continue
    return out


def machine() -> dict[str, Any]:
    """CPU count, platform and the 1-minute load average when the result was recorded."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {"platform": platform.platform(), "cpus": os.cpu_count(), "load_1min": load,
            "argv": " ".join(Path(sys.argv[0]).name.split() + sys.argv[1:])}


def config_dict(config: Any) -> Any:
    """A dataclass configuration as a plain dict (anything else unchanged)."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    return config


def provenance(config: Any = None, git: dict[str, Any] | None = None) -> dict[str, Any]:
    """The provenance block of a result file.

    Parameters
    ----------
    config : dataclass or dict, optional
        The resolved configuration the result was measured at (e.g. a ``DetectConfig``).
    git : dict, optional
        The :func:`git_state` of the code that ran, where it was taken before the work (a long
        benchmark); read now by default.

    Returns
    -------
    dict
        ``git_commit``, ``git_dirty``, ``versions``, ``machine`` and ``config``.
    """
    state = git_state() if git is None else git
    return {**state, "versions": versions(), "machine": machine(), "config": config_dict(config)}


__all__ = ["provenance", "git_state", "versions", "machine", "config_dict"]
