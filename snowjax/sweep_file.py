"""The sweep's result file: one Dataset over (eta_a, eta_f, mu_g, height), rewritten as members
finish so that an interrupted sweep resumes without redoing them.

Variables: the profiles of :mod:`snowjax.io` on all four dimensions; per member ``status``
("pending", "complete", "not-steady", "interrupted", "failed: ...", "not-requested"),
``error_code``, ``steady_time``, ``flow_height``, ``final_kinetic_energy``,
``final_mean_velocity``, ``final_bond_count``, ``steps`` and ``warm_from``.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import numpy as np
import xarray as xr

from . import __version__

__all__ = ["empty_dataset", "fill_member", "sweep_to_dataset", "read_existing", "height_grid",
           "SCALARS"]

SCALARS = {
    "error_code": ("1", "State.error bits of the member (0: no error)", np.int32, -1),
    "steps": ("1", "time steps run", np.int32, -1),
    "steady_time": ("s", "time the kinetic energy was declared steady", float, np.nan),
    "flow_height": ("m", "flow height from the coarse-grained profiles", float, np.nan),
    "final_kinetic_energy": ("J m-1", "kinetic energy after the last chunk", float, np.nan),
    "final_mean_velocity": ("m s-1", "mean downslope velocity after the last chunk", float,
                            np.nan),
    "final_bond_count": ("1", "sum of bond states after the last chunk", float, np.nan),
}
DIMS = ("eta_a", "eta_f", "mu_g")


def height_grid(spec) -> np.ndarray:
    """Common height grid k 2 r_bar of a sweep, up to twice the packing height [m]."""
    from .coarse_grain import default_grid

    return default_grid(2.0 * spec.config.height + spec.config.r_max, spec.config.r_mean)[0]


def empty_dataset(sw, sigma_ref: float) -> xr.Dataset:
    """The Dataset of sweep ``sw`` with every requested member "pending"."""
    from .io import PROFILE_VARS, height_attrs, spec_to_json

    shape = sw.shape
    y = height_grid(sw.base)
    coords = {
        "eta_a": ("eta_a", np.array(sw.eta_a), {"units": "1", "long_name": "aggregation number"}),
        "eta_f": ("eta_f", np.array(sw.eta_f), {"units": "1",
                                                "long_name": "fragmentation number"}),
        "mu_g": ("mu_g", np.array(sw.mu_g), {"units": "1", "long_name": "ground friction"}),
        "height": ("height", y, height_attrs()),
    }
    data = {name: (DIMS + ("height",), np.full(shape + (y.size,), np.nan),
                   {"units": u, "long_name": ln}) for name, (u, ln) in PROFILE_VARS.items()}
    for name, (u, ln, dt, fill) in SCALARS.items():
        data[name] = (DIMS, np.full(shape, fill, dtype=dt), {"units": u, "long_name": ln})
    status = np.full(shape, "pending" if sw.points is None else "not-requested", dtype=object)
    for ix in sw.members():
        status[ix] = "pending"
    data["status"] = (DIMS, status,
                      {"long_name": "member status: pending | complete | not-steady | "
                                    "interrupted | failed: ... | not-requested"})
    data["warm_from"] = (DIMS, np.full(shape, "", dtype=object),
                         {"long_name": "member whose final state this member started from "
                                       "(eta_a, eta_f, mu_g); empty: the common start"})
    b = sw.base
    attrs = {
        "title": "snowjax sweep", "Conventions": "CF-1.10", "snowjax_version": __version__,
        "history": f"{_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}: "
                   f"snowjax sweep (snowjax {__version__})",
        "snowjax_sweep": sw.key(), "snowjax_spec": spec_to_json(b), "rule": b.rule,
        "width": float(b.width), "sigma_ref_Pa": float(sigma_ref), "seed": int(b.seed),
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)


def fill_member(ds: xr.Dataset, ix, res, warm_from: str = "") -> None:
    """Write member ``ix``'s :class:`snowjax.rollout.RunResult` into ``ds`` (in place)."""
    from .io import PROFILE_VARS

    ds["status"].values[ix] = res.status
    ds["error_code"].values[ix] = res.error_code
    ds["steps"].values[ix] = res.steps
    ds["steady_time"].values[ix] = res.steady_time
    ds["final_kinetic_energy"].values[ix] = res.kinetic_energy[-1]
    ds["final_mean_velocity"].values[ix] = res.mean_velocity[-1]
    ds["final_bond_count"].values[ix] = res.bonds[-1]
    ds["warm_from"].values[ix] = warm_from
    prof = res.profiles
    if prof is not None:
        ny = min(ds.sizes["height"], len(prof.height))
        for name in PROFILE_VARS:
            if hasattr(prof, name):
                ds[name].values[ix + (slice(0, ny),)] = np.asarray(getattr(prof, name))[:ny]
        ds["flow_height"].values[ix] = prof.flow_height


def sweep_to_dataset(ds: xr.Dataset) -> xr.Dataset:
    """The Dataset with ``status`` and ``warm_from`` as fixed-width strings (netCDF-safe)."""
    out = ds.copy()
    for name in ("status", "warm_from"):
        if name in out:
            out[name] = out[name].astype(str)
    return out


def read_existing(path: Path, sw) -> xr.Dataset:
    """The file of an earlier run of the same sweep, to resume; ValueError for another."""
    from .io import read_result

    ds = read_result(path, attrs=("snowjax_sweep",))
    if not sw.same_as(ds.attrs.get("snowjax_sweep")):
        raise ValueError(f"{path} holds a different sweep (grids or shared spec differ); "
                         "use another --out or delete it")
    for name in ("status", "warm_from"):
        if name in ds:
            ds[name] = ds[name].astype(object)
    if "warm_from" not in ds:
        ds["warm_from"] = (DIMS, np.full(sw.shape, "", dtype=object),
                           {"long_name": "member whose final state this member started from"})
    return ds
