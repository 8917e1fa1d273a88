"""The reproduction's table: one row per job, the paper's values next to snowjax's.

:func:`table_row` measures a job's file (:func:`snowjax.analysis.profile_metrics`);
:func:`seed_rows` turns the rows of several packing seeds into one row of means and spreads;
:func:`write_table` writes ``table.csv`` (columns :data:`TABLE_COLUMNS`), ``table.md`` and,
with several seeds, ``table_seeds.csv`` (one row per run).

Example::

    write_table(seed_rows([table_row(job, ds, QUICK)], [job]), out, QUICK, wall_time=60.0)
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .analysis import SHAPE_EQUIVALENT, V_STOPPED, profile_metrics, recording_mean_velocity
from .catalogue import SETUP_FLOW_HEIGHT, Job, Mode

__all__ = ["TABLE_COLUMNS", "SEED_COLUMNS", "SPREAD_OF", "table_row", "failed_row",
           "seed_rows", "write_table"]

# snowjax's measured values: each gets a ``<column>_spread`` column (std over seeds, ddof 1)
SPREAD_OF = (
    "slip_velocity_snowjax", "surface_velocity_snowjax", "max_velocity_snowjax",
    "mean_velocity_snowjax", "lower_half_shear_share", "bond_fraction_snowjax",
    "bond_fraction_upper_snowjax", "bond_fraction_lower_snowjax", "flow_height_snowjax",
    "layer_height_snowjax",
)


def _with_spreads(columns):
    out = []
    for c in columns:
        out.append(c)
        if c in SPREAD_OF:
            out.append(f"{c}_spread")
    return out


# one run's row (table_seeds.csv); table.csv adds the seed count and the spreads
SEED_COLUMNS = [
    "row", "study", "mode", "status", "n_disks", "simulated_time_s",
    "slip_velocity_paper", "slip_velocity_snowjax", "slip_velocity_rel_diff",
    "surface_velocity_paper", "surface_velocity_snowjax", "surface_velocity_rel_diff",
    "max_velocity_snowjax",
    "mean_velocity_paper", "mean_velocity_snowjax", "mean_velocity_rel_diff",
    "shape_paper", "shape_snowjax", "shape_match", "lower_half_shear_share",
    "bond_fraction_paper", "bond_fraction_snowjax", "bond_fraction_upper_snowjax",
    "bond_fraction_lower_snowjax",
    "flow_height_paper", "flow_height_snowjax", "flow_height_rel_diff",
    "layer_height_paper", "layer_height_snowjax", "layer_height_rel_diff",
    "paper_note",
]
TABLE_COLUMNS = (_with_spreads(SEED_COLUMNS[:4]) + ["n_seeds", "seeds", "shapes_snowjax"]
                 + _with_spreads(SEED_COLUMNS[4:]))


def _rel(snow, paper):
    if paper is None or not isinstance(paper, (int, float)) or snow is None:
        return math.nan
    if not (np.isfinite(snow) and paper != 0):
        return math.nan
    return (snow - paper) / abs(paper)


def table_row(job: Job, ds, mode: Mode) -> dict:
    m = profile_metrics(ds["height"].values, ds["velocity"].values,
                        float(ds.attrs.get("flow_height_m", math.nan)),
                        ds["bond_fraction"].values, ds["density"].values) \
        if "velocity" in ds else None
    p = job.paper
    row = {c: "" for c in SEED_COLUMNS}
    row.update(row=job.key, study=job.study, mode=mode.name, status=ds.attrs.get("status", ""),
               n_disks=int(ds.attrs.get("n_flowing_disks", 0)),
               simulated_time_s=float(ds["time"].values[-1]) if ds["time"].size else math.nan,
               paper_note=p.get("note", ""))
    vm = recording_mean_velocity(ds)
    vals = dict(mean_velocity=vm)
    if m is not None:
        vals.update(slip_velocity=m.slip_velocity, surface_velocity=m.surface_velocity,
                    flow_height=m.flow_height, layer_height=m.layer_height)
        row.update(max_velocity_snowjax=m.max_velocity, shape_snowjax=m.shape,
                   lower_half_shear_share=m.lower_half_share,
                   bond_fraction_snowjax=m.bond_fraction,
                   bond_fraction_upper_snowjax=m.bond_fraction_upper,
                   bond_fraction_lower_snowjax=m.bond_fraction_lower)
        if p.get("shape"):
            row["shape_match"] = m.shape in SHAPE_EQUIVALENT.get(p["shape"], (p["shape"],))
    if vm < V_STOPPED and (m is None or m.shape in ("stopped", "undefined")):
        row["shape_snowjax"] = "stopped"
        if p.get("shape"):
            row["shape_match"] = "stopped" in SHAPE_EQUIVALENT.get(p["shape"], (p["shape"],))
    for q in ("slip_velocity", "surface_velocity", "mean_velocity", "flow_height",
              "layer_height"):
        pv = p.get(q)
        row[f"{q}_paper"] = "" if pv is None else pv
        sv = vals.get(q)
        row[f"{q}_snowjax"] = "" if sv is None else sv
        row[f"{q}_rel_diff"] = _rel(sv, pv)
    row["shape_paper"] = p.get("shape", "")
    row["bond_fraction_paper"] = p.get("bond_fraction", "")
    return row


def failed_row(job: Job, error: str | None, mode: Mode) -> dict:
    """The paper's values of a job that failed (``error``) or was not run (None)."""
    row = {c: "" for c in SEED_COLUMNS}
    p = job.paper
    tail = "not run yet" if error is None else f"snowjax run failed: {error}"
    row.update(row=job.key, study=job.study, mode=mode.name,
               status="not run" if error is None else "failed",
               shape_paper=p.get("shape", ""), bond_fraction_paper=p.get("bond_fraction", ""),
               paper_note=f"{p.get('note', '')} [{tail}]")
    for q in ("slip_velocity", "surface_velocity", "mean_velocity", "flow_height",
              "layer_height"):
        row[f"{q}_paper"] = "" if p.get(q) is None else p[q]
    return row


def _number(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def seed_rows(rows: list[dict], jobs: list[Job]) -> list[dict]:
    """One row per seed-0 job: snowjax's values averaged over the seeds that ran (``jobs[k]``
    made ``rows[k]``), their standard deviation (ddof 1) in ``<column>_spread``, the relative
    differences of the means, the most frequent shape (the first seed's on a tie). Failed or
    missing seeds count in ``status`` and ``seeds`` only."""
    groups: dict[str, list[tuple[Job, dict]]] = {}
    for job, r in zip(jobs, rows, strict=True):
        groups.setdefault(job.row, []).append((job, r))
    out = []
    for key, members in groups.items():
        first = members[0][1]
        ok = [(j, r) for j, r in members if r["status"] in ("complete", "not-steady")]
        row = {c: "" for c in TABLE_COLUMNS}
        row.update({c: first[c] for c in SEED_COLUMNS if c.endswith("_paper")
                    or c in ("study", "mode", "paper_note")})
        row["row"] = key
        statuses = [r["status"] for _, r in members]
        row["status"] = (statuses[0] if len(set(statuses)) == 1 else ", ".join(
            f"{st} x{statuses.count(st)}" for st in dict.fromkeys(statuses)))
        row["n_seeds"] = len(ok)
        row["seeds"] = " ".join(str(j.spec.seed) for j, _ in ok)
        if not ok:
            row["paper_note"] = first["paper_note"]
            out.append(row)
            continue
        for c in ("n_disks", "simulated_time_s") + SPREAD_OF:
            vals = np.array([_number(r[c]) for _, r in ok])
            vals = vals[np.isfinite(vals)]
            row[c] = float(vals.mean()) if vals.size else math.nan
            if c in SPREAD_OF:
                row[f"{c}_spread"] = float(vals.std(ddof=1)) if vals.size > 1 else math.nan
        if np.isfinite(row["n_disks"]):
            row["n_disks"] = int(round(row["n_disks"]))
        for q in ("slip_velocity", "surface_velocity", "mean_velocity", "flow_height",
                  "layer_height"):
            row[f"{q}_rel_diff"] = _rel(row[f"{q}_snowjax"], first[f"{q}_paper"] or None)
        shapes = [r["shape_snowjax"] for _, r in ok]
        row["shapes_snowjax"] = " ".join(shapes)
        row["shape_snowjax"] = max(dict.fromkeys(shapes), key=shapes.count)  # first of the most
        row["shape_match"] = next(r["shape_match"] for _, r in ok
                                  if r["shape_snowjax"] == row["shape_snowjax"])
        out.append(row)
    return out


def _fmt(v, digits=3):
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        return "" if not np.isfinite(v) else f"{v:.{digits}g}"
    return str(v)


def reading(mode: Mode) -> str:
    """The settings of ``mode`` that differ from the defaults (beyond the column's size), in
    words: "the defaults" or "bond_formation = after-breakage, stiffness_ratio = 2"."""
    from .params import Config, Params

    sizes = {"length", "height", "n_particles", "dtype"}
    base_cfg, base_p = Config(), Params()
    diff = [f"{k} = {getattr(mode.config, k)}" for k in Config.__dataclass_fields__
            if k not in sizes and getattr(mode.config, k) != getattr(base_cfg, k)]
    diff += [f"{k} = {getattr(mode.params, k):g}" for k in Params._fields
             if float(getattr(mode.params, k)) != float(getattr(base_p, k))]
    return ", ".join(diff) if diff else "the defaults"


def _write_csv(path: Path, columns, rows):
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(v, 6) for k, v in r.items()})
    tmp.replace(path)


def write_table(rows: list[dict], out: Path, mode: Mode, wall_time: float,
                sim_wall: float = math.nan, runs: list[dict] | None = None) -> tuple[Path, Path]:
    """``table.csv`` and ``table.md`` from ``rows`` (:func:`seed_rows`); ``runs``, the rows of
    the single runs, go to ``table_seeds.csv`` when given."""
    csv_path, md_path = out / "table.csv", out / "table.md"
    _write_csv(csv_path, TABLE_COLUMNS, rows)
    if runs is not None:
        _write_csv(out / "table_seeds.csv", SEED_COLUMNS, runs)

    def trio(r, q):
        a, b, c = (_fmt(r[f"{q}_paper"]), _fmt(r[f"{q}_snowjax"]), _fmt(r[f"{q}_rel_diff"], 2))
        if not (a or b):
            return ""
        spread = _fmt(r.get(f"{q}_snowjax_spread", ""), 2)
        b = f"{b} +- {spread}" if b and spread else b
        return f"{a or '-'} / {b or '-'}" + (f" ({float(c):+.0%})" if c else "")

    cfg = mode.config
    lines = [
        f"# snowjax reproduction of Ligneau, Sovilla & Gaume ({mode.name} mode)", "",
        f"Reading of the paper's unstated choices: {reading(mode)}.", "",
        f"Column {cfg.length} m x {cfg.height} m (paper: 3.2 m x 2.5 m). Wall time: "
        f"{wall_time:.0f} s for the last invocation, {sim_wall:.0f} s summed over the runs in "
        "the files. Each cell: paper / snowjax (relative difference); '-' where the paper "
        "gives no number. Velocities in m/s, heights in m. The paper reports one flow height "
        f"(scenario 3, ~3 m); its set-up suggests about {SETUP_FLOW_HEIGHT:.2f} m (2.5 m packed "
        "at 0.85, 'typically 0.8' in the flow). Definitions and the shape criteria: "
        "`docs/REPRODUCE.md`.", "",
    ]
    n_max = max((int(r["n_seeds"]) for r in rows if r["n_seeds"] != ""), default=0)
    if n_max > 1:
        lines += [f"snowjax's values are means over up to {n_max} packing seeds, +- their "
                  "standard deviation (one row per run: `table_seeds.csv`).", ""]
    if mode.name == "quick":
        lines += ["**Quick mode**: a small column and a few seconds of flow; the numbers are not "
                  "comparable with the paper's full-size values (only qualitative facts are "
                  "tested).", ""]
    lines += ["| row | status | slip velocity | surface velocity | mean velocity | shape | "
              "bond fraction | flow height | basal layer |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        shape = f"{r['shape_paper'] or '-'} / {r['shape_snowjax'] or '-'}"
        bonds = f"{r['bond_fraction_paper'] or '-'} / {_fmt(r['bond_fraction_snowjax'], 2) or '-'}"
        lines.append(f"| {r['row']} | {r['status']} | {trio(r, 'slip_velocity')} | "
                     f"{trio(r, 'surface_velocity')} | {trio(r, 'mean_velocity')} | {shape} | "
                     f"{bonds} | {trio(r, 'flow_height')} | {trio(r, 'layer_height')} |")
    lines += ["", "Paper notes:", ""]
    lines += [f"- {r['row']}: {r['paper_note']}" for r in rows if r["paper_note"]]
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path
