"""Which documented model choice moves a scenario: one run per variant, same column and times.

    python benchmarks/sensitivity.py [--scenario 3] [--length 0.96] [--height 2.5] [--t 20]
        [--variants baseline,dt,dp_mode1,kappa1,sigma2,sigma_half,seed1,ground_ball]

Issue 5 asks, for each disagreement with the paper, to investigate the time step, the damping
mode, the <sigma> definition, kappa and the packing. Each variant changes exactly one of them
from snowjax's defaults (nothing is tuned; every knob is a documented parameter):

* ``dt``: dt = 5e-5 s instead of 1e-4 s;
* ``dp_mode1``: PFC dashpot mode 1 (no total tension in the normal dashpot, shear dashpot always
  on) instead of mode 2;
* ``kappa1``: k_n / k_s = 1 instead of 0.5 (contacts and bonds);
* ``sigma2`` / ``sigma_half``: <sigma> twice / half the set-up's lithostatic depth average, i.e.
  (eta_a, eta_f) both halved / doubled (F_a = <sigma> A / eta_a, sigma_b = <sigma> / eta_f);
* ``seed1``: another packing;
* ``ground_ball``: the ground-contact dashpot uses the ball's mass instead of the harmonic mean.

Each runs the scenario's start for ``--t`` seconds of flow and records 2 s (not steady: the
figures compare variants at equal time, not with the paper's steady values). Prints a table of
mean velocity, slip and surface velocity, shape and bond fraction per variant, and one JSON
line per variant.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

VARIANTS = ("baseline", "dt", "dp_mode1", "kappa1", "sigma2", "sigma_half", "seed1",
            "ground_ball")


def variant_spec(base, name: str):
    cfg, p = base.config, base.params
    if name == "baseline":
        return base
    if name == "dt":
        return dataclasses.replace(base, config=cfg.replace(dt=cfg.dt / 2))
    if name == "dp_mode1":
        return dataclasses.replace(base, config=cfg.replace(dp_mode=1))
    if name == "kappa1":
        return dataclasses.replace(base, params=p._replace(stiffness_ratio=1.0))
    if name == "sigma2":
        return dataclasses.replace(base, eta_a=base.eta_a / 2, eta_f=base.eta_f / 2)
    if name == "sigma_half":
        return dataclasses.replace(base, eta_a=base.eta_a * 2, eta_f=base.eta_f * 2)
    if name == "seed1":
        return dataclasses.replace(base, seed=base.seed + 1)
    if name == "ground_ball":
        return dataclasses.replace(base, config=cfg.replace(ground_damping_mass="ball"))
    raise SystemExit(f"unknown variant {name!r}; allowed: {', '.join(VARIANTS)}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=int, default=3)
    ap.add_argument("--length", type=float, default=0.96)
    ap.add_argument("--height", type=float, default=2.5)
    ap.add_argument("--t", type=float, default=20.0, help="seconds of flow before recording")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    a = ap.parse_args(argv)
    from snowjax import analysis as A
    from snowjax import reproduce as R
    from snowjax.io import result_to_dataset
    from snowjax.run import run
    from snowjax.scenarios import SCENARIOS

    job = {j.key: j for j in R.jobs(R.FULL)}[f"scenario_{a.scenario}"]
    sc = SCENARIOS[a.scenario]
    base = dataclasses.replace(
        job.spec, config=job.spec.config.replace(length=a.length, height=a.height),
        t_min=a.t, t_max=a.t, record_duration=2.0, steady_window=2.0,
        name=f"scenario {a.scenario} sensitivity")
    print(f"scenario {a.scenario} (eta_f {sc.eta_f}, eta_a {sc.eta_a}, mu_g "
          f"{sc.ground_friction}); paper: {sc.paper.shape}, slip {sc.paper.slip_velocity}, "
          f"surface {sc.paper.surface_velocity} m/s; column {a.length} x {a.height} m, "
          f"{a.t:g} s + 2 s")
    print(f"{'variant':12s} {'mean':>6s} {'slip':>6s} {'surf':>6s} {'shape':>10s} "
          f"{'bonds':>6s} {'wall':>6s}")
    for name in a.variants.split(","):
        spec = variant_spec(base, name.strip())
        t0 = time.perf_counter()
        try:
            ds = result_to_dataset(run(spec, progress=False))
        except Exception as e:  # noqa: BLE001 - a failed variant is reported, the rest go on
            print(f"{name:12s} failed: {e}", flush=True)
            print(json.dumps({"benchmark": "sensitivity", "scenario": a.scenario,
                              "variant": name, "error": str(e)}), flush=True)
            continue
        m = A.profile_metrics(ds["height"].values, ds["velocity"].values,
                              ds.attrs["flow_height_m"], ds["bond_fraction"].values,
                              ds["density"].values)
        vm = A.recording_mean_velocity(ds)
        wall = time.perf_counter() - t0
        print(f"{name:12s} {vm:6.2f} {m.slip_velocity:6.2f} {m.surface_velocity:6.2f} "
              f"{m.shape:>10s} {m.bond_fraction:6.2f} {wall:6.0f}", flush=True)
        print(json.dumps({
            "benchmark": "sensitivity", "scenario": a.scenario, "variant": name,
            "length": a.length, "height": a.height, "t": a.t, "mean_velocity": round(vm, 3),
            "slip_velocity": round(m.slip_velocity, 3),
            "surface_velocity": round(m.surface_velocity, 3), "shape": m.shape,
            "bond_fraction": round(m.bond_fraction, 3), "wall_s": round(wall, 1)}), flush=True)


if __name__ == "__main__":
    main()
