"""The example notebook (examples/tour.ipynb) runs, cell by cell, in a fresh kernel.

Its numbers are the API's own (tests/test_api.py checks those); here every cell must run
without an error and show what it promises.
"""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")


# In the extended suite (CI runs it): a fresh kernel loads numba and compiles the sweep's
# loop on its own, up to ~20 s of a cold default run; its cells' API is tested in
# tests/test_api.py and tests/test_export.py.
@pytest.mark.extended
def test_the_example_notebook_runs():
    notebook = nbformat.read(ROOT / "examples" / "tour.ipynb", as_version=4)
    # A fresh kernel, from the repository's root (the scenarios' relative paths).
    nbclient.NotebookClient(notebook, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(ROOT)}}).execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "\n".join(o.get("text", "") or o.get("data", {}).get("text/plain", "")
                     for o in outputs)
    assert "Run('hosm_fused'" in text and "attenuation" in text
    assert "largest relative difference from the reference loop: 0.0e+00" in text
    assert any("image/png" in o.get("data", {}) for o in outputs)  # the figure
