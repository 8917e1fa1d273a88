"""The steady flow shipped for quick fits (data/fit_quick_start.nc): made by the repository's
command from today's settings, on the column the quick fit builds, steady, and in the field
profiles' speed range."""


import numpy as np
import pytest

from inversion.quick_start import QUICK_START, quick_initial, quick_start_spec
from snowjax.io import read_dataset, spec_from_json


@pytest.fixture(scope="module")
def shipped():
    assert QUICK_START.is_file(), "make it with `python -m inversion.quick_start`"
    return read_dataset(QUICK_START)


def test_the_shipped_state_is_what_the_command_makes_today(shipped):
    # the same spec as `python -m inversion.quick_start` would run now (else: remake the file);
    # compared as RunSpecs, so options added since the file was made count at their defaults
    assert spec_from_json(shipped.attrs["snowjax_spec"]) == quick_start_spec()
    assert shipped.attrs["status"] == "complete"  # passed the steady-state test


def test_the_shipped_state_is_the_quick_fits_column(shipped):
    """Same disks as the packing that ``snowjax fit --quick`` builds (config and seed 0)."""
    from snowjax.cli import fit_settings
    from snowjax.setup import build_column

    base, _ = fit_settings(quick=True)
    column = build_column(base.config, base.seed)
    ws = quick_initial()
    np.testing.assert_allclose(np.sort(ws.radius), np.sort(np.asarray(column.system.radius)),
                               rtol=1e-6)
    assert ws.position.shape == (column.system.radius.shape[0], 2)


def test_the_shipped_flow_is_in_the_front_profiles_speed_range(shipped):
    """The front profile spans 9-33 m/s over its dense layer: the steady flow reaches it."""
    from inversion.profiles import load_default

    front = load_default("front")
    v = shipped["velocity"].values
    v = v[np.isfinite(v)]
    assert v.max() > 0.8 * front.velocity.max()
    assert v.min() < 1.5 * front.velocity.min()
    assert float(shipped.attrs["flow_height_m"]) > 2.0  # the full depth, not the 0.8 m column
