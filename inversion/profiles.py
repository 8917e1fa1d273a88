"""Field velocity profiles: load and save them in either file format (the public interface).

A :class:`VelocityProfile` holds heights [m], mean velocity and its spread [m/s] of one
avalanche's dense layer, and the metadata saying where the numbers came from (``source`` and
``method`` are required). Files: ``.csv`` (``# key: value`` metadata lines, then
``height_m,velocity_m_s,velocity_std_m_s``) or ``.nc``; the schema is in ``data/README.md``.
Malformed input raises :class:`ProfileError` naming what, where and what is allowed. The
schema lives in :mod:`inversion.profile_schema`, the formats in :mod:`inversion.profile_csv`
and :mod:`inversion.profile_datasets`; every public name is importable from here.

Example::

    prof = load_profile("fig9a.csv", method="digitised from Fig 9a with WebPlotDigitizer",
                        source="Ligneau, Sovilla & Gaume, Fig 9a", default_std=1.0)
    # the command line: snowjax profile import fig9a.csv --out data/front.csv ...
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from inversion.profile_csv import load_csv, to_csv_text
from inversion.profile_datasets import from_dataset, from_simulation
from inversion.profile_schema import (
    _TEXT_KEYS,
    CSV_COLUMNS,
    REQUIRED_METADATA,
    SCHEMA,
    ProfileError,
    VelocityProfile,
    _merge_overrides,
)

__all__ = [
    "CSV_COLUMNS",
    "DATA_DIR",
    "DEFAULT_PROFILES",
    "REQUIRED_METADATA",
    "SCHEMA",
    "ProfileError",
    "VelocityProfile",
    "from_dataset",
    "from_simulation",
    "load_default",
    "load_profile",
    "load_target",
    "save_profile",
    "to_csv_text",
]

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
"""The repository's ``data/`` folder, where the default profiles live."""

DEFAULT_PROFILES = {
    "front": DATA_DIR / "vdls_20173032_front.csv",
    "tail": DATA_DIR / "vdls_20173032_tail.csv",
}
"""The default front/tail pair of avalanche #20173032 (reconstructed from the paper's text)."""

_SUFFIXES = (".csv", ".nc")


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise ProfileError(
            f"{path}: unknown extension {path.suffix!r}; allowed: {', '.join(_SUFFIXES)}"
        )
    return suffix


def load_profile(
    path: str | Path,
    *,
    name: str | None = None,
    source: str | None = None,
    method: str | None = None,
    licence: str | None = None,
    avalanche: str | None = None,
    provenance: str | None = None,
    window: tuple[float, float] | None = None,
    dense_height_m: float | None = None,
    default_std: float | None = None,
    columns: Sequence[str] | None = None,
    sort: bool = False,
) -> VelocityProfile:
    """Read a velocity profile from ``.csv`` or ``.nc``.

    Args:
      path: the file; the extension picks the format.
      name, source, method, licence, avalanche, provenance: metadata (text); a keyword given here
        overrides the file's value. ``source`` and ``method`` must end up non-empty.
      window: (t_start, t_end) s of the averaging window, overriding the file's.
      dense_height_m: m, top of the dense layer, overriding the file's.
      default_std: m/s, spread given to every point of a CSV without a std column (recorded in
        the provenance as assumed). An error if the file has a std column.
      columns: CSV only: the names of the file's columns in order (e.g. ``("velocity",
        "height")`` for a WebPlotDigitizer export, whose x axis is the velocity). A header line,
        if the file has one, is then skipped.
      sort: CSV only: sort the rows by height instead of rejecting unsorted heights.

    Without ``name`` in the file or the arguments, the name is the file's stem.

    Raises:
      ProfileError: on any malformed input, naming the problem, the file and line, and what is
        allowed.
    """
    path = Path(path)
    suffix = _suffix(path)
    overrides = {
        "name": name,
        "source": source,
        "method": method,
        "licence": licence,
        "avalanche": avalanche,
        "provenance": provenance,
        "window": window,
        "dense_height_m": dense_height_m,
    }
    if suffix == ".csv":
        return load_csv(
            path, sort=sort, columns=columns, default_std=default_std, overrides=overrides
        )
    if columns is not None or default_std is not None or sort:
        raise ProfileError(f"{path}: columns, default_std and sort apply to CSV files only")
    import xarray as xr

    try:
        with xr.open_dataset(path) as ds:
            ds = ds.load()
    except (OSError, ValueError) as err:
        raise ProfileError(f"{path}: cannot read as netCDF: {err}") from None
    if "snowjax_spec" in ds.attrs:  # a run or sweep file: a twin target
        prof = from_simulation(ds, path=path)
    else:
        prof = from_dataset(ds, path=path)
    text_meta = {k: getattr(prof, k) for k in _TEXT_KEYS if getattr(prof, k)}
    text_meta, win, dense = _merge_overrides(
        path, text_meta, prof.window, prof.dense_height_m, overrides
    )
    return replace(prof, window=win, dense_height_m=dense, **text_meta)


def load_default(which: str) -> VelocityProfile:
    """The default profile of avalanche #20173032: ``"front"`` or ``"tail"``.

    These ship in ``data/`` and are RECONSTRUCTED FROM THE PAPER'S TEXT, NOT MEASURED (see their
    ``method`` and ``provenance``); replace them with a digitised profile as ``data/README.md``
    shows.
    """
    if which not in DEFAULT_PROFILES:
        raise ProfileError(
            f"unknown default profile {which!r}; allowed: {', '.join(DEFAULT_PROFILES)}"
        )
    return load_profile(DEFAULT_PROFILES[which])


def load_target(target: str | Path) -> VelocityProfile:
    """The profile ``target`` names: a default's name (:data:`DEFAULT_PROFILES`, e.g.
    ``"front"``), else the path of a profile file (:func:`load_profile`).

    Example::

        load_target("tail"); load_target("data/my_profile.csv")
    """
    if isinstance(target, str) and target in DEFAULT_PROFILES:
        return load_default(target)
    if not Path(target).exists():
        raise ProfileError(f"{target}: neither a default profile ({', '.join(DEFAULT_PROFILES)})"
                           " nor an existing profile file (.csv or .nc)")
    return load_profile(target)


def save_profile(profile: VelocityProfile, path: str | Path) -> Path:
    """Write ``profile`` to ``path`` (``.csv`` or ``.nc``, by extension); returns the path."""
    path = Path(path)
    suffix = _suffix(path)
    if suffix == ".csv":
        path.write_text(to_csv_text(profile), encoding="utf-8")
    else:
        ds = profile.to_dataset()
        ds.to_netcdf(path, encoding={name: {"_FillValue": None} for name in ds.coords})
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m inversion.profiles ARGS``: the same as ``snowjax profile ARGS``."""
    from snowjax.cli import app

    try:
        app(["profile", *(sys.argv[1:] if argv is None else argv)], prog_name="snowjax")
    except SystemExit as e:
        return int(e.code or 0)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
