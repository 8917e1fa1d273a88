"""The velocity-profile schema: :class:`VelocityProfile`, its validation and
:class:`ProfileError`. The file formats are in :mod:`inversion.profile_csv` and
:mod:`inversion.profile_datasets`; :mod:`inversion.profiles` loads and saves either.

Example::

    VelocityProfile(height=[0.1, 0.5], velocity=[5.0, 12.0], velocity_std=[1.0, 1.0],
                    source="a citation", method="digitised from Fig 1b")
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SCHEMA", "CSV_COLUMNS", "REQUIRED_METADATA", "ProfileError", "VelocityProfile"]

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

_EXTRA_KEY = re.compile(r"^[a-z_][a-z0-9_]*$")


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
