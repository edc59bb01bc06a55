"""Every notebook runs top to bottom on the short settings (NCPTC_SHORT=1)."""
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NB_DIR = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))


def test_notebooks_exist():
    assert len(NOTEBOOKS) >= 6


SLOW = {"01_reproduce_paper", "03_gain_tuning"}  # a minute or more each on a 2-core CPU


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.stem in SLOW else p for p in NOTEBOOKS],
                         ids=lambda p: p.stem)
def test_notebook_executes(path, monkeypatch):
    monkeypatch.setenv("NCPTC_SHORT", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # one device, as a user's kernel has; LLVM at -O0 as the rest of the suite (tests/conftest.py)
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=0")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(NB_DIR)}}).execute()
