"""The inversion notebooks execute headless (quick mode, SNOWJAX_NOTEBOOK_QUICK=1) and show
figures."""

import json
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from snowjax.io import read_dataset
from snowjax.sweep import DONE

NOTEBOOKS = Path(__file__).parent.parent / "notebooks"


@pytest.mark.parametrize("name", ["fit_front.ipynb", "fit_tail.ipynb", "sweep.ipynb"])
def test_notebook_executes_and_shows_a_figure(name, tmp_path, monkeypatch):
    monkeypatch.setenv("SNOWJAX_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs)
    produced = {p.suffix for p in tmp_path.iterdir()}
    assert ".nc" in produced and ".png" in produced
    # the kernel saw the quick settings (the notebooks' TEST branch) and finished its run
    (nc,) = tmp_path.glob("*.nc")
    ds = read_dataset(nc)
    if name == "sweep.ipynb":
        assert json.loads(ds.attrs["snowjax_spec"])["t_max"] == 0.2
        assert set(np.asarray(ds["status"]).ravel().astype(str)) <= set(DONE)
    else:
        assert json.loads(ds.attrs["snowjax_fit"])["max_iter"] == 2
        # from the profile's own shipped steady flow (the front's sheared flow, the tail's plug)
        shipped = "fit_quick_tail_start.nc" if name == "fit_tail.ipynb" else "fit_quick_start.nc"
        assert ds.attrs["initial_state"] == f"data/{shipped}"
        assert ds.attrs["status"] == "complete" and np.isfinite(float(ds["fit_loss"]))
