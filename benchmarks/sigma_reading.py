"""Reading (b) of issue 17 at full size: <sigma> measured in the steady flow, continued from a
finished lithostatic study.

    python benchmarks/sigma_reading.py --baseline docs/readings/baseline --out docs/readings/b \
        --scenarios 2,3,5,7 --seeds 3 [--tolerance 0.05] [--max-runs 3] [--workers 2]

For each job (scenario N, seed S) it reads the baseline's finished run (``<key>.nc``, the
lithostatic <sigma>), measures the steady flow's depth-averaged stress
(:func:`snowjax.sigma_loop.measured_sigma`) and, when it differs from the <sigma> used by
more than ``--tolerance``, continues the loop of :func:`snowjax.sigma_loop.calibrate_sigma`
from that run's final state with F_a and sigma_b recomputed from the measured value. A job
whose first measurement agrees has converged at its first run: reading (b) is the baseline
run itself, and it is copied. Each job is one process pinned to a core (``--workers`` at a
time); a job whose ``OUT/<key>.nc`` exists is skipped, so the study resumes. The result files
carry ``sigma_history`` (JSON [[used, measured], ...] Pa, the baseline's first) and
``sigma_converged``; ``OUT/table.csv`` is the reproduction table of these runs (means and
spreads over the seeds), for ``benchmarks/readings_study.py --summary-only``. ``--control``
continues every baseline run the same way with its own <sigma> (into another ``--out``), so
that the difference to reading (b) is the <sigma> alone. One JSON line per job, then one for
the study.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def job_of(key: str, seeds: int):
    from snowjax.catalogue import FULL, jobs

    for j in jobs(FULL, seeds):
        if j.key == key:
            return j
    raise SystemExit(f"no job {key!r} in the full reproduction")


def one(baseline: Path, out: Path, key: str, seeds: int, tolerance: float, max_runs: int,
        control: bool = False) -> dict:
    """Run (or copy) job ``key`` under reading (b), or its control (one run continued from the
    same state with the baseline's own <sigma>); returns its JSON record."""
    import dataclasses
    from types import SimpleNamespace

    from snowjax.io import (
        add_final_state,
        read_dataset,
        result_to_dataset,
        spec_from_json,
        spec_to_json,
        warm_start_from_dataset,
        write_dataset,
    )
    from snowjax.sigma_loop import calibrate_sigma, measured_sigma

    t0 = time.perf_counter()
    src = read_dataset(baseline / f"{key}.nc")
    if src.attrs.get("status") not in ("complete", "not-steady"):
        raise SystemExit(f"{baseline / key}.nc is not a finished run ({src.attrs.get('status')})")
    job = job_of(key, seeds)
    spec = spec_from_json(json.dumps(json.loads(src.attrs["reproduce_job"])["spec"]))
    used = float(src.attrs["sigma_ref_Pa"])
    got = measured_sigma(SimpleNamespace(height=src["height"].values,
                                         pressure=src["pressure"].values,
                                         flow_height=float(src.attrs["flow_height_m"])))
    history = [(used, got)]
    if control:  # the same continuation, <sigma> unchanged: what (b) changes beyond it
        cal = calibrate_sigma(dataclasses.replace(spec, sigma_ref=used), tolerance=math.inf,
                              max_runs=1, warm_start=warm_start_from_dataset(src),
                              log=lambda s: print(f"{key} (control): {s}", flush=True))
        history += cal.history
        converged, runs, res = False, 1, cal.result
    elif abs(got - used) <= tolerance * used:
        ds, converged, runs = src, True, 0
    else:
        cal = calibrate_sigma(dataclasses.replace(spec, sigma_ref=got), tolerance=tolerance,
                              max_runs=max_runs, warm_start=warm_start_from_dataset(src),
                              log=lambda s: print(f"{key}: {s}", flush=True))
        history += cal.history
        converged, runs, res = cal.converged, len(cal.history), cal.result
    if runs:
        ds = add_final_state(result_to_dataset(res), res.final_state, res.final_mobile)
        rec = json.loads(src.attrs["reproduce_job"])
        rec["spec"] = json.loads(spec_to_json(res.spec))
        ds.attrs["reproduce_job"] = json.dumps(rec, sort_keys=True)
        for k in ("reproduce_mode", "reproduce_study"):
            ds.attrs[k] = src.attrs[k]
        ds.attrs["reproduce_engine"] = "benchmarks/sigma_reading.py (snowjax.run.run)"
        ds.attrs["warm_start_from"] = str(baseline / f"{key}.nc")
    ds = ds.copy()
    ds.attrs["sigma_history"] = json.dumps([[round(u, 2), round(m, 2)] for u, m in history])
    ds.attrs["sigma_converged"] = int(converged)
    ds.attrs["sigma_reading"] = (
        f"control: continued from {baseline / key}.nc with its own <sigma>" if control else
        f"measured (reading b): <sigma> iterated to the steady flow's depth-averaged stress "
        f"within {tolerance:g}, from {baseline / key}.nc")
    write_dataset(ds, out / f"{key}.nc")
    return {"job": key, "row": job.row, "sigma_history": json.loads(ds.attrs["sigma_history"]),
            "converged": bool(converged), "new_runs": runs, "status": ds.attrs["status"],
            "wall_s": round(time.perf_counter() - t0, 1)}


def write_table(out: Path, keys: list[str], seeds: int) -> Path:
    from snowjax.catalogue import FULL
    from snowjax.io import read_dataset
    from snowjax.repro_table import seed_rows, table_row
    from snowjax.repro_table import write_table as write

    done = [k for k in keys if (out / f"{k}.nc").exists()]
    js = [job_of(k, seeds) for k in done]
    runs = [table_row(j, read_dataset(out / f"{j.key}.nc"), FULL) for j in js]
    write(seed_rows(runs, js), out, FULL, float("nan"), runs=runs)
    return out / "table.csv"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--scenarios", default="2,3,5,7")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--tolerance", type=float, default=0.05)
    ap.add_argument("--max-runs", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--control", action="store_true", help="run the control instead: each "
                    "baseline run continued as long, with its own <sigma>")
    ap.add_argument("--job", help=argparse.SUPPRESS)  # one job, in this process
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.job:
        print(json.dumps(one(a.baseline, a.out, a.job, a.seeds, a.tolerance, a.max_runs,
                             a.control)), flush=True)
        return
    keys = [f"scenario_{n}" + ("" if s == 0 else f"_seed{s}")
            for s in range(a.seeds) for n in a.scenarios.split(",")]
    todo = [k for k in keys if not (a.out / f"{k}.nc").exists()]
    t0 = time.perf_counter()

    free = queue.Queue()
    for core in sorted(os.sched_getaffinity(0))[: a.workers]:
        free.put(core)

    def work(key):
        core = free.get()  # a core no other job holds
        cmd = [sys.executable, __file__, "--baseline", str(a.baseline), "--out", str(a.out),
               "--seeds", str(a.seeds), "--tolerance", str(a.tolerance), "--max-runs",
               str(a.max_runs), "--job", key] + (["--control"] if a.control else [])
        env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1")
        try:
            p = subprocess.run(["taskset", "-c", str(core)] + cmd, env=env,
                               capture_output=True, text=True)
        finally:
            free.put(core)
        sys.stdout.write(p.stdout)
        if p.returncode:
            sys.stdout.write(f"{key}: FAILED (rc {p.returncode})\n{p.stderr[-2000:]}\n")
        sys.stdout.flush()

    with ThreadPoolExecutor(a.workers) as pool:
        list(pool.map(work, todo))
    path = write_table(a.out, keys, a.seeds)
    print(json.dumps({"study": "sigma_reading", "jobs": len(keys), "ran": len(todo),
                      "wall_s": round(time.perf_counter() - t0, 1), "table": str(path)}))


if __name__ == "__main__":
    main()
