"""Each notebook in notebooks/ runs top to bottom in a real Jupyter kernel of this environment."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
KERNEL = "torchmembrane-test"


@pytest.fixture(scope="module")
def kernel_path(tmp_path_factory, request):
    """A kernelspec whose argv is this interpreter, installed under a temporary prefix (no user files touched)."""
    prefix = tmp_path_factory.mktemp("kernel")
    subprocess.run([sys.executable, "-m", "ipykernel", "install", "--prefix", str(prefix), "--name", KERNEL,
                    "--display-name", "torchmembrane (test)"], check=True, capture_output=True, timeout=120)
    return prefix / "share" / "jupyter"


@pytest.mark.parametrize("name", ["quickstart", "energy_tour", "run_analysis", "sweep_analysis", "inverse_minimal"])
def test_notebook_runs_top_to_bottom(name, kernel_path, tmp_path, monkeypatch):
    monkeypatch.setenv("JUPYTER_PATH", str(kernel_path))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name=KERNEL, resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    code = [cell for cell in nb.cells if cell.cell_type == "code"]
    assert code and all(cell.execution_count for cell in code)
    errors = [o for cell in code for o in cell.outputs if o.output_type == "error"]
    assert not errors
    images = [o for cell in code for o in cell.outputs if "image/png" in o.get("data", {})]
    if name in ("quickstart", "run_analysis", "sweep_analysis", "inverse_minimal"):
        assert images, "the notebook shows no figure"
