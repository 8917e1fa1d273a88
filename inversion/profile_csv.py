"""The CSV format of a velocity profile: ``# key: value`` metadata lines (long values wrapped
onto ``#   `` continuation lines), then ``height_m,velocity_m_s,velocity_std_m_s`` rows
(``data/README.md``). Column names of digitiser exports are mapped by their aliases.

Example::

    text = to_csv_text(profile)  # what save_profile writes to a .csv
"""

from __future__ import annotations

import csv
import math
import re
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from inversion.profile_schema import (
    _FLOAT_KEYS,
    _KNOWN_KEYS,
    _TEXT_KEYS,
    CSV_COLUMNS,
    SCHEMA,
    ProfileError,
    VelocityProfile,
    _build,
    _merge_overrides,
)

__all__ = ["to_csv_text", "load_csv"]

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
_WRAP_WIDTH = 96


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


def load_csv(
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
