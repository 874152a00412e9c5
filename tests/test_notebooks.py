"""The notebooks execute (jupytext-paired .py files run through a Jupyter kernel)."""

from pathlib import Path

# in the test extra: a missing install must fail the run, not skip these tests
import jupytext
import nbclient
import pytest

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.py"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, monkeypatch, tmp_path):
    monkeypatch.setenv("PIEZO_OPT_QUICK", "1")
    monkeypatch.chdir(tmp_path)
    nb = jupytext.read(path)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3").execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any(
        o.output_type in ("display_data", "execute_result") and "image/png" in o.data
        for o in outputs
    ), "figures are shown inline"


def test_there_is_a_notebook():
    assert NOTEBOOKS
