"""Every notebook runs in smoke mode (SPLATKIT_SMOKE=1: tiny suite, few iterations) with nbclient.

All notebooks share one run cache (``SPLATKIT_NOTEBOOK_RUNS`` -> a session tmp folder), so the tiny
pipeline runs once and later notebooks load its stages. The kernel is ``python3`` resolved to the
interpreter running the tests (the project venv), so a fresh ``.venv`` from ``make test`` works
without a registered kernelspec.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
sys.path.insert(0, str(NOTEBOOKS))
from make_notebooks import NOTEBOOKS as SOURCES  # noqa: E402
from make_notebooks import main as make_main  # noqa: E402

NAMES = list(SOURCES)


@pytest.fixture(scope="module")
def smoke_env(tmp_path_factory):
    """Smoke-mode environment for the kernels, one shared run cache for the whole module."""
    runs = tmp_path_factory.mktemp("notebook_runs")
    env = {"SPLATKIT_SMOKE": "1", "SPLATKIT_NOTEBOOK_RUNS": str(runs), "MPLBACKEND": "agg",
           "PYDEVD_DISABLE_FILE_VALIDATION": "1"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    yield runs
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _kernel_manager():
    """A kernel manager whose ``python3`` kernel is this interpreter (the project venv)."""
    from jupyter_client.manager import KernelManager

    km = KernelManager(kernel_name="python3")
    km.kernel_cmd = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    return km


def test_notebooks_are_generated_without_outputs():
    assert make_main(["--check"]) == 0, "run: python notebooks/make_notebooks.py"
    for name in NAMES:
        nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
        assert all(not c.get("outputs") and c.get("execution_count") is None for c in nb.cells if c.cell_type == "code")


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs_in_smoke_mode(name, smoke_env):
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3", km=_kernel_manager(),
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    first = next(c for c in nb.cells if c.cell_type == "code")
    banner = "".join(o.get("text", "") for o in first.get("outputs", []))  # (Open3D may print on import first)
    assert f"splatkit notebook {name}" in banner and "SMOKE" in banner and str(smoke_env) in banner
    figure = "07_dataset_stats_area.png" if name == "07_dataset_stats" else f"{name}.png"
    assert (smoke_env / "figures" / figure).is_file()  # smoke mode writes figures to the tmp folder only


def test_executed_notebooks_do_not_record_the_repository_path():
    from make_notebooks import HERE, without_repo_root

    root = str(HERE.parent)
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("x", outputs=[
        nbformat.v4.new_output("stream", name="stdout", text=f"figure: {root}/figures/a.png\n"),
        nbformat.v4.new_output("execute_result", data={"text/plain": f"PosixPath('{root}/figures/a.png')"}),
    ])])
    outputs = without_repo_root(nb).cells[0].outputs
    assert outputs[0]["text"] == "figure: figures/a.png\n"
    assert outputs[1]["data"]["text/plain"] == "PosixPath('figures/a.png')"
