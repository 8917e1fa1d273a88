"""Results as xarray Datasets with CF-style attributes, written to netCDF atomically.

Every file carries the full run specification (``snowjax_spec``, JSON) and the derived physical
parameters, the package version and a ``history`` line, so a file alone is enough to rerun it:
``snowjax run --from FILE.nc``. Files are written to ``FILE.part`` and renamed, so no
half-written file is ever left under the final name.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import sys
from pathlib import Path

import numpy as np
import xarray as xr

from . import __version__
from .params import Config, Params
from .setup import Start

__all__ = ["result_to_dataset", "write_dataset", "read_dataset", "spec_from_dataset",
           "spec_to_json", "spec_from_json", "add_final_state", "warm_start_from_dataset",
           "read_result", "FileError"]

# name -> (units, long_name)
PROFILE_VARS = {
    "velocity": ("m s-1", "mean downslope velocity u_x over x and time"),
    "velocity_std": ("m s-1", "standard deviation of u_x over x and time"),
    "velocity_y": ("m s-1", "mean slope-normal velocity u_y"),
    "density": ("kg m-2", "coarse-grained mass density (per m of depth), mass-conserving "
                          "cell average"),
    "volume_fraction": ("1", "coarse-grained solid area fraction, mass-conserving cell average"),
    "pressure": ("Pa", "pressure P = trace(sigma)/2, compression positive"),
    "pressure_std": ("Pa", "standard deviation of the pressure over x and time"),
    "stress_xx": ("Pa", "total stress sigma_xx (contact + kinetic)"),
    "stress_xy": ("Pa", "total stress sigma_xy (contact + kinetic)"),
    "stress_yy": ("Pa", "total stress sigma_yy (contact + kinetic)"),
    "contact_pressure": ("Pa", "contact part of the pressure"),
    "kinetic_pressure": ("Pa", "kinetic part of the pressure"),
    "bond_fraction": ("1", "fraction of interactions (contacts and bonds) that are bonded"),
    "bond_density": ("m-2", "number of bonds per unit area"),
}
SERIES_VARS = {
    "kinetic_energy": ("J m-1", "kinetic energy of the flowing disks per m of depth"),
    "mean_velocity": ("m s-1", "mass-weighted mean downslope velocity"),
    "max_velocity": ("m s-1", "largest downslope disk velocity"),
    "bond_count": ("1", "number of bonds (sum of bond states)"),
    "contact_count": ("1", "number of touching pairs"),
}


def _jsonable(obj):
    if dataclasses.is_dataclass(obj):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(obj).items()}
    if hasattr(obj, "_asdict"):
        return {k: _jsonable(v) for k, v in obj._asdict().items()}
    if isinstance(obj, (np.generic,)):
        return obj.item()
    if hasattr(obj, "shape") and getattr(obj, "shape", None) == ():
        return float(obj)
    return obj


def _command_line() -> str:
    return " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))


def spec_to_json(spec) -> str:
    d = {k: getattr(spec, k) for k in spec.__dataclass_fields__}
    d["start"] = spec.start._asdict()
    d["config"] = dataclasses.asdict(spec.config)
    d["params"] = {k: float(v) for k, v in spec.params._asdict().items()}
    return json.dumps(_jsonable(d), sort_keys=True)


def same_spec(stored: str | None, spec) -> bool:
    """Whether ``stored`` (a file's ``snowjax_spec`` JSON) is ``spec``, compared as RunSpecs: a
    file written before an option existed lacks that field, which then takes its default.
    ``Config.step_kernel`` is not compared: it chooses how a step is computed, not what is
    simulated, so a result of either kernel is the same run."""
    if stored is None:
        return False
    if stored == spec_to_json(spec):
        return True
    try:
        old = spec_from_json(stored)
    except (ValueError, KeyError, TypeError):
        return False
    old = dataclasses.replace(old, config=old.config.replace(
        step_kernel=spec.config.step_kernel))
    return old == spec


def spec_from_json(text: str):
    from .spec import RunSpec

    d = json.loads(text)
    d["start"] = Start(**d["start"])
    d["config"] = Config(**d["config"])
    d["params"] = Params(**d["params"])
    return RunSpec(**d)


TIME_UNITS = "seconds since 2000-01-01 00:00:00"


def time_attrs() -> dict:
    """CF attributes of the simulated clock: seconds since an arbitrary epoch (CF time
    coordinates need one); :func:`read_dataset` keeps the values in seconds."""
    return {"units": TIME_UNITS, "calendar": "proleptic_gregorian", "standard_name": "time",
            "axis": "T", "long_name": "simulated time (s from the flow's start; the date is "
                                      "only the epoch CF asks for)"}


def height_attrs() -> dict:
    """CF attributes of the ``height`` coordinate (slope-normal, above the ground-disk centres)."""
    return {"units": "m", "standard_name": "height", "axis": "Z", "positive": "up",
            "long_name": "height above the ground-disk centres (y = 0), slope normal"}


def result_to_dataset(result) -> xr.Dataset:
    """The Dataset of a :class:`snowjax.rollout.RunResult`: profiles on ``height``, series on
    ``time``, the spec and derived parameters as attributes."""
    spec = result.spec
    prof = result.profiles
    data_vars = {}
    coords = {"time": ("time", np.asarray(result.times, float), time_attrs())}
    if prof is not None:
        coords["height"] = ("height", np.asarray(prof.height, float), height_attrs())
        for name, (units, long_name) in PROFILE_VARS.items():
            if hasattr(prof, name):
                data_vars[name] = ("height", np.asarray(getattr(prof, name), float),
                                   {"units": units, "long_name": long_name})
    series = {"kinetic_energy": result.kinetic_energy, "mean_velocity": result.mean_velocity,
              "max_velocity": result.max_velocity, "bond_count": result.bonds,
              "contact_count": result.contacts}
    for name, values in series.items():
        units, long_name = SERIES_VARS[name]
        data_vars[name] = ("time", np.asarray(values, float),
                           {"units": units, "long_name": long_name})
    p = result.params
    attrs = {
        "title": f"snowjax run: {spec.name}",
        "Conventions": "CF-1.10",
        "institution": "snowjax",
        "source": f"snowjax {__version__} (2D DEM, PFC linear + parallel-bond model)",
        "references": "Ligneau, Sovilla & Gaume, numerical investigation of the effect of "
                      "cohesion and ground friction on snow avalanche flow regimes",
        "history": f"{_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}: "
                   f"{_command_line()}"
                   f" (snowjax {__version__})",
        "snowjax_version": __version__,
        "snowjax_spec": spec_to_json(spec),
        "status": result.status,
        "eta_a": float(spec.eta_a),
        "eta_f": float(spec.eta_f),
        "mu_g": float(spec.ground_friction),
        "sigma_ref_Pa": float(result.sigma_ref),
        "sigma_ref_definition": ("lithostatic depth average M g cos(theta) / (2 L) of the set-up"
                                 if spec.sigma_ref is None else "given (RunSpec.sigma_ref)"),
        "bond_force_F_a_N": float(p.bond_force),
        "bond_strength_sigma_b_Pa": float(p.bond_strength),
        "rule": spec.rule,
        "seed": int(spec.seed),
        "steady_time_s": float(result.steady_time),
        "steady_relative_drift": float(result.steady_drift),
        "wall_time_s": float(result.wall_time),
        "steps": int(result.steps),
        "n_flowing_disks": int(result.n_mobile),
        "packing_volume_fraction": float(result.packing_volume_fraction),
        "frames": int(result.frames),
        "neighbor_reallocations": int(result.reallocations),
    }
    if prof is not None and hasattr(prof, "flow_height"):
        attrs["flow_height_m"] = float(prof.flow_height)
    for k, v in p._asdict().items():
        attrs[f"param_{k}"] = float(v)
    for k, v in dataclasses.asdict(spec.config).items():
        attrs[f"config_{k}"] = "None" if v is None else v
    for k, v in spec.start._asdict().items():
        attrs[f"start_{k}"] = int(v) if isinstance(v, bool) else float(v)
    return xr.Dataset(data_vars, coords=coords, attrs=attrs)


def write_dataset(ds: xr.Dataset, path) -> Path:
    """Write atomically: ``path.part`` first, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    # CF: coordinate variables carry no _FillValue
    encoding = {name: {"_FillValue": None} for name in ds.coords
                if ds[name].dtype.kind in "fiu"}
    try:
        ds.to_netcdf(tmp, engine="netcdf4", encoding=encoding)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def read_dataset(path) -> xr.Dataset:
    """The Dataset at ``path``, loaded; times stay in seconds (``decode_times=False``)."""
    with xr.open_dataset(path, engine="netcdf4", decode_times=False) as ds:
        return ds.load()


class FileError(ValueError):
    """A result file that is missing, not netCDF, or not written by snowjax."""


def read_result(path, attrs: tuple = ("snowjax_spec", "snowjax_sweep", "snowjax_fit")):
    """The Dataset at ``path``, or FileError with a one-line reason.

    Args:
      path: a netCDF file; attrs: it must carry one of these global attributes.
    """
    path = Path(path)
    if not path.exists():
        raise FileError(f"{path}: no such file")
    if path.is_dir():
        raise FileError(f"{path}: is a directory, not a result file")
    try:
        ds = read_dataset(path)
    except Exception as e:  # noqa: BLE001 - netCDF4/HDF5/xarray raise many kinds
        raise FileError(f"{path}: not a readable netCDF file ({type(e).__name__})") from None
    if attrs and not any(a in ds.attrs for a in attrs):
        raise FileError(f"{path}: not a snowjax result file (none of the attributes "
                        f"{', '.join(attrs)})")
    return ds


def spec_from_dataset(ds: xr.Dataset):
    return spec_from_json(ds.attrs["snowjax_spec"])


def add_final_state(ds: xr.Dataset, ws, mobile) -> xr.Dataset:
    """Store a :class:`snowjax.run.WarmStart` (and the mobile mask) as ``final_*`` variables, so
    that the file can start later runs and fits (:func:`warm_start_from_dataset`)."""
    h = ws.history
    ds["final_position"] = (("particle", "xy"), np.asarray(ws.position, float),
                            {"units": "m", "long_name": "final disk centres (x, y)"})
    ds["final_velocity"] = (("particle", "xy"), np.asarray(ws.velocity, float),
                            {"units": "m s-1", "long_name": "final disk velocities"})
    ds["final_angular_velocity"] = ("particle", np.asarray(ws.angular_velocity, float),
                                    {"units": "rad s-1", "long_name": "final spin"})
    ds["final_radius"] = ("particle", np.asarray(ws.radius, float),
                          {"units": "m", "long_name": "disk radius"})
    ds["final_mobile"] = ("particle", np.asarray(mobile).astype(np.int8),
                          {"units": "1", "long_name": "1 for flowing disks, 0 for ground"})
    ds["final_pairs"] = (("side", "pair_slot"), np.asarray(ws.pairs).astype(np.int32),
                         {"units": "1", "long_name": "neighbour-list pair slots (i < j; N empty)"})
    for name, units in (("shear", "N"), ("bond", "1"), ("bond_normal", "N"),
                        ("bond_shear", "N"), ("bond_moment", "N m")):
        ds[f"final_{name}"] = ("pair_slot", np.asarray(getattr(h, name), float),
                               {"units": units, "long_name": f"per-slot contact history {name}"})
    ds.attrs["final_time_s"] = float(ws.time)
    return ds


FINAL_STATE_VARS = ("final_position", "final_velocity", "final_angular_velocity", "final_radius",
                    "final_pairs", "final_shear", "final_bond", "final_bond_normal",
                    "final_bond_shear", "final_bond_moment")


def warm_start_from_dataset(ds: xr.Dataset, source: str = "the Dataset"):
    """The final particle state stored in a result (the ``final_*`` variables that
    ``snowjax reproduce`` writes) as a :class:`snowjax.run.WarmStart`."""
    from .engine import WarmStart
    from .state import ContactHistory

    missing = [v for v in FINAL_STATE_VARS if v not in ds] + (
        [] if "final_time_s" in ds.attrs else ["attribute final_time_s"])
    if missing:
        raise ValueError(f"{source} holds no final particle state (missing {', '.join(missing)});"
                         " the result files of `snowjax reproduce` hold one")
    hist = ContactHistory(*(ds[f"final_{n}"].values for n in ContactHistory._fields))
    return WarmStart(
        position=ds["final_position"].values, velocity=ds["final_velocity"].values,
        angular_velocity=ds["final_angular_velocity"].values, radius=ds["final_radius"].values,
        pairs=ds["final_pairs"].values, history=hist, time=float(ds.attrs["final_time_s"]))
