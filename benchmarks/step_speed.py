"""Microseconds per step for scenario 1's and scenario 7's full-size systems (one simulation).

    python benchmarks/step_speed.py [--dtype float32] [--repeats 5] [--steps 1000] [--no-lammps]
        [--pin CORE]

Method: pack the paper's column (about 1300 disks + 40 ground disks), start the scenario's flow
and run a warm-up (compilation plus ``--warmup`` s of flow, so that contacts, rebuilds and bonds
are active), then time ``--repeats`` compiled chunks of ``--steps`` steps each and report the
median. Scenario 7 starts with the column bonded (everything bonded), so the bond law is
exercised on every contact. Rebuilds happen inside the timed chunks whenever the neighbour
criterion asks for them; their count is reported. Peak memory is the process's maximum resident
set size. The peer, LAMMPS on the same system (``benchmarks/peers/lammps_speed.sh``, 1 and 2 MPI
ranks), is measured in the same run after snowjax when ``lmp`` is installed (null otherwise).
``--pin CORE`` runs snowjax on that one core (as ``taskset -c CORE``; LAMMPS is not pinned).
On the 2-core machine of docs/PERFORMANCE.md unpinned figures of the same code flip between two
levels ~40 % apart, from run to run and chunk to chunk; pinned ones repeat within a few per
cent, so compare changes pinned. The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def prepared_runner(scenario: int, dtype: str, steps: int, warmup: float, seed: int,
                    skin: float | None = None, kernel: str = "auto", **config):
    """(Runner after ``warmup`` s of flow, its column, compile time [s]) of one scenario
    (``config``: other :class:`snowjax.params.Config` fields)."""
    from snowjax.params import Config
    from snowjax.rollout import Runner
    from snowjax.rules import make_rule
    from snowjax.run import RunSpec, make_params
    from snowjax.scenarios import get_scenario
    from snowjax.setup import bond_all_contacts, build_column, initial_velocity
    from snowjax.step import simulator

    sc = get_scenario(scenario)
    cfg = Config(dtype=dtype, step_kernel=kernel, **config)
    cfg = cfg if skin is None else cfg.replace(skin=skin)
    start = sc.start._replace(bonded=True) if scenario == 7 else sc.start
    spec = RunSpec(eta_a=sc.eta_a, eta_f=sc.eta_f, ground_friction=sc.ground_friction,
                   start=start, config=cfg)
    col = build_column(cfg, seed)
    mass = float(jnp.sum(jnp.where(col.system.mobile, col.system.mass, 0.0)))
    params, _ = make_params(spec, mass)
    rule = make_rule("exact")
    sim = simulator(col.system, cfg, rule)
    vel = initial_velocity(col.position, np.asarray(col.system.mobile), start, cfg)
    st = sim.init_fn(col.position, vel)
    if start.bonded:
        st = bond_all_contacts(st, col.system, cfg.length)
    runner = Runner(sim, params.astype(jnp.dtype(dtype)), st, chunk_steps=steps)
    t0 = time.perf_counter()
    runner.run_chunk()
    compile_s = time.perf_counter() - t0
    while runner.time < warmup:
        runner.run_chunk()
    return runner, col, compile_s


def bench(scenario: int, dtype: str, repeats: int, steps: int, warmup: float, seed: int,
          skin: float | None = None, kernel: str = "auto", **config):
    from snowjax.step import step_kernel

    runner, col, compile_s = prepared_runner(scenario, dtype, steps, warmup, seed, skin, kernel,
                                             **config)
    times, rebuilds = [], []
    for _ in range(repeats):
        r0 = int(runner.state.rebuilds)
        t0 = time.perf_counter()
        obs = runner.run_chunk()
        jax.block_until_ready(runner.state.position)
        times.append(time.perf_counter() - t0)
        rebuilds.append(int(runner.state.rebuilds) - r0)
    n = int(col.system.radius.shape[0])
    us = statistics.median(times) / steps * 1e6
    return {
        "scenario": scenario,
        "us_per_step": round(us, 2),
        "us_per_step_runs": [round(t / steps * 1e6, 2) for t in times],
        "particle_steps_per_s": round(n / (us * 1e-6)),
        "particles": n,
        "flowing": int(np.sum(np.asarray(col.system.mobile))),
        "pair_capacity": int(runner.state.neighbors.idx.shape[1]),
        "row_capacity": runner.state.neighbors.row_capacity,
        "reverse_capacity": runner.state.neighbors.reverse_capacity,
        "rebuilds_per_1000_steps": round(1000 * statistics.median(rebuilds) / steps, 1),
        "bonds": obs.bonds,
        "contacts": obs.contacts,
        "compile_s": round(compile_s, 2),
        "kernel": step_kernel(runner.engine.sim.config, runner.engine.sim.rule),
        "ground_skin": runner.engine.sim.builder.ground_skin,
    }


PEER = Path(__file__).resolve().parent / "peers" / "lammps_speed.sh"


def lammps(steps: int, cores=None) -> dict:
    """LAMMPS's us/step on 1 and 2 ranks from the peer script (nulls without ``lmp``);
    ``cores``: the CPU cores it may use (default: this process's)."""
    none = {"lammps_1rank_us_per_step": None, "lammps_2rank_us_per_step": None}
    script = Path(os.environ.get("SNOWJAX_LAMMPS_SPEED", PEER))
    if shutil.which("lmp") is None or not script.exists():
        print("LAMMPS peer not measured: lmp or the peer script is missing "
              "(apt-get install -y lammps openmpi-bin python3-numpy)", file=sys.stderr)
        return none
    free = None if cores is None else (lambda: os.sched_setaffinity(0, cores))
    out = subprocess.run(["bash", str(script), str(steps)], capture_output=True, text=True,
                         preexec_fn=free)
    lines = [x for x in out.stdout.splitlines() if x.startswith("{")]
    if out.returncode != 0 or not lines:
        print(f"LAMMPS peer failed: {out.stderr[-500:]}", file=sys.stderr)
        return none
    return json.loads(lines[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--warmup", type=float, default=0.5, help="seconds of flow before timing")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenarios", default="1,7")
    ap.add_argument("--no-lammps", action="store_true", help="skip the peer")
    ap.add_argument("--skin", type=float, default=None, help="Config.skin [m] (default: 0.024)")
    ap.add_argument("--ground-skin", default=None, metavar="M",
                    help="Config.ground_skin [m], or 'none' (the skin; default: Config's, 0.048)")
    ap.add_argument("--lammps-steps", type=int, default=20000)
    ap.add_argument("--kernel", default="auto", choices=["auto", "native", "xla"],
                    help="Config.step_kernel (default auto: native where it builds)")
    ap.add_argument("--pin", type=int, default=None, metavar="CORE",
                    help="run on this one CPU core (before JAX starts its threads)")
    a = ap.parse_args(argv)
    cores = sorted(os.sched_getaffinity(0))
    if a.pin is not None:
        if a.pin not in cores:
            ap.error(f"--pin {a.pin}: this process may run on cores {cores}")
        os.sched_setaffinity(0, {a.pin})
    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    config = {}
    if a.ground_skin is not None:
        config["ground_skin"] = None if a.ground_skin.lower() == "none" else float(a.ground_skin)
    results = []
    for s in (int(x) for x in a.scenarios.split(",")):
        r = bench(s, a.dtype, a.repeats, a.steps, a.warmup, a.seed, a.skin, a.kernel, **config)
        print(f"scenario {s}: {r['us_per_step']} us/step (median of {a.repeats} x {a.steps} "
              f"steps), {r['rebuilds_per_1000_steps']} rebuilds/1000 steps, "
              f"{r['bonds']:.0f} bonds, K = {r['row_capacity']}", file=sys.stderr)
        results.append(r)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peer = {"lammps_1rank_us_per_step": None, "lammps_2rank_us_per_step": None}
    if not a.no_lammps:
        peer = lammps(a.lammps_steps, cores)
    first = results[0]
    l1, l2 = peer.get("lammps_1rank_us_per_step"), peer.get("lammps_2rank_us_per_step")
    line = {
        "us_per_step": first["us_per_step"],
        "particles": first["particles"],
        "dtype": a.dtype,
        "particle_steps_per_s": first["particle_steps_per_s"],
        "peak_memory_mb": round(peak_mb, 1),
        "lammps_1rank_us_per_step": l1,
        "lammps_2rank_us_per_step": l2,
        # the older names of the same two figures (measured now, no longer copied from MODEL.md)
        "lammps_1core_us_per_step": l1,
        "lammps_2core_us_per_step": l2,
        "speedup_vs_lammps_1rank": round(l1 / first["us_per_step"], 3) if l1 else None,
        "speedup_vs_lammps_2core": round(l2 / first["us_per_step"], 3) if l2 else None,
        "lammps_runs": {k: peer[k] for k in ("runs_1rank", "runs_2rank") if k in peer},
        "cpu_devices": len(jax.devices()),
        "pinned_core": a.pin,
        "scenarios": results,
    }
    print(json.dumps(line))


if __name__ == "__main__":
    main()
