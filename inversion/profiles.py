"""Field velocity profiles: the schema, the reader and writer of its two file formats.

A :class:`VelocityProfile` holds heights [m], mean velocity and its spread [m/s] of one
avalanche's dense layer, and the metadata saying where the numbers came from (``source`` and
``method`` are required). Files: ``.csv`` (``# key: value`` metadata lines, then
``height_m,velocity_m_s,velocity_std_m_s``) or ``.nc``; the schema is in ``data/README.md``.
Malformed input raises :class:`ProfileError` naming what, where and what is allowed.

Example::

    prof = load_profile("fig9a.csv", method="digitised from Fig 9a with WebPlotDigitizer",
                        source="Ligneau, Sovilla & Gaume, Fig 9a", default_std=1.0)
    # the command line: snowjax profile import fig9a.csv --out data/front.csv ...
"""

from __future__ import annotations

import csv
import math
import re
import sys
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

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
    "save_profile",
    "to_csv_text",
]

SCHEMA = "snowjax-velocity-profile/1"
"""Schema tag written into every file (``# schema:`` line / ``schema`` attribute)."""

CSV_COLUMNS = ("height_m", "velocity_m_s", "velocity_std_m_s")
"""The canonical CSV header, in order."""

REQUIRED_METADATA = ("source", "method")
"""Metadata keys every profile must carry (non-empty)."""

_TEXT_KEYS = ("name", "avalanche", "source", "method", "licence", "provenance")
_FLOAT_KEYS = ("t_start_s", "t_end_s", "dense_height_m")
_KNOWN_KEYS = ("schema", *_TEXT_KEYS, *_FLOAT_KEYS)
# Attributes a netCDF file may carry that are file bookkeeping, not profile metadata.
_BOOKKEEPING_ATTRS = ("Conventions", "history", "title")

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
"""The repository's ``data/`` folder, where the default profiles live."""

DEFAULT_PROFILES = {
    "front": DATA_DIR / "vdls_20173032_front.csv",
    "tail": DATA_DIR / "vdls_20173032_tail.csv",
}
"""The default front/tail pair of avalanche #20173032 (reconstructed from the paper's text)."""

_SUFFIXES = (".csv", ".nc")

# Column names accepted by the importer (after normalisation: lower case, units in brackets
# removed, spaces and hyphens turned into underscores).
_COLUMN_ALIASES = {
    "height": ("height_m", "height", "z", "z_m", "y", "y_m"),
    "velocity": ("velocity_m_s", "velocity", "u", "u_m_s", "v", "v_m_s"),
    "velocity_std": (
        "velocity_std_m_s",
        "velocity_std",
        "std",
        "std_m_s",
        "u_std",
        "u_std_m_s",
        "sigma",
        "sd",
    ),
}

_ALIAS_TO_COLUMN = {a: canon for canon, aliases in _COLUMN_ALIASES.items() for a in aliases}

_KEY_LINE = re.compile(r"^#\s*([A-Za-z_][A-Za-z0-9_]*)\s*:(.*)$")
_CONTINUATION_LINE = re.compile(r"^#\s{2,}(\S.*)$")
_EXTRA_KEY = re.compile(r"^[a-z_][a-z0-9_]*$")
_WRAP_WIDTH = 96


class ProfileError(ValueError):
    """A velocity-profile file or array is malformed; the message says what, where, and what is
    allowed."""


def _normalise_text(value: str) -> str:
    """Collapse every run of whitespace (newlines included) to one space, strip the ends."""
    return " ".join(str(value).split())


def _validate_arrays(
    height: np.ndarray,
    velocity: np.ndarray,
    velocity_std: np.ndarray,
    where: Any,
    context: str,
) -> None:
    """Check the three columns; ``where(i)`` names row ``i`` (a file line, or a row index)."""
    for label, arr in (("height", height), ("velocity", velocity), ("velocity_std", velocity_std)):
        if arr.ndim != 1:
            raise ProfileError(f"{context}: {label} must be 1-D [K], got shape {arr.shape}")
    k = height.shape[0]
    if velocity.shape[0] != k or velocity_std.shape[0] != k:
        raise ProfileError(
            f"{context}: height, velocity and velocity_std must have one length K, got "
            f"{height.shape[0]}, {velocity.shape[0]}, {velocity_std.shape[0]}"
        )
    if k == 0:
        raise ProfileError(
            f"{context}: empty profile (no data rows); at least one height is required"
        )
    for label, arr in (("height", height), ("velocity", velocity), ("velocity_std", velocity_std)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            i = int(bad[0])
            x = float(arr[i])
            raise ProfileError(
                f"{context}, {where(i)}: {label} is {x!r} (NaN/inf); only finite numbers "
                f"are allowed ({bad.size} non-finite value(s) in {label})"
            )
    bad = np.flatnonzero(height < 0)
    if bad.size:
        i = int(bad[0])
        x = float(height[i])
        raise ProfileError(
            f"{context}, {where(i)}: negative height {x!r} m; heights are above ground "
            "and must be >= 0"
        )
    bad = np.flatnonzero(velocity_std < 0)
    if bad.size:
        i = int(bad[0])
        x = float(velocity_std[i])
        raise ProfileError(
            f"{context}, {where(i)}: negative spread velocity_std = {x!r} m/s; "
            "a standard deviation must be >= 0"
        )
    if k > 1:
        step = np.diff(height)
        dup = np.flatnonzero(step == 0)
        if dup.size:
            i = int(dup[0]) + 1
            raise ProfileError(
                f"{context}, {where(i)}: duplicate height {float(height[i])!r} m (also at "
                f"{where(i - 1)}); each height may appear once"
            )
        uns = np.flatnonzero(step < 0)
        if uns.size:
            i = int(uns[0]) + 1
            x, x_prev = float(height[i]), float(height[i - 1])
            raise ProfileError(
                f"{context}, {where(i)}: heights are unsorted ({x!r} m after "
                f"{x_prev!r} m); heights must be strictly increasing (sort the rows by "
                "height, or pass sort=True / --sort)"
            )


@dataclass(frozen=True, eq=False)
class VelocityProfile:
    """One velocity profile of the dense basal layer, with its provenance.

    Attributes:
      height: [K] m, height above ground, >= 0, strictly increasing.
      velocity: [K] m/s, mean downslope velocity over the averaging window.
      velocity_std: [K] m/s, >= 0, its spread (one standard deviation).
      source: citation of where the numbers come from (required, non-empty).
      method: how they were obtained, e.g. "digitised from Fig 1b" or "reconstructed from the
        paper's text, not measured" (required, non-empty).
      name: short label ("front", "tail").
      avalanche: avalanche id, e.g. "20173032" (Vallee de la Sionne).
      licence: terms under which the numbers may be used.
      provenance: free text: every fact and assumption that made the numbers.
      window: (t_start, t_end) s, the averaging window, or None if unknown.
      dense_height_m: m, top of the dense layer (the misfit compares heights <= this), or None.
      extra: further ``(key, value)`` metadata pairs, kept through file round trips.

    Text fields are whitespace-normalised (runs of spaces/newlines become one space). Arrays are
    stored as read-only float64 numpy arrays. The constructor validates and raises
    :class:`ProfileError` on bad input.
    """

    height: np.ndarray
    velocity: np.ndarray
    velocity_std: np.ndarray
    source: str
    method: str
    name: str = ""
    avalanche: str = ""
    licence: str = ""
    provenance: str = ""
    window: tuple[float, float] | None = None
    dense_height_m: float | None = None
    extra: tuple[tuple[str, str], ...] = field(default=())

    def __post_init__(self) -> None:
        context = f"velocity profile {self.name!r}" if self.name else "velocity profile"
        arrays = {}
        for label in ("height", "velocity", "velocity_std"):
            try:
                arr = np.array(getattr(self, label), dtype=np.float64)
            except (TypeError, ValueError) as err:
                raise ProfileError(f"{context}: {label} is not numeric: {err}") from None
            arr.setflags(write=False)
            arrays[label] = arr
            object.__setattr__(self, label, arr)
        _validate_arrays(
            arrays["height"],
            arrays["velocity"],
            arrays["velocity_std"],
            lambda i: f"row {i}",
            context,
        )
        for key in _TEXT_KEYS:
            object.__setattr__(self, key, _normalise_text(getattr(self, key)))
        missing = [k for k in REQUIRED_METADATA if not getattr(self, k)]
        if missing:
            raise ProfileError(
                f"{context}: missing required metadata {', '.join(repr(k) for k in missing)} "
                f"(required keys: {', '.join(REQUIRED_METADATA)}, each a non-empty text)"
            )
        if self.window is not None:
            try:
                t0, t1 = (float(t) for t in self.window)
            except (TypeError, ValueError):
                raise ProfileError(
                    f"{context}: window must be (t_start, t_end) in s, got {self.window!r}"
                ) from None
            if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
                raise ProfileError(
                    f"{context}: window (t_start, t_end) = ({t0!r}, {t1!r}) s must be finite "
                    "with t_end > t_start"
                )
            object.__setattr__(self, "window", (t0, t1))
        if self.dense_height_m is not None:
            try:
                dh = float(self.dense_height_m)
            except (TypeError, ValueError):
                dh = math.nan
            if not (math.isfinite(dh) and dh > 0):
                raise ProfileError(
                    f"{context}: dense_height_m = {self.dense_height_m!r} must be a number of "
                    "metres, finite and > 0"
                )
            object.__setattr__(self, "dense_height_m", dh)
        extra = []
        for pair in self.extra:
            try:
                key, value = pair
            except (TypeError, ValueError):
                raise ProfileError(
                    f"{context}: extra metadata must be (key, value) pairs, got {pair!r}"
                ) from None
            if not _EXTRA_KEY.match(str(key)) or key in _KNOWN_KEYS:
                raise ProfileError(
                    f"{context}: extra metadata key {key!r} must be a lower-case identifier "
                    f"other than the schema keys {', '.join(_KNOWN_KEYS)}"
                )
            extra.append((str(key), _normalise_text(value)))
        object.__setattr__(self, "extra", tuple(extra))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, VelocityProfile):
            return NotImplemented
        return (
            all(
                np.array_equal(getattr(self, k), getattr(other, k))
                for k in ("height", "velocity", "velocity_std")
            )
            and self.metadata() == other.metadata()
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def size(self) -> int:
        """K, the number of heights."""
        return int(self.height.shape[0])

    def metadata(self) -> dict[str, Any]:
        """All metadata as one flat dict with the file keys (``t_start_s``, ``t_end_s``, ...);
        unset optional entries are left out."""
        meta: dict[str, Any] = {}
        for key in _TEXT_KEYS:
            if getattr(self, key):
                meta[key] = getattr(self, key)
        if self.window is not None:
            meta["t_start_s"], meta["t_end_s"] = self.window
        if self.dense_height_m is not None:
            meta["dense_height_m"] = self.dense_height_m
        meta.update(self.extra)
        return meta

    def to_dataset(self):
        """The profile as an ``xarray.Dataset``: coordinate ``height`` [K] m, variables
        ``velocity`` and ``velocity_std`` [K] m s-1, CF ``units``/``long_name`` on each, and the
        metadata (plus ``schema``, ``Conventions`` and ``history``) as global attributes."""
        import xarray as xr

        attrs: dict[str, Any] = {
            "Conventions": "CF-1.10",
            "title": f"velocity profile {self.name}".strip(),
            "history": f"written by inversion.profiles (snowjax {_package_version()})",
            "schema": SCHEMA,
        }
        attrs.update(self.metadata())
        return xr.Dataset(
            data_vars={
                "velocity": (
                    "height",
                    np.array(self.velocity),
                    {"units": "m s-1", "long_name": "mean downslope velocity of the flow"},
                ),
                "velocity_std": (
                    "height",
                    np.array(self.velocity_std),
                    {
                        "units": "m s-1",
                        "long_name": "standard deviation of the velocity over the averaging window",
                    },
                ),
            },
            coords={
                "height": (
                    "height",
                    np.array(self.height),
                    {"units": "m", "long_name": "height above ground", "positive": "up",
                     "standard_name": "height", "axis": "Z"},
                )
            },
            attrs=attrs,
        )


def _package_version() -> str:
    try:
        from snowjax import __version__
    except ImportError:  # pragma: no cover - snowjax is in the same tree
        return "unknown"
    return str(__version__)


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def _normalise_column(name: str) -> str:
    name = name.strip().strip("'\"").lower()
    name = re.sub(r"[\(\[].*?[\)\]]", "", name).strip()
    return re.sub(r"[\s\-/]+", "_", name)


def _map_columns(names: Sequence[str], where: str) -> list[str]:
    """Map file column names to ``height``/``velocity``/``velocity_std``."""
    allowed = "; ".join(f"{k}: {', '.join(v)}" for k, v in _COLUMN_ALIASES.items())
    mapped: list[str] = []
    for raw in names:
        canon = _ALIAS_TO_COLUMN.get(_normalise_column(raw))
        if canon is None:
            raise ProfileError(
                f"{where}: unrecognised column {raw.strip()!r}; allowed names are ({allowed}); "
                "or name the file's columns in order with columns=(...) / --columns"
            )
        if canon in mapped:
            raise ProfileError(f"{where}: two columns mean {canon!r} (columns: {list(names)})")
        mapped.append(canon)
    missing = [c for c in ("height", "velocity") if c not in mapped]
    if missing:
        raise ProfileError(
            f"{where}: missing column(s) {', '.join(missing)} (found {list(names)}); the header "
            f"must name height and velocity, optionally velocity_std ({allowed})"
        )
    return mapped


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read_csv_raw(path: Path, columns: Sequence[str] | None):
    """Parse a CSV file into (metadata {key: (value, line)}, mapped column names,
    {column: float array}, line numbers)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as err:
        raise ProfileError(f"{path}: cannot read file: {err}") from None
    meta: dict[str, tuple[str, int]] = {}
    last_key: str | None = None
    mapped: list[str] | None = None
    header_names: list[str] | None = None
    rows: list[tuple[int, list[str]]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.rstrip()
        if not line.strip():
            continue
        if line.lstrip().startswith("#"):
            if mapped is not None:
                continue  # comments after the header are free notes
            cont = _CONTINUATION_LINE.match(line)
            if cont and last_key is not None:
                value, first = meta[last_key]
                meta[last_key] = (f"{value} {cont.group(1).strip()}".strip(), first)
                continue
            key_match = _KEY_LINE.match(line.lstrip())
            if key_match:
                key = key_match.group(1).lower()
                if key in meta:
                    raise ProfileError(
                        f"{path}, line {lineno}: metadata key {key!r} given twice (first on "
                        f"line {meta[key][1]}); each key may appear once"
                    )
                meta[key] = (key_match.group(2).strip(), lineno)
                last_key = key
            else:
                last_key = None  # a free comment
            continue
        if mapped is None:
            fields = next(csv.reader([line]))
            if columns is not None:
                mapped = _map_columns(list(columns), f"{path}: columns={list(columns)!r}")
                header_names = list(columns)
                if all(_is_number(f) for f in fields):
                    rows.append((lineno, line))  # headerless: this is data
                continue  # a header line, replaced by `columns`
            if all(_is_number(f) for f in fields):
                raise ProfileError(
                    f"{path}, line {lineno}: no header line (the first non-comment line is "
                    f"numeric: {line.strip()!r}); add the header "
                    f"'{','.join(CSV_COLUMNS)}' (the std column is optional) or name the "
                    "columns in order with columns=(...) / --columns, e.g. "
                    "columns=('velocity', 'height') for a WebPlotDigitizer export"
                )
            mapped = _map_columns(fields, f"{path}, line {lineno} (header)")
            header_names = [f.strip() for f in fields]
            continue
        rows.append((lineno, line))
    if mapped is None:
        raise ProfileError(
            f"{path}: empty profile (no header and no data rows); expected the header "
            f"'{','.join(CSV_COLUMNS)}' followed by one row per height"
        )
    table = _parse_rows(path, rows, mapped, header_names or mapped)
    values = {c: table[:, k] for k, c in enumerate(mapped)}
    lines = np.array([lineno for lineno, _ in rows], dtype=int)
    return meta, mapped, values, lines


def _parse_rows(path: Path, rows: list[tuple[int, str]], mapped: list[str],
                names: Sequence[str]) -> np.ndarray:
    """The data rows as a [rows, columns] float table, parsed by ``numpy.loadtxt``; a row that
    numpy refuses is found again line by line, so the error names its line and column."""
    if not rows:
        return np.empty((0, len(mapped)))
    try:
        table = np.loadtxt([line for _, line in rows], delimiter=",", quotechar='"',
                           ndmin=2, dtype=float)
    except ValueError:
        table = None
    if table is not None and table.shape[1] == len(mapped):
        return table
    for lineno, line in rows:
        fields = next(csv.reader([line]))
        if len(fields) != len(mapped):
            raise ProfileError(
                f"{path}, line {lineno}: {len(fields)} comma-separated field(s), expected "
                f"{len(mapped)} ({', '.join(names)})"
            )
        for name, text in zip(names, fields, strict=True):
            if not _is_number(text):
                raise ProfileError(
                    f"{path}, line {lineno}: non-numeric value {text.strip()!r} in column "
                    f"{name!r}; values must be decimal numbers (m for heights, m/s for "
                    "velocities)"
                )
    raise ProfileError(f"{path}: numpy cannot read the data rows as a table of numbers")


def _parse_float_meta(meta: Mapping[str, tuple[str, int]], key: str, path: Path) -> float | None:
    if key not in meta:
        return None
    text, lineno = meta[key]
    try:
        return float(text)
    except ValueError:
        raise ProfileError(
            f"{path}, line {lineno}: metadata {key!r} = {text!r} is not a number (in "
            f"{'s' if key.startswith('t_') else 'm'})"
        ) from None


def _build(
    path: Path,
    height: np.ndarray,
    velocity: np.ndarray,
    velocity_std: np.ndarray,
    text_meta: dict[str, str],
    window: tuple[float, float] | None,
    dense_height_m: float | None,
    extra: list[tuple[str, str]],
    where: Any,
    sort: bool,
) -> VelocityProfile:
    """Validate with file positions, then construct."""
    if sort and height.size:
        order = np.argsort(height, kind="stable")
        height, velocity, velocity_std = height[order], velocity[order], velocity_std[order]
        old_where = where
        where = lambda i: old_where(int(order[i]))  # noqa: E731
    _validate_arrays(height, velocity, velocity_std, where, str(path))
    missing = [k for k in REQUIRED_METADATA if not text_meta.get(k)]
    if missing:
        raise ProfileError(
            f"{path}: missing required metadata {', '.join(repr(k) for k in missing)} "
            f"(required keys: {', '.join(REQUIRED_METADATA)}); give each as a "
            f"'# key: value' line before the header (netCDF: a global attribute), or as a "
            f"keyword argument, e.g. load_profile(path, method='digitised from Fig 9a', "
            f"source='...')"
        )
    name = text_meta.get("name") or path.stem
    try:
        return VelocityProfile(
            height=height,
            velocity=velocity,
            velocity_std=velocity_std,
            name=name,
            avalanche=text_meta.get("avalanche", ""),
            source=text_meta.get("source", ""),
            method=text_meta.get("method", ""),
            licence=text_meta.get("licence", ""),
            provenance=text_meta.get("provenance", ""),
            window=window,
            dense_height_m=dense_height_m,
            extra=tuple(extra),
        )
    except ProfileError as err:
        raise ProfileError(f"{path}: {err}") from None


def _merge_overrides(
    path: Path,
    text_meta: dict[str, str],
    window: tuple[float, float] | None,
    dense_height_m: float | None,
    overrides: Mapping[str, Any],
):
    for key in _TEXT_KEYS:
        if overrides.get(key) is not None:
            text_meta[key] = str(overrides[key])
    if overrides.get("window") is not None:
        try:
            t0, t1 = overrides["window"]
            window = (float(t0), float(t1))
        except (TypeError, ValueError):
            raise ProfileError(
                f"{path}: window must be (t_start, t_end) in s, got {overrides['window']!r}"
            ) from None
    if overrides.get("dense_height_m") is not None:
        dense_height_m = float(overrides["dense_height_m"])
    return text_meta, window, dense_height_m


def _load_csv(
    path: Path,
    *,
    sort: bool,
    columns: Sequence[str] | None,
    default_std: float | None,
    overrides: Mapping[str, Any],
) -> VelocityProfile:
    meta, mapped, values, lines = _read_csv_raw(path, columns)
    if "schema" in meta and meta["schema"][0] != SCHEMA:
        raise ProfileError(
            f"{path}, line {meta['schema'][1]}: unknown schema {meta['schema'][0]!r}; this "
            f"reader understands {SCHEMA!r}"
        )
    text_meta = {k: meta[k][0] for k in _TEXT_KEYS if k in meta}
    t0 = _parse_float_meta(meta, "t_start_s", path)
    t1 = _parse_float_meta(meta, "t_end_s", path)
    if (t0 is None) != (t1 is None):
        have = "t_start_s" if t0 is not None else "t_end_s"
        raise ProfileError(
            f"{path}, line {meta[have][1]}: the window needs both t_start_s and t_end_s "
            f"(only {have} given)"
        )
    window = None if t0 is None else (t0, t1)
    dense = _parse_float_meta(meta, "dense_height_m", path)
    extra = [(k, v) for k, (v, _) in meta.items() if k not in _KNOWN_KEYS]
    text_meta, window, dense = _merge_overrides(path, text_meta, window, dense, overrides)

    height = values["height"]
    velocity = values["velocity"]
    if "velocity_std" in values:
        if default_std is not None:
            raise ProfileError(
                f"{path}: the file has a velocity_std column and default_std={default_std!r} "
                "was also given; give one or the other"
            )
        velocity_std = values["velocity_std"]
    else:
        if default_std is None:
            raise ProfileError(
                f"{path}: no velocity_std column (columns: {', '.join(mapped)}); add a "
                "'velocity_std_m_s' column, or pass default_std=<m/s> (--default-std) to give "
                "every point the same spread (it is recorded in the provenance as assumed)"
            )
        if not (math.isfinite(default_std) and default_std >= 0):
            raise ProfileError(f"{path}: default_std = {default_std!r} m/s must be finite and >= 0")
        velocity_std = np.full_like(velocity, float(default_std))
        note = (
            f"velocity_std set to {float(default_std)!r} m/s at every height (assumed, "
            "default_std)."
        )
        text_meta["provenance"] = f"{text_meta.get('provenance', '')} {note}".strip()
    return _build(
        path,
        height,
        velocity,
        velocity_std,
        text_meta,
        window,
        dense,
        extra,
        lambda i: f"line {lines[i]}",
        sort,
    )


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
        return _load_csv(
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


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    """Shortest text that reads back to the same float64."""
    return repr(float(x))


def _meta_lines(key: str, value: str) -> list[str]:
    prefix = f"# {key}: "
    if not value:
        return [prefix.rstrip()]
    chunks = textwrap.wrap(
        value,
        width=max(_WRAP_WIDTH - len(prefix), 20),
        break_long_words=False,
        break_on_hyphens=False,
    )
    return [prefix + chunks[0]] + [f"#   {c}" for c in chunks[1:]]


def to_csv_text(profile: VelocityProfile) -> str:
    """The profile in the CSV format (metadata comment lines, header, rows)."""
    lines = [f"# schema: {SCHEMA}"]
    for key, value in profile.metadata().items():
        text = _fmt(value) if key in _FLOAT_KEYS else str(value)
        lines.extend(_meta_lines(key, text))
    lines.append(",".join(CSV_COLUMNS))
    for h, u, s in zip(profile.height, profile.velocity, profile.velocity_std, strict=True):
        lines.append(f"{_fmt(h)},{_fmt(u)},{_fmt(s)}")
    return "\n".join(lines) + "\n"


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
