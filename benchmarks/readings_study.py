"""The readings x scenarios study of issue 17: full-size scenarios under each reading of the
paper's unstated choices, several packing seeds each, as one work queue over pinned workers.

Every task is one ``snowjax reproduce --out OUT/<reading> --only <job> --seeds S --set ...``
process pinned to one core (``taskset``), so the study resumes where it stopped: a job whose
``.nc`` holds a finished run is skipped, and an interrupted one resumes from its checkpoint.
When the queue is empty, each reading's ``table.csv`` is rebuilt, and ``OUT/readings.md`` /
``readings.csv`` score every reading against the paper (:mod:`snowjax.readings`). The last
line is one JSON object with the scores.

Usage::

    python benchmarks/readings_study.py --out docs/readings --readings baseline,a,c0 \
        --scenarios 1,2,3,5,7 --seeds 3 --workers 2
    python benchmarks/readings_study.py --out docs/readings --summary-only

``--kernel`` (default auto) sets ``Config.step_kernel`` of every run.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

from snowjax.readings import LOOP_READINGS, READINGS, parse_settings, score_readings

SNOWJAX = [str(Path(sys.executable).with_name("snowjax"))]


def tasks(readings, scenarios, seeds):
    """(reading, job key) in run order: reading by reading, then seed by seed, so a study cut
    short holds whole readings and whole seeds."""
    return [(r, f"scenario_{n}" + ("" if s == 0 else f"_seed{s}"))
            for r in readings for s in range(seeds) for n in scenarios]


def command(out: Path, reading: str, key: str, seeds: int, quick: bool = False,
            kernel: str = "auto") -> list[str]:
    sets = [a for kv in READINGS[reading] + (f"step_kernel={kernel}",) for a in ("--set", kv)]
    return SNOWJAX + ["reproduce", "--out", str(out / reading), "--only", key,
                      "--seeds", str(seeds), "--no-progress"] + sets + (
                          ["--quick"] if quick else [])


def _finished(path: Path) -> bool:
    """Whether ``path`` holds a finished run (an interrupted one is resumed by its process)."""
    if not path.exists():
        return False
    from snowjax.io import read_dataset

    try:
        return read_dataset(path).attrs.get("status") in ("complete", "not-steady")
    except Exception:  # noqa: BLE001 - an unreadable file is redone
        return False


def run_queue(out: Path, todo, seeds: int, workers: int, quick: bool = False,
              kernel: str = "auto") -> list[dict]:
    """Run ``todo`` on ``workers`` threads, each driving processes pinned to its own core."""
    q: queue.Queue = queue.Queue()
    for reading, key in todo:  # checked here, on one thread: netCDF reads are not thread-safe
        if not _finished(out / reading / f"{key}.nc"):
            q.put((reading, key))
    done: list[dict] = []
    lock = threading.Lock()
    pin = shutil.which("taskset")

    def worker(core: int):
        while True:
            try:
                reading, key = q.get_nowait()
            except queue.Empty:
                return
            (out / reading / "logs").mkdir(parents=True, exist_ok=True)
            # a seed-0 key selects every seed of its row, so seed 0 runs with --seeds 1
            cmd = command(out, reading, key, 1 if "_seed" not in key else seeds, quick, kernel)
            if pin:
                cmd = [pin, "-c", str(core)] + cmd
            t0 = time.perf_counter()
            with open(out / reading / "logs" / f"{key}.log", "w") as log:
                rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
            wall = time.perf_counter() - t0
            with lock:
                done.append(dict(reading=reading, job=key, rc=rc, wall_s=round(wall, 1),
                                 core=core, kernel=kernel))
                print(f"{time.strftime('%H:%M:%S')} core {core}: {reading} {key} rc={rc} "
                      f"{wall:.0f} s ({len(done)} run, {q.qsize()} queued)", flush=True)

    threads = [threading.Thread(target=worker, args=(c,)) for c in range(workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return done


def rebuild_tables(out: Path, readings, seeds: int, quick: bool = False):
    """Each reading's table.csv / table.md / table_seeds.csv from the files on disk; nothing is
    run (a missing seed is a "not run" row, counted in the row's status)."""
    from snowjax.catalogue import FULL, QUICK, jobs, with_reading
    from snowjax.io import read_dataset
    from snowjax.repro_table import failed_row, seed_rows, table_row, write_table
    from snowjax.reproduce import job_done

    for r in readings:
        keys = sorted(p.stem for p in (out / r).glob("scenario_*.nc"))
        if not keys:
            continue
        # every seed on disk, also those of an earlier invocation with more seeds
        found = max(int(k.rsplit("_seed", 1)[1]) + 1 if "_seed" in k else 1 for k in keys)
        mode = with_reading(QUICK if quick else FULL, *parse_settings(list(READINGS[r])))
        todo = jobs(mode, max(seeds, found))
        runs, sim_wall = [], 0.0
        for job in todo:
            path = out / r / f"{job.key}.nc"
            if job_done(path, job):
                ds = read_dataset(path)
                sim_wall += float(ds.attrs.get("wall_time_s", 0.0))
                runs.append(table_row(job, ds, mode))
            else:
                runs.append(failed_row(job, None, mode))
        write_table(seed_rows(runs, todo), out / r, mode, 0.0, sim_wall, runs=runs)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--readings", default="baseline,a,c0",
                    help=f"comma-separated, from {sorted(READINGS)}")
    ap.add_argument("--scenarios", default="1,2,3,4,5,6,7")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--summary-only", action="store_true")
    ap.add_argument("--quick", action="store_true", help="the small column (a check of the study)")
    ap.add_argument("--kernel", choices=("auto", "native", "xla"), default="auto",
                    help="Config.step_kernel of every run (a result of either kernel is the same "
                         "run, so a study resumes across kernels)")
    a = ap.parse_args(argv)
    readings = [r for r in a.readings.split(",") if r]
    unknown = sorted(set(readings) - set(READINGS) - set(LOOP_READINGS))
    if unknown:
        ap.error(f"unknown reading(s) {unknown}; allowed: {sorted(READINGS)} and, with "
                 f"--summary-only, {sorted(LOOP_READINGS)}")
    loops = sorted(set(readings) & set(LOOP_READINGS))
    if loops and not a.summary_only:
        ap.error(f"reading(s) {loops} run with their own study ({LOOP_READINGS[loops[0]]}); "
                 "score them with --summary-only")
    scenarios = [int(n) for n in a.scenarios.split(",")]
    if not set(scenarios) <= set(range(1, 8)):
        ap.error(f"scenarios must be in 1..7, got {scenarios}")
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    done = [] if a.summary_only else run_queue(a.out, tasks(readings, scenarios, a.seeds),
                                               a.seeds, a.workers, a.quick, a.kernel)
    wall = time.perf_counter() - t0
    if done:
        with open(a.out / "runs.jsonl", "a") as f:
            for d in done:
                f.write(json.dumps(d) + "\n")
    rebuild_tables(a.out, [r for r in readings if r in READINGS], a.seeds, a.quick)
    scores = score_readings(a.out, readings)
    print(json.dumps({"study": "readings", "wall_s": round(wall, 1), "runs": len(done),
                      "scores": scores}))


if __name__ == "__main__":
    main()
