"""The steady flows shipped for quick fits (data/fit_quick_start.nc for the front,
data/fit_quick_tail_start.nc for the tail, and both on packings 1-3 for the packing term):
made by the repository's command from today's settings, on the column the quick fit builds,
steady, and in their profile's speed range."""


import numpy as np
import pytest

from inversion.quick_start import (
    QUICK_PACKINGS,
    QUICK_STARTS,
    quick_initial,
    quick_start_path,
    quick_start_spec,
)
from snowjax.io import read_dataset, spec_from_json

TARGETS = sorted(QUICK_STARTS)
SHIPPED = [(t, n) for t in TARGETS for n in (0, *QUICK_PACKINGS)]


@pytest.fixture(scope="module", params=SHIPPED, ids=[f"{t}-seed{n}" for t, n in SHIPPED])
def shipped(request):
    target, seed = request.param
    path = quick_start_path(target, seed)
    assert path.is_file(), (f"make it with `python -m inversion.quick_start --target {target} "
                            f"--seed {seed}`")
    return target, seed, read_dataset(path)


def test_the_shipped_state_is_what_the_command_makes_today(shipped):
    # the same spec as `python -m inversion.quick_start` would run now (else: remake the file);
    # compared as RunSpecs, so options added since the file was made count at their defaults
    target, seed, ds = shipped
    assert spec_from_json(ds.attrs["snowjax_spec"]) == quick_start_spec(target, seed)
    assert ds.attrs["status"] == "complete"  # passed the steady-state test


def test_the_shipped_state_is_the_quick_fits_column(shipped):
    """Same disks as the packing that ``snowjax fit --quick`` builds (config and the seed)."""
    from snowjax.cli import fit_settings
    from snowjax.setup import build_column

    target, seed, _ = shipped
    base, _ = fit_settings(quick=True, target=target)
    column = build_column(base.config, seed)
    ws = quick_initial(target, seed)
    np.testing.assert_allclose(np.sort(ws.radius), np.sort(np.asarray(column.system.radius)),
                               rtol=1e-6)
    assert ws.position.shape == (column.system.radius.shape[0], 2)
    # the packing term's engines rebuild the column from the state's own disks: the same
    # system as packing the seed again
    from snowjax.setup import column_from_state

    rebuilt = column_from_state(base.config, ws, seed)
    assert rebuilt.n_mobile == column.n_mobile
    for a, b in zip(rebuilt.system, column.system, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="not the ground row of this column"):
        column_from_state(base.config.replace(ground_radius=0.048), ws, seed)
    # a state of another packing is not this seed's: its radii are not the seed's draws
    with pytest.raises(ValueError, match=f"not packing seed {seed + 7} of this column"):
        column_from_state(base.config, ws, seed + 7)


def test_the_shipped_flow_is_in_its_profiles_speed_range(shipped):
    """The front profile spans 9-33 m/s over its dense layer, the tail is a 2 m/s plug: each
    steady flow reaches its profile's range, over the full depth."""
    from inversion.profiles import load_default

    target, seed, ds = shipped
    prof = load_default(target)
    v = ds["velocity"].values
    v = v[np.isfinite(v)]
    if target == "front":
        assert v.max() > 0.8 * prof.velocity.max()
        assert v.min() < 1.5 * prof.velocity.min()
    else:
        # a plug: every height moves within 1 m/s of the profile's 2 m/s (the spread is 0.7)
        dense = ds["height"].values <= prof.dense_height_m
        vd = ds["velocity"].values[dense]
        vd = vd[np.isfinite(vd)]
        assert vd.max() - vd.min() < 0.5  # shear-less
        # the other packings' plugs are the packing term's measure, and run faster (3 m/s)
        assert np.all(np.abs(vd - prof.velocity.mean()) < (1.0 if seed == 0 else 1.5)), vd
    assert float(ds.attrs["flow_height_m"]) > 2.0  # the full depth, not the 0.8 m column


def test_the_tail_start_is_scenario_7():
    from snowjax.scenarios import get_scenario

    sc, spec = get_scenario(7), quick_start_spec("tail")
    assert (spec.eta_a, spec.eta_f, spec.ground_friction) == (sc.eta_a, sc.eta_f,
                                                               sc.ground_friction)
    assert spec.start == sc.start


def test_bad_targets_and_seeds_are_refused(tmp_path):
    from inversion.quick_start import make_quick_start
    from snowjax.cli import fit_settings

    for call in (lambda: quick_start_spec("middle"), lambda: quick_initial("middle"),
                 lambda: fit_settings(quick=True, target="middle")):
        with pytest.raises(ValueError, match="target must be one of \\['front', 'tail'\\]"):
            call()
    with pytest.raises(ValueError, match="holds packing 0's shipped state"):
        make_quick_start(QUICK_STARTS["tail"], target="tail", seed=1)
    with pytest.raises(ValueError, match="holds packing 2's shipped state"):
        make_quick_start(quick_start_path("front", 2), target="front", seed=1)
    with pytest.raises(ValueError, match="give an output file"):
        make_quick_start(target="tail", seed=7)
    with pytest.raises(ValueError, match="shipped quick starts are packings 0 and 1, 2, 3"):
        quick_initial("tail", 7)
