"""The readings of the paper's unstated choices (issue 17) and their score against the paper.

:data:`READINGS` names each reading by the ``snowjax reproduce --set`` arguments that make it.
:func:`score_row` scores one scenario row of a ``table.csv``; :func:`score_readings` writes
``readings.csv`` and ``readings.md`` (a readings x scenarios table) from the ``table.csv`` of
each reading's directory. The score is defined in ``docs/REPRODUCE.md`` ("Readings x
scenarios"): a scenario *agrees* when its shape matches the paper's and every velocity the
paper gives (slip, surface) is within :data:`TOLERANCE` of it; a reading's score is the number
of scenarios that agree, with its shape mismatches and its mean absolute log-ratio beside it.

Example::

    score_row({"shape_match": "yes", "slip_velocity_paper": "7",
               "slip_velocity_snowjax": "6.9", "surface_velocity_paper": "33",
               "surface_velocity_snowjax": "34.1"})["agrees"]   # True
"""

from __future__ import annotations

import csv
import math
import warnings
from pathlib import Path

import numpy as np

from .analysis import V_STOPPED

__all__ = ["READINGS", "LOOP_READINGS", "TOLERANCE", "parse_settings", "reading_of",
           "score_row", "score_readings", "verdicts"]

READINGS: dict[str, tuple[str, ...]] = {
    "baseline": (),
    "a": ("bond_formation=after-breakage",),
    "a10": ("formation_interval=10",),
    "c0": ("bond_moment_factor=0",),
    "c05": ("bond_moment_factor=0.5",),
    "d": ("params.stiffness_ratio=2",),
    "e": ("time_step=pfc-auto",),
    "f": ("bonded_dashpot=linear+bond",),
    "c025": ("bond_moment_factor=0.25",),
    "c05d": ("bond_moment_factor=0.5", "params.stiffness_ratio=2"),
    "g": ("ground_damping_mass=ball",),
}
"""Reading name -> ``--set`` arguments: (a) bonds never re-form in the step they broke, (a10)
formation checked every 10 steps, (c0)/(c05)/(c025) moment contribution factor 0 / 0.5 / 0.25,
(d) ks/kn = 0.5 (kn/ks = 2), (e) PFC's automatic time step, (f) the dashpot of bonded contacts
from linear plus bond stiffness; (c05d) the combination of (c05) and (d), the two single
changes that slowed scenario 5; (g) the dashpot mass of a ground contact is the flowing
disk's own (a wall's), not the harmonic mean with a fixed ground ball. Reading (b), the
measured <sigma>, needs :mod:`snowjax.sigma_loop`."""

LOOP_READINGS: dict[str, str] = {
    "b": "<sigma> measured in the steady flow, F_a and sigma_b iterated to it "
         "(benchmarks/sigma_reading.py)",
}
"""Readings that are a loop of runs, not ``--set`` arguments: name -> what they are. Their
directories hold a ``table.csv`` written by their own study, which the score reads alike."""

TOLERANCE = 0.25
"""Largest relative difference from the paper's velocity that counts as agreement [-]."""

QUANTITIES = ("slip_velocity", "surface_velocity")


def parse_settings(items: list[str]) -> tuple[dict, dict]:
    """``--set`` items KEY=VALUE -> (Config changes, Params changes); numbers are parsed.

    A key ``params.NAME`` changes a Params field, any other key a Config field.

    Example::

        parse_settings(list(READINGS["d"]))   # ({}, {"stiffness_ratio": 2.0})
    """
    cfg, par = {}, {}
    for item in items:
        key, sep, text = item.partition("=")
        key, text = key.strip(), text.strip()
        if not sep or not key or not text:
            raise ValueError(f"--set takes KEY=VALUE, got {item!r}")
        value: object = text
        for kind in (int, float):
            try:
                value = kind(text)
                break
            except ValueError:
                continue
        if key.startswith("params."):
            par[key[len("params."):]] = float(value) if not isinstance(value, str) else value
        else:
            cfg[key] = value
    return cfg, par


def reading_of(spec) -> str:
    """The ``--set`` words of the reading a RunSpec runs under: each Config or Params field
    that some reading of :data:`READINGS` sets and ``spec`` holds away from its default; ""
    under the defaults.

    Example::

        reading_of(RunSpec(config=Config(bond_moment_factor=0.5)))  # 'bond_moment_factor=0.5'
    """
    from .params import Config, Params

    words = []
    for key in sorted({item.partition("=")[0] for items in READINGS.values() for item in items}):
        if key.startswith("params."):
            now, default = getattr(spec.params, key[7:]), getattr(Params(), key[7:])
        else:
            now, default = getattr(spec.config, key), getattr(Config(), key)
        if now != default:
            words.append(f"{key}={now:g}" if isinstance(now, float) else f"{key}={now}")
    return ", ".join(words)


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def score_row(row: dict) -> dict:
    """Score one scenario row (a ``table.csv`` row as strings or numbers).

    Returns ``agrees`` (bool), ``shape_mismatch`` (bool), ``log_error`` (the mean of
    |ln(snowjax / paper)| over the velocities the paper gives, nan if none; inf where snowjax's
    is below :data:`snowjax.analysis.V_STOPPED`, a stopped flow) and, per velocity,
    ``<q>_within_spread`` (|snowjax - paper| <= 2 seed spreads; False without a spread).
    """
    shape_mismatch = str(row.get("shape_match", "")) == "no"
    errors, close, within = [], True, {}
    for q in QUANTITIES:
        paper, ours = _num(row.get(f"{q}_paper")), _num(row.get(f"{q}_snowjax"))
        if not (math.isfinite(paper) and paper > 0):
            continue
        if not (math.isfinite(ours) and ours >= V_STOPPED):  # a stopped flow: not moving
            close = False
            errors.append(math.inf)
            within[f"{q}_within_spread"] = False
            continue
        errors.append(abs(math.log(ours / paper)))
        close &= abs(ours - paper) <= TOLERANCE * paper
        spread = _num(row.get(f"{q}_snowjax_spread"))
        within[f"{q}_within_spread"] = bool(math.isfinite(spread)
                                            and abs(ours - paper) <= 2.0 * spread)
    log_error = sum(errors) / len(errors) if errors else math.nan
    return dict(agrees=bool(errors) and close and not shape_mismatch,
                shape_mismatch=shape_mismatch, log_error=log_error, **within)


def _read(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if r["row"].startswith("scenario_")]


def _cell(r: dict) -> str:
    def v(q):
        m, s = _num(r.get(f"{q}_snowjax")), _num(r.get(f"{q}_snowjax_spread"))
        if not math.isfinite(m):
            return "-"
        return f"{m:.3g}" + (f" +- {s:.2g}" if math.isfinite(s) else "")
    n = r.get("n_seeds", "")
    return f"{v('slip_velocity')} / {v('surface_velocity')}, {r.get('shape_snowjax') or '-'}" + (
        f" ({n} seeds)" if n not in ("", "1") else "")


def _bond_means(directory: Path, row: str) -> dict:
    """:func:`snowjax.bond_load.bond_load` averaged over the seeds' files of ``row``."""
    import xarray as xr

    from .bond_load import bond_load

    stats = []
    for path in sorted(directory.glob(f"{row}.nc")) + sorted(directory.glob(f"{row}_seed*.nc")):
        with xr.open_dataset(path) as ds:
            if "final_bond" in ds:
                stats.append(bond_load(ds))
    keys = ("loaded_fraction", "p99_stress_ratio", "bending_share_high")
    with warnings.catch_warnings():  # a row without bonds in any seed: nan, said as nan
        warnings.simplefilter("ignore", RuntimeWarning)
        return {f"bonds_{k}": (float(np.nanmean([s[k] for s in stats])) if stats else math.nan)
                for k in keys}


def score_readings(out: Path, readings) -> dict:
    """``out/readings.csv`` and ``out/readings.md`` from ``out/<reading>/table.csv``; returns
    {reading: {"agree": n, "shape_mismatches": n, "log_error": x, "scenarios": n,
    "not_moving": n}} for the readings that have a table; ``log_error`` averages the rows whose
    velocities are at least :data:`snowjax.analysis.V_STOPPED` (a flow that moves), ``not_moving``
    counts the others."""
    out = Path(out)
    rows, scores, tables = [], {}, {}
    for name in readings:
        path = out / name / "table.csv"
        if not path.exists():
            continue
        table = [r for r in _read(path) if r.get("n_seeds") not in ("", "0")]
        tables[name] = {r["row"]: r for r in table}
        scored = [(r, score_row(r)) for r in table]
        for r, s in scored:
            rows.append(dict(reading=name, row=r["row"], n_seeds=r.get("n_seeds", ""),
                             **{k: r.get(k, "") for k in (
                                 "slip_velocity_paper", "slip_velocity_snowjax",
                                 "slip_velocity_snowjax_spread", "surface_velocity_paper",
                                 "surface_velocity_snowjax", "surface_velocity_snowjax_spread",
                                 "shape_paper", "shape_snowjax", "shapes_snowjax",
                                 "bond_fraction_snowjax")}, **s,
                             **_bond_means(out / name, r["row"])))
        errs = [s["log_error"] for _, s in scored if math.isfinite(s["log_error"])]
        scores[name] = dict(agree=sum(s["agrees"] for _, s in scored),
                            shape_mismatches=sum(s["shape_mismatch"] for _, s in scored),
                            log_error=round(sum(errs) / len(errs), 3) if errs else None,
                            scenarios=len(scored),
                            # a velocity <= 0 where the paper's moves: outside the log mean
                            not_moving=sum(s["log_error"] == math.inf for _, s in scored))
    if rows:
        with open(out / "readings.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    keys = sorted({k for t in tables.values() for k in t}, key=lambda k: int(k.split("_")[1]))
    lines = ["| reading | " + " | ".join(keys) + " | agree | shape mismatches | mean abs log "
             "error |", "|---" * (len(keys) + 4) + "|"]
    for name, t in tables.items():
        sc = scores[name]
        cells = [_cell(t[k]) if k in t else "" for k in keys]
        label = LOOP_READINGS[name] if name in LOOP_READINGS else (
            ", ".join(READINGS[name]) or "defaults")
        lines.append(f"| {name} ({label}) | "
                     + " | ".join(cells)
                     + f" | {sc['agree']}/{sc['scenarios']} | {sc['shape_mismatches']} | "
                     f"{sc['log_error']}" + (f" ({sc['not_moving']} stopped where the paper "
                                             "moves, left out)" if sc["not_moving"] else "")
                     + " |")
    base = tables.get("baseline", {})
    for name, t in tables.items():
        if name != "baseline" and base:
            same = [base[k] for k in t if k in base]
            scores[name]["baseline_agree_same_rows"] = sum(score_row(r)["agrees"] for r in same)
    found = verdicts(tables)
    lines += ["", "Verdict per scenario (`snowjax.readings.verdicts`):", ""]
    lines += [f"- {k}: {v}" for k, v in found.items()]
    (out / "readings.md").write_text(
        "Each cell: slip / surface velocity (m/s, mean +- std over the seeds), the most "
        f"frequent shape. A scenario agrees when its shape matches and each velocity is within "
        f"{TOLERANCE:.0%} of the paper's.\n\n" + "\n".join(lines) + "\n")
    return scores


def verdicts(tables: dict[str, dict[str, dict]]) -> dict[str, str]:
    """Per scenario row of ``tables["baseline"]`` ({reading: {row: table row}}), the first of:
    "agrees under the defaults"; "reproduced under reading X" (X's row agrees); "within the
    seed spread" (the defaults' slip and surface velocities are within 2 seed stds of the
    paper's); "unexplained by any reading tried (...)"."""
    base = tables.get("baseline", {})
    out = {}
    for key, row in base.items():
        s = score_row(row)
        if s["agrees"]:
            out[key] = "agrees under the defaults"
            continue
        fixed = [n for n, t in tables.items() if n != "baseline" and key in t
                 and score_row(t[key])["agrees"]]
        tried = [n for n, t in tables.items() if n != "baseline" and key in t]
        spread = [s.get(f"{q}_within_spread") for q in QUANTITIES if f"{q}_within_spread" in s]
        if fixed:
            out[key] = "reproduced under reading " + ", ".join(fixed)
        elif spread and all(spread):
            out[key] = "within the seed spread"
        else:
            out[key] = "unexplained by any reading tried (" + (", ".join(tried) or "none") + ")"
    return out
