"""The notebook gallery runs: every notebook in notebooks/ executes top to bottom at a tiny size
(MJX_FABLE_NOTEBOOK_SMALL=1), and is committed with its outputs stripped."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_the_gallery_is_there():
    assert {p.stem for p in NOTEBOOKS} >= {"quickstart", "strategies", "ablation"}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_and_is_stripped(path, tmp_path, monkeypatch):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name}: commit it with outputs stripped"
    monkeypatch.setenv("MJX_FABLE_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("MJX_FABLE_NOTEBOOK_OUT", str(tmp_path))
    NotebookClient(nb, timeout=1200, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    assert any(o.output_type in ("display_data", "execute_result") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
