"""Is PFC's automatic time step stable here, and does it change the flow?

    python benchmarks/pfc_time_step.py [--scenarios 1,7,3] [--length 0.96 --height 2.5]
        [--flow 5] [--record 1]

Each scenario (its eta, mu_g and start; seed 0, fp32) runs ``--flow`` s and records ``--record``
s, once with ``Config(time_step="fixed")`` (dt = 1e-4 s) and once with ``"pfc-auto"``
(:func:`snowjax.stability.pfc_time_step`). One JSON line per run: status (a failure is a NaN or
a runaway overlap), steps, mean velocity over the recording, kinetic energy and bond count at
the end, wall time. Results: docs/MODEL.md, section 7.
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="1,7,3")
    ap.add_argument("--length", type=float, default=0.96)
    ap.add_argument("--height", type=float, default=2.5)
    ap.add_argument("--flow", type=float, default=5.0, help="s before the recording")
    ap.add_argument("--record", type=float, default=1.0, help="s recorded")
    a = ap.parse_args(argv)
    from snowjax.analysis import recording_mean_velocity
    from snowjax.io import result_to_dataset
    from snowjax.params import Config
    from snowjax.rollout import SimulationError
    from snowjax.run import RunSpec, run
    from snowjax.scenarios import get_scenario

    for n in (int(x) for x in a.scenarios.split(",")):
        sc = get_scenario(n)
        for ts in ("fixed", "pfc-auto"):
            cfg = Config(length=a.length, height=a.height, time_step=ts)
            spec = RunSpec(eta_a=sc.eta_a, eta_f=sc.eta_f, ground_friction=sc.ground_friction,
                           start=sc.start, config=cfg, t_min=a.flow, t_max=a.flow,
                           record_duration=a.record, steady_window=a.record)
            t0 = time.perf_counter()
            line = dict(scenario=n, time_step=ts, dt=cfg.dt)
            try:
                r = run(spec, progress=False)
                ds = result_to_dataset(r)
                line.update(status=r.status, steps=int(r.steps),
                            mean_velocity=float(recording_mean_velocity(ds)),
                            kinetic_energy_end=float(r.kinetic_energy[-1]),
                            bonds_end=float(ds["bond_count"].values[-1]))
            except SimulationError as e:
                line.update(status="failed", error=str(e))
            line["wall_s"] = round(time.perf_counter() - t0, 1)
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
