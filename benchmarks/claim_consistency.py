"""Do repeated fits agree with each other's claims? Each fit's best point on every fit's
constrained directions.

    python benchmarks/claim_consistency.py FIT_A.nc FIT_B.nc [FIT_C.nc ...]

For every fit j and each of its constrained directions c . u = value +- std
(:func:`inversion.directions.constrained_directions`), prints where every fit i's best point
u*_i lies, in stds of j's claim: (c . u*_i - value_j) / std_j. Fits of one protocol at other
noise seeds (``snowjax fit --noise-seed``) are repeated draws of the method, so a claim whose
std is honest holds the others' best points within about 2 of its stds; a claim that does not
is too narrow for the method's own scatter. Ends with one JSON line:
``{"claims": [{"fit": ..., "direction": "...", "z": [...]}], "worst_abs_z": ...}``.
"""

from __future__ import annotations

import argparse
import json


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fits", nargs="+", help="fit files (snowjax fit --out)")
    a = ap.parse_args(argv)
    if len(a.fits) < 2:
        ap.error("give at least two fit files")
    import numpy as np
    import xarray as xr

    from inversion.coordinates import to_unconstrained
    from inversion.directions import constrained_directions

    best, claims = [], []
    for path in a.fits:
        with xr.open_dataset(path) as ds:
            mu_bounds = tuple(json.loads(ds.attrs["snowjax_fit"])["mu_bounds"])
            theta = np.array([float(ds[n]) for n in ("eta_a", "eta_f", "mu_g")])
            best.append(to_unconstrained(theta, mu_bounds))
            claims.append(constrained_directions(ds))
            print(f"{path}: best eta_a {theta[0]:.3g}, eta_f {theta[1]:.3g}, mu_g "
                  f"{theta[2]:.3g}; {len(claims[-1])} claimed direction(s)")
    rows = []
    for j, path in enumerate(a.fits):
        for d in claims[j]:
            z = [float((d.coefficients @ u - d.value) / d.std) for u in best]
            rows.append({"fit": path, "direction": d.words(),
                         "z": [round(v, 2) for v in z]})
            print(f"{path}: {d.words()}: the best points at " +
                  ", ".join(f"{v:+.2f}" for v in z) + " std")
    others = [abs(v) for r in rows for i, v in enumerate(r["z"]) if a.fits[i] != r["fit"]]
    worst = max(others) if others else None
    print(json.dumps({"claims": rows, "fits": a.fits, "worst_abs_z": worst}))


if __name__ == "__main__":
    main()
