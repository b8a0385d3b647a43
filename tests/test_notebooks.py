"""Execute every notebook in notebooks/ (sizes shrunk by environment variables, same code)."""

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

pytestmark = pytest.mark.slow  # paper-scale solves or subprocesses: not in `make test-fast`

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
SMALL = {"PENDAX_NOTEBOOK_T1": "3.0", "PENDAX_NOTEBOOK_SAMPLES": "16", "MPLBACKEND": "Agg"}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    for k, v in SMALL.items():
        monkeypatch.setenv(k, os.environ.get(k, v))
    nb = nbformat.read(path, as_version=4)
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    ).execute()


def test_there_are_notebooks():
    assert NOTEBOOKS
