"""A quick-tail twin on the fit's own path (session 36).

The truth is the plug of another packing (seed 1; the fit uses seed 0), made the way the
shipped tail start is (scenario 7 from V_ini = 10 m/s to steady state), then run at the truth's
parameters for the protocol's 20 s, and recorded 10 s. So the truth's flow has the history the
fit's members have: a plug moved to new parameters. Writes OUT_DIR/plug_seedN.nc and
OUT_DIR/truth.nc (a `snowjax run`-style file `snowjax fit` accepts); then run

    snowjax fit OUT_DIR/truth.nc --quick --quick-from tail --out OUT_DIR/fit.nc

    python docs/perf/2026-12-24s36_quick_tail_twin.py [--truth 25,0.04,0.30]
        [--out-dir out/qtail_twin]
"""

import argparse
import dataclasses
from pathlib import Path

ap = argparse.ArgumentParser()
ap.add_argument("--truth", default="25,0.04,0.30")
ap.add_argument("--seed", type=int, default=1)
ap.add_argument("--out-dir", type=Path, default=Path("out/qtail_twin"))
a = ap.parse_args()
eta_a, eta_f, mu_g = (float(v) for v in a.truth.split(","))
a.out_dir.mkdir(parents=True, exist_ok=True)

from inversion.quick_start import make_quick_start, quick_start_spec  # noqa: E402
from snowjax.io import read_result, warm_start_from_dataset  # noqa: E402
from snowjax.run import Done, run_to_file  # noqa: E402

plug_spec = quick_start_spec("tail", a.seed)  # `python -m inversion.quick_start --seed N`
plug = a.out_dir / f"plug_seed{a.seed}.nc"
try:
    make_quick_start(plug, progress=False, target="tail", seed=a.seed)
except Done:
    pass
ws = warm_start_from_dataset(read_result(plug, attrs=()), str(plug))
truth_spec = dataclasses.replace(plug_spec, eta_a=eta_a, eta_f=eta_f, ground_friction=mu_g,
                                 t_min=20.0, t_max=20.0, record_duration=10.0,
                                 name=f"quick tail twin truth ({a.truth}, seed {a.seed})")
truth = a.out_dir / "truth.nc"
try:
    res, ds = run_to_file(truth_spec, truth, progress=False, warm_start=ws)
except Done:
    ds = read_result(truth)
v = ds["velocity"].values
print(f"{truth}: truth {a.truth}, seed {a.seed}, from the plug at t = {ws.time:g} s; "
      f"velocity {float(v[1]):.3g} .. {float(max(x for x in v if x == x)):.3g} m/s, "
      f"status {ds.attrs['status']}")
