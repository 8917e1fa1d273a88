"""chi2 slices around a best fit, from one batched evaluation: which combinations of
(ln eta_a, ln eta_f, logit mu_g) a field profile fixes (issue 15 item 3).

Two slices of n x n members each, through the centre u*: (ln eta_a, ln eta_f) at the centre's
mu_g, and (ln eta_f, logit mu_g) at its eta_a, each coordinate u* +- span. All 2 n^2 members run
as one batch of :class:`inversion.fit.Evaluator` with the fit's own protocol (``snowjax fit``'s
settings; ``--quick``: the 0.96 m column from ``data/fit_quick_start.nc``, or for the tail
from ``data/fit_quick_tail_start.nc`` with the quick tail's protocol). Writes
``OUT.nc`` (the grids) and ``OUT.png`` (log10 chi2 contours, the centre marked) and ends with
one JSON line: per slice, the lowest chi2, where it lies, and the principal axes of a quadratic
fitted to the slice (the fixed combination and the free one, with their curvatures).

Usage::

    python benchmarks/identifiability.py front --quick --out docs/identifiability_front_quick
    python benchmarks/identifiability.py tail --fit docs/fits/tail_full.nc \
        --warm-from out/reproduce_s1/scenario_7.nc --spinup 20 --out ...

At full size every member starts from the cold start with 60 s of spin-up unless
``--warm-from`` gives a steady state of the same column (the fit's own warm start), from which
each member runs ``--spinup`` s (default: the fit's) before its average.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

SLICES = (("ln eta_a", "ln eta_f", (0, 1)), ("ln eta_f", "logit mu_g", (1, 2)))


def grid(u_star, n: int, span: float) -> np.ndarray:
    """Members [2 n^2, 3]: the two slices through ``u_star``, row-major per slice."""
    steps = np.linspace(-span, span, n)
    out = []
    for _, _, (a, b) in SLICES:
        for da in steps:
            for db in steps:
                u = np.array(u_star, float)
                u[a] += da
                u[b] += db
                out.append(u)
    return np.array(out)


def principal_axes(x, y, chi2):
    """Quadratic fit of chi2 over a slice (:func:`inversion.estimators.quadratic_hessian`):
    (eigenvalues, eigenvectors as columns) of its Hessian, the largest first (NaN where fewer
    than 6 finite points)."""
    from inversion.estimators import quadratic_hessian

    ok = np.isfinite(chi2)
    if ok.sum() < 6:
        return np.full(2, np.nan), np.full((2, 2), np.nan)
    _, _, h = quadratic_hessian(np.stack([x[ok], y[ok]], 1), chi2[ok])
    w, v = np.linalg.eigh(h)
    return w[::-1], v[:, ::-1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("profile", help="'front', 'tail' or a profile file")
    ap.add_argument("--out", type=Path, required=True, help="OUT.nc and OUT.png")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--fit", type=Path, help="centre on this fit file's best values")
    ap.add_argument("--center", help="eta_a,eta_f,mu_g (default: the quick start's: the "
                                     "full-size front fit's, or scenario 7's for the tail)")
    ap.add_argument("--n", type=int, default=5, help="points per axis (>= 3)")
    ap.add_argument("--span", type=float, default=1.5, help="half-width in u")
    ap.add_argument("--cpu-devices", type=int, default=2)
    ap.add_argument("--warm-from", type=Path, help="start every member from the final state "
                                                   "in this result file (full size)")
    ap.add_argument("--spinup", type=float, help="seconds before the average (default: the "
                                                 "fit protocol's)")
    ap.add_argument("--average", type=float, help="seconds of the average (default: the fit "
                                                  "protocol's)")
    a = ap.parse_args(argv)
    if a.warm_from is not None and a.quick:
        ap.error("--warm-from is for full size; --quick starts from the shipped steady flow "
                 "(data/fit_quick_start.nc, the tail's data/fit_quick_tail_start.nc)")
    if a.warm_from is not None and not a.warm_from.is_file():
        ap.error(f"--warm-from: no such file {a.warm_from}")
    if a.n < 3:
        ap.error(f"--n must be >= 3, got {a.n}")
    if not a.span > 0:
        ap.error(f"--span must be > 0, got {a.span}")
    from snowjax.cli import fit_settings, host_devices

    host_devices(a.cpu_devices)
    import xarray as xr

    from inversion.coordinates import to_physical, to_unconstrained
    from inversion.fit import Evaluator
    from inversion.profiles import load_target
    from inversion.quick_start import QUICK_START_PARAMETERS, quick_initial, target_for
    from snowjax.plot import plot_identifiability

    prof = load_target(a.profile)
    target = target_for(a.profile)
    base, spec = fit_settings(a.quick, target)
    for name in ("spinup", "average"):
        if getattr(a, name) is not None:
            try:
                spec = dataclasses.replace(spec, **{name: getattr(a, name)})
            except ValueError as e:
                ap.error(str(e))
    if a.fit is not None:
        with xr.open_dataset(a.fit) as f:
            centre = [float(f[k]) for k in ("eta_a", "eta_f", "mu_g")]
    elif a.center is not None:
        centre = [float(v) for v in a.center.split(",")]
    else:
        centre = list(QUICK_START_PARAMETERS[target])
    u_star = to_unconstrained(np.array(centre), spec.mu_bounds)
    members = grid(u_star, a.n, a.span)
    ev = Evaluator(prof, base, spec)
    initial = quick_initial(target) if a.quick else None
    if a.warm_from is not None:
        from snowjax.io import read_result, warm_start_from_dataset

        initial = warm_start_from_dataset(read_result(a.warm_from, attrs=()), str(a.warm_from))
    states = None if initial is None else ev.warm_states(initial, len(members))
    transient = spec.spinup
    t0 = time.perf_counter()
    chi2, _, _, err = ev(members, states, transient)
    wall = time.perf_counter() - t0
    n2 = a.n * a.n
    steps = np.linspace(-a.span, a.span, a.n)
    ds = xr.Dataset(attrs=dict(profile=prof.name or a.profile, quick=int(a.quick),
                               centre_eta_a=centre[0], centre_eta_f=centre[1],
                               centre_mu_g=centre[2], wall_time_s=wall,
                               warm_from=str(a.warm_from or ""), spinup_s=spec.spinup,
                               average_s=spec.average,
                               mu_bounds=json.dumps(list(spec.mu_bounds))))
    summary = {}
    for k, (xa, ya, (i, j)) in enumerate(SLICES):
        c = chi2[k * n2:(k + 1) * n2].reshape(a.n, a.n)
        name = f"slice{k}"
        ds[f"{name}_chi2"] = ((f"{name}_x", f"{name}_y"), c,
                              {"long_name": f"chi2 over ({xa}, {ya})"})
        ds[f"{name}_error"] = ((f"{name}_x", f"{name}_y"), err[k * n2:(k + 1) * n2].reshape(
            a.n, a.n))
        ds = ds.assign_coords({f"{name}_x": u_star[i] + steps, f"{name}_y": u_star[j] + steps})
        xx, yy = np.meshgrid(steps, steps, indexing="ij")
        w, v = principal_axes(xx.ravel(), yy.ravel(), c.ravel())
        best = np.unravel_index(np.nanargmin(c), c.shape) if np.isfinite(c).any() else None
        summary[f"{xa} x {ya}"] = dict(
            chi2_min=None if best is None else round(float(c[best]), 4),
            at=None if best is None else [round(float(u_star[i] + steps[best[0]]), 3),
                                          round(float(u_star[j] + steps[best[1]]), 3)],
            chi2_centre=round(float(c[a.n // 2, a.n // 2]), 4),
            curvatures=[round(float(x), 4) for x in w],
            axes=[[round(float(x), 3) for x in v[:, m]] for m in range(2)],
            failed=int(np.sum(err[k * n2:(k + 1) * n2] != 0)))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    ds.to_netcdf(a.out.with_suffix(".nc"))
    plot_identifiability(ds, a.out.with_suffix(".png"))
    print(json.dumps({"identifiability": summary, "centre": centre,
                      "centre_theta": to_physical(u_star, spec.mu_bounds).round(4).tolist(),
                      "members": int(len(members)), "wall_s": round(wall, 1)}))


if __name__ == "__main__":
    main()
