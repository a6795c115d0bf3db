"""The exploration notebook runs top to bottom on a fit (nbclient, the test's own Python)."""

from pathlib import Path

import nbformat
from nbclient import NotebookClient

from tests.conftest import cache_reader_environment

NOTEBOOK = Path(__file__).parents[2] / "notebooks" / "explore.ipynb"


def test_explore_notebook_executes_on_a_fit(truth_fit_dir, monkeypatch):
    # The kernel renders frame 0 of the truth fit as tests/sunstage/test_lightstage.py
    # does: it reads those compilations from the suite's cache.
    for name, value in cache_reader_environment().items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("SUNSTAGE_FIT", str(truth_fit_dir))
    monkeypatch.setenv("SUNSTAGE_SIZE", "64")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend draws PNGs
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(
        notebook,
        timeout=600,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOK.parent)}},
    )
    client.execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 3, "maps, relight and OLAT figures"
