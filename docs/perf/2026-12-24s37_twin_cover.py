"""Where a twin's truth lies on its fit's claims (session 37).

    python docs/perf/2026-12-24s37_twin_cover.py FIT.nc ETA_A,ETA_F,MU_G

Prints, for each constrained direction c . u = value +- std, the truth's projection and its
distance in stds; for each slice bound, whether the truth satisfies it; and each parameter's
prior-box 95 % interval with whether it holds the truth.
"""

import json
import sys

import numpy as np
import xarray as xr

from inversion.coordinates import to_unconstrained
from inversion.directions import constrained_directions, slice_bounds

ds = xr.open_dataset(sys.argv[1])
truth = np.array([float(v) for v in sys.argv[2].split(",")])
mu_bounds = tuple(json.loads(ds.attrs["snowjax_fit"])["mu_bounds"])
u = to_unconstrained(truth, mu_bounds)
print(f"{sys.argv[1]}: packing term {ds.attrs.get('packing_term', 'absent')}")
for d in constrained_directions(ds):
    x = float(d.coefficients @ u)
    print(f"  claim {d.words()}: truth {x:.3g}, {(x - d.value) / d.std:+.2f} std")
for b in slice_bounds(ds):
    print(f"  bound {b.words()}: truth {float(b.coefficients @ u):.3g}, holds {b.holds(u)}")
for k, name in enumerate(("eta_a", "eta_f", "mu_g")):
    lo, hi = float(ds[f"{name}_posterior_lo"]), float(ds[f"{name}_posterior_hi"])
    print(f"  {name}: {float(ds[name]):.3g}, 95 % in {lo:.3g} .. {hi:.3g}, truth {truth[k]:g}"
          f" inside {lo <= truth[k] <= hi}")
