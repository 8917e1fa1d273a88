"""The reproduction's table: one row per job, the paper's values next to snowjax's.

:func:`table_row` measures a job's file (:func:`snowjax.analysis.profile_metrics`);
:func:`write_table` writes ``table.csv`` (columns :data:`TABLE_COLUMNS`) and ``table.md``.

Example::

    write_table([table_row(job, ds, QUICK)], out, QUICK, wall_time=60.0)
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .analysis import SHAPE_EQUIVALENT, V_STOPPED, profile_metrics, recording_mean_velocity
from .catalogue import SETUP_FLOW_HEIGHT, Job, Mode

__all__ = ["TABLE_COLUMNS", "table_row", "failed_row", "write_table"]

TABLE_COLUMNS = [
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
    row = {c: "" for c in TABLE_COLUMNS}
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
    row = {c: "" for c in TABLE_COLUMNS}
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


def _fmt(v, digits=3):
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        return "" if not np.isfinite(v) else f"{v:.{digits}g}"
    return str(v)


def write_table(rows: list[dict], out: Path, mode: Mode, wall_time: float,
                sim_wall: float = math.nan) -> tuple[Path, Path]:
    csv_path, md_path = out / "table.csv", out / "table.md"
    tmp = csv_path.with_name("table.csv.part")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=TABLE_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(v, 6) for k, v in r.items()})
    tmp.replace(csv_path)

    def trio(r, q):
        a, b, c = (_fmt(r[f"{q}_paper"]), _fmt(r[f"{q}_snowjax"]), _fmt(r[f"{q}_rel_diff"], 2))
        if not (a or b):
            return ""
        return f"{a or '-'} / {b or '-'}" + (f" ({float(c):+.0%})" if c else "")

    cfg = mode.config
    lines = [
        f"# snowjax reproduction of Ligneau, Sovilla & Gaume ({mode.name} mode)", "",
        f"Column {cfg.length} m x {cfg.height} m (paper: 3.2 m x 2.5 m). Wall time: "
        f"{wall_time:.0f} s for the last invocation, {sim_wall:.0f} s summed over the runs in "
        "the files. Each cell: paper / snowjax (relative difference); '-' where the paper "
        "gives no number. Velocities in m/s, heights in m. The paper reports one flow height "
        f"(scenario 3, ~3 m); its set-up suggests about {SETUP_FLOW_HEIGHT:.2f} m (2.5 m packed "
        "at 0.85, 'typically 0.8' in the flow). Definitions and the shape criteria: "
        "`docs/REPRODUCE.md`.", "",
    ]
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
