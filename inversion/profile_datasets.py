"""Velocity profiles from xarray Datasets: a profile file written by
:meth:`VelocityProfile.to_dataset`, or a ``snowjax run`` / ``sweep`` result (a twin target,
:func:`from_simulation`).

Example::

    prof = from_simulation(xr.open_dataset("truth.nc"))
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from inversion.profile_schema import (
    _BOOKKEEPING_ATTRS,
    _FLOAT_KEYS,
    _KNOWN_KEYS,
    _TEXT_KEYS,
    SCHEMA,
    ProfileError,
    VelocityProfile,
    _build,
)

__all__ = ["from_dataset", "from_simulation"]

def from_dataset(ds, *, path: str | Path = "<dataset>") -> VelocityProfile:
    """A :class:`VelocityProfile` from an ``xarray.Dataset`` laid out as :meth:`to_dataset`
    writes it (coordinate ``height``; variables ``velocity``, ``velocity_std``; metadata as
    attributes). ``path`` only labels error messages."""
    path = Path(path)
    for var in ("velocity", "velocity_std"):
        if var not in ds.variables:
            raise ProfileError(
                f"{path}: missing variable {var!r} (found {sorted(map(str, ds.variables))}); "
                "a profile Dataset needs coordinate 'height' and variables 'velocity', "
                "'velocity_std' along it"
            )
        if ds[var].dims != ("height",):
            raise ProfileError(
                f"{path}: variable {var!r} has dims {ds[var].dims}, expected ('height',)"
            )
    if "height" not in ds.coords:
        raise ProfileError(f"{path}: missing coordinate 'height' (m above ground)")
    attrs = dict(ds.attrs)
    if "schema" in attrs and str(attrs["schema"]) != SCHEMA:
        raise ProfileError(
            f"{path}: unknown schema {attrs['schema']!r}; this reader understands {SCHEMA!r}"
        )
    text_meta = {k: str(attrs[k]) for k in _TEXT_KEYS if k in attrs}
    floats: dict[str, float | None] = {}
    for key in _FLOAT_KEYS:
        if key not in attrs:
            floats[key] = None
            continue
        try:
            floats[key] = float(np.asarray(attrs[key]).reshape(()))
        except (TypeError, ValueError):
            raise ProfileError(
                f"{path}: attribute {key!r} = {attrs[key]!r} is not a number"
            ) from None
    if (floats["t_start_s"] is None) != (floats["t_end_s"] is None):
        raise ProfileError(f"{path}: the window needs both attributes t_start_s and t_end_s")
    window = None if floats["t_start_s"] is None else (floats["t_start_s"], floats["t_end_s"])
    extra = [
        (k.lower(), str(v))
        for k, v in attrs.items()
        if k not in _KNOWN_KEYS and k not in _BOOKKEEPING_ATTRS
    ]
    height = np.asarray(ds["height"].values, dtype=np.float64)
    return _build(
        path,
        height,
        np.asarray(ds["velocity"].values, dtype=np.float64),
        np.asarray(ds["velocity_std"].values, dtype=np.float64),
        text_meta,
        window,
        floats["dense_height_m"],
        extra,
        lambda i: f"height index {i} (height = {float(height[i])!r} m)",
        False,
    )


def from_simulation(ds, *, path: str | Path = "<dataset>", log=print) -> VelocityProfile:
    """A twin target: the velocity profile of a ``snowjax run`` file, or of a ``snowjax sweep``
    file with one member. Bins without a finite velocity and a positive spread (empty ones)
    are dropped with a log line; the dense-layer height is the file's flow height; the
    provenance says it is a simulation, and its parameters are kept as ``truth_*`` metadata.

    Example::

        prof = from_simulation(read_dataset("truth.nc"), path="truth.nc")
    """
    path = Path(path)
    if "velocity" not in ds.variables or "height" not in ds.coords:
        raise ProfileError(f"{path}: a snowjax file without a velocity profile (no 'velocity' "
                           "on 'height'); was the run long enough to record one?")
    sweep = "snowjax_sweep" in ds.attrs
    if sweep:
        many = {d: int(n) for d, n in ds["velocity"].sizes.items() if d != "height" and n != 1}
        if many:
            raise ProfileError(
                f"{path}: a sweep file with {int(np.prod(list(many.values())))} members "
                f"({', '.join(f'{d}: {n}' for d, n in many.items())}); fit one member: select "
                "it with xarray (ds.sel(eta_a=..., eta_f=..., mu_g=...)) or run it alone")
        ds = ds.squeeze([d for d in ("eta_a", "eta_f", "mu_g") if d in ds.dims])
        truth = {k: float(ds[k]) for k in ("eta_a", "eta_f", "mu_g")}
        flow_height = float(ds["flow_height"]) if "flow_height" in ds.variables else None
    else:
        truth = {k: float(ds.attrs[k]) for k in ("eta_a", "eta_f", "mu_g") if k in ds.attrs}
        flow_height = ds.attrs.get("flow_height_m")
    height = np.asarray(ds["height"].values, dtype=np.float64)
    velocity = np.asarray(ds["velocity"].values, dtype=np.float64)
    std = np.asarray(ds["velocity_std"].values, dtype=np.float64)
    keep = np.isfinite(velocity) & np.isfinite(std) & (std > 0)
    if not keep.all():
        dropped = height[~keep]
        log(f"{path}: dropped {dropped.size} empty bin(s) of {height.size} (no finite velocity "
            f"or no spread), at heights {', '.join(f'{h:.3g}' for h in dropped[:6])}"
            f"{' ...' if dropped.size > 6 else ''} m")
    kind = "sweep member" if sweep else "run"
    params = ", ".join(f"{k} = {v:g}" for k, v in truth.items())
    meta = {
        "name": path.stem, "avalanche": "simulation (twin target)",
        "source": f"snowjax {kind} file {path.name}",
        "method": "simulated: time-averaged profile of a snowjax simulation; velocity_std is "
                  "its spread over x and time",
        "licence": "", "provenance": f"simulation, not field data: snowjax "
                                     f"{ds.attrs.get('snowjax_version', '?')}, {params}",
    }
    dense = None if flow_height is None or not np.isfinite(float(flow_height)) \
        else float(flow_height)
    return _build(path, height[keep], velocity[keep], std[keep], meta, None, dense,
                  [(f"truth_{k}", f"{v!r}") for k, v in truth.items()],
                  lambda i: f"height {float(height[keep][i])!r} m", False)
