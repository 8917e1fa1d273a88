"""The CI-size fit twins of tests/test_fit.py on other realizations: packing seed and kernel.

    python benchmarks/twin_seeds.py --kernel xla --seed 1

Runs the fixture of ``tests/test_fit.py`` (the three-parameter twin, then the mu_g-only twin
on the same synthetic profile) with ``--seed`` and ``Config.step_kernel = --kernel``, and
checks the tests' claims: for the three-parameter twin, the truth within 2 reported std and 2
posterior std, within 3 std along each constrained Fisher mode, and covered by every
constrained direction; for the mu_g twin, 0 < std < 0.1 and the truth within 2 std. Prints
one JSON line. About 5 minutes on one core. The tests themselves run seed 0 on the XLA step.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

TRUTH = (1.0, 1.0, 0.25)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kernel", choices=("auto", "native", "xla"), default="xla")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)

    from inversion.directions import constrained_directions
    from inversion.fit import fit, to_unconstrained
    from inversion.twin import synthetic_profile
    from snowjax.cli import small_fit_settings
    from snowjax.setup import build_column

    t0 = time.perf_counter()
    base, spec = small_fit_settings()
    base = dataclasses.replace(base, seed=a.seed, config=base.config.replace(
        dtype="float32", step_kernel=a.kernel))
    spec = dataclasses.replace(spec, starts=((0.5, 2.0, 0.55), (2.0, 0.5, 0.4)), floor_m_s=0.1,
                               max_iter=4, patience=3, pairs=2)
    column = build_column(base.config, base.seed)
    profile = synthetic_profile(base, TRUTH, spec, column=column)
    ds = fit(profile, base, spec, column=column)
    out: dict = {"kernel": a.kernel, "seed": a.seed}
    ok = []
    for k, name in enumerate(("eta_a", "eta_f", "mu_g")):
        est, std = float(ds[name]), float(ds[f"{name}_std"])
        post = float(ds[f"{name}_posterior_std"])
        out[name] = {"estimate": round(est, 4), "std": std, "posterior_std": round(post, 4)}
        ok += [abs(est - TRUTH[k]) <= 2 * std, abs(est - TRUTH[k]) <= 2 * post]
    w, v = ds["fisher_eigenvalues"].values, ds["fisher_eigenvectors"].values
    best = np.array([float(ds[n]) for n in ("eta_a", "eta_f", "mu_g")])
    bounds = tuple(json.loads(ds.attrs["snowjax_fit"])["mu_bounds"])
    du = to_unconstrained(np.array(TRUTH), bounds) - to_unconstrained(best, bounds)
    ok += [abs(float(v[:, m] @ du)) <= 3.0 / math.sqrt(w[m])
           for m in np.flatnonzero(np.isfinite(w) & (w > 0))]
    u_truth = to_unconstrained(np.array(TRUTH), bounds)
    ok += [bool(d.covers(u_truth)) for d in constrained_directions(ds)]
    out["twin_pass"] = bool(all(ok))
    spec1 = dataclasses.replace(spec, free=("mu_g",), starts=((1.0, 1.0, 0.4), (1.0, 1.0, 0.15)),
                                max_iter=6, pairs=3)
    ds1 = fit(profile, base, spec1, column=column)
    est, std = float(ds1["mu_g"]), float(ds1["mu_g_std"])
    out["mu_twin"] = {"estimate": round(est, 4), "std": round(std, 4)}
    out["mu_twin_pass"] = bool(0 < std < 0.1 and abs(est - TRUTH[2]) <= 2 * std)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
