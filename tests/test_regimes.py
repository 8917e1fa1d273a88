"""The regime criterion on constructed profiles, and the sweep figure."""

import numpy as np

from snowjax.regimes import plot_sweep, regime_map
from snowjax.run import RunSpec
from snowjax.sweep import SweepSpec, empty_dataset


def test_regime_map_classifies_constructed_profiles_and_plots(tmp_path):
    sw = SweepSpec((0.1, 1.0, 10.0), (0.1, 10.0), (0.5,), base=RunSpec())
    ds = empty_dataset(sw, 4700.0)
    y = ds["height"].values
    h = 2.0
    body = (y > 0) & (y <= h)

    def put(ix, u, status="complete"):
        v = np.where(body, u, np.nan)
        ds["velocity"].values[ix] = v
        ds["flow_height"].values[ix] = h
        ds["status"].values[ix] = status

    put((0, 0, 0), 1.0 + 10.0 * y / h)  # linear shear: sheared
    put((0, 1, 0), np.full_like(y, 2.0) + 0.05 * y)  # uniform: plug
    put((1, 0, 0), np.where(y < 0.6, 8.0 * y / 0.6, 8.0))  # sheared base under a block
    put((1, 1, 0), np.full_like(y, 1e-3))  # stopped
    put((2, 0, 0), 1.0 + y, status="failed: NaN")
    reg = regime_map(ds)
    assert reg.dims == ("eta_a", "eta_f", "mu_g")
    r = reg.values[..., 0]
    assert r[0, 0] == "sheared" and r[0, 1] == "plug" and r[1, 0] == "two-layer"
    assert r[1, 1] == "stopped" and r[2, 0] == "failed" and r[2, 1] == "pending"
    path = plot_sweep(ds, tmp_path / "grid.png")
    assert path.stat().st_size > 10_000
