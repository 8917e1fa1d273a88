"""Bias and variance of the fit's gradient estimator on the simulator (not an analytic toy).

    python benchmarks/estimator_bias_variance.py [--profile front] [--repeats 8] [--pairs 3]
        [--fd-draws 16] [--fd-step 0.3] [--at 1,1,0.5]

At one point u0 (``--at``, physical eta_a, eta_f, mu_g) of the quick fit's protocol
(``snowjax.cli.fit_settings(quick=True)``: 0.96 m x 0.8 m column, 2 s spin-up, 0.5 s average,
smoothing s = 0.6 in u = (ln eta_a, ln eta_f, logit mu_g)), against ``--profile``:

* the estimator as the fit uses it: ``--repeats`` independent antithetic estimates
  (:func:`inversion.fit.antithetic_gradient`), each from ``--pairs`` pairs u0 +- s eps;
  their mean, their observed scatter (standard deviation over repeats) and the mean of the
  ``grad_std`` each estimate reports (the fit records it per iteration: is it honest?);
* a reference: the central finite difference of the smoothed objective along each axis,
  dF_i = mean_k [J(u0 + h e_i + s eps_k) - J(u0 - h e_i + s eps_k)] / (2 h), with common draws
  eps_k (``--fd-draws``, independent of the estimator's), and its standard error over k.

The estimator is unbiased for the gradient of the smoothed objective by construction, so
z_i = (mean estimate - FD) / sqrt(se_mean^2 + se_FD^2) should be O(1); the FD has its own
O(h^2) bias from the curvature of the smoothed objective. Every member (repeats x 2 pairs +
3 axes x 2 x draws) runs in one batch; ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import time

import numpy as np

NAMES = ("eta_a", "eta_f", "mu_g")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="front")
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--fd-draws", type=int, default=16)
    ap.add_argument("--fd-step", type=float, default=0.3, help="h, in u units")
    ap.add_argument("--at", default="1,1,0.5", help="eta_a,eta_f,mu_g")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cpu-devices", type=int, default=2)
    a = ap.parse_args(argv)

    from snowjax.cli import host_devices

    host_devices(a.cpu_devices)  # before JAX's backend starts
    from inversion.fit import Evaluator, antithetic_gradient, to_unconstrained
    from inversion.profiles import DEFAULT_PROFILES, load_default, load_profile
    from snowjax.cli import fit_settings

    profile = (load_default(a.profile) if a.profile in DEFAULT_PROFILES
               else load_profile(a.profile))
    base, spec = fit_settings(quick=True)
    s, h = spec.smoothing, float(a.fd_step)
    u0 = to_unconstrained(np.array([[float(x) for x in a.at.split(",")]]), spec.mu_bounds)[0]
    rng = np.random.default_rng(a.seed)
    eps = rng.standard_normal((a.repeats, a.pairs, 3))
    draws = rng.standard_normal((a.fd_draws, 3))
    est = np.concatenate([(u0 + s * eps).reshape(-1, 3), (u0 - s * eps).reshape(-1, 3)])
    fd = np.concatenate([u0 + sign * h * np.eye(3)[i] + s * draws
                         for i in range(3) for sign in (1.0, -1.0)])
    members = np.concatenate([est, fd])
    ndev = max(1, a.cpu_devices)
    pad = (-len(members)) % ndev
    members = np.concatenate([members, members[-1:].repeat(pad, 0)])
    t0 = time.perf_counter()
    ev = Evaluator(profile, base, spec)
    losses, _, _, err = ev(members, transient=spec.spinup)
    wall = time.perf_counter() - t0
    if np.any(err[:len(members) - pad]):
        raise SystemExit(f"{int(np.sum(err != 0))} members failed; no figures")
    n_est = est.shape[0] // 2
    lp = losses[:n_est].reshape(a.repeats, a.pairs)
    lm = losses[n_est:2 * n_est].reshape(a.repeats, a.pairs)
    g, g_std, _, _ = antithetic_gradient(lp, lm, eps, s)  # [R, 3] each
    fl = losses[2 * n_est:2 * n_est + fd.shape[0]].reshape(3, 2, a.fd_draws)
    dfd = (fl[:, 0] - fl[:, 1]) / (2 * h)  # [3, K]
    fd_mean, fd_se = dfd.mean(-1), dfd.std(-1, ddof=1) / math.sqrt(a.fd_draws)
    g_mean, g_scatter = g.mean(0), g.std(0, ddof=1)
    se_mean = g_scatter / math.sqrt(a.repeats)
    z = (g_mean - fd_mean) / np.sqrt(se_mean ** 2 + fd_se ** 2)
    print(f"u0 = {np.round(u0, 4).tolist()} (u = ln eta_a, ln eta_f, logit mu_g); s = {s}, "
          f"h = {h}; {len(members)} members in one batch, {wall:.0f} s")
    print(f"{'':8s} {'mean est':>10s} {'scatter':>10s} {'reported':>10s} {'FD ref':>10s} "
          f"{'FD se':>9s} {'z':>6s}")
    for i, name in enumerate(NAMES):
        print(f"{'d/du_' + name:8s} {g_mean[i]:10.4f} {g_scatter[i]:10.4f} "
              f"{g_std[:, i].mean():10.4f} {fd_mean[i]:10.4f} {fd_se[i]:9.4f} {z[i]:6.2f}")
    line = {
        "benchmark": "estimator_bias_variance", "profile": a.profile, "at": a.at,
        "u0": u0.tolist(), "smoothing": s, "fd_step": h, "repeats": a.repeats,
        "pairs": a.pairs, "fd_draws": a.fd_draws, "particles": int(ev.engine.column.n_mobile),
        "estimate_mean": g_mean.tolist(), "estimate_scatter": g_scatter.tolist(),
        "reported_std_mean": g_std.mean(0).tolist(),
        "scatter_over_reported": (g_scatter / g_std.mean(0)).tolist(),
        "fd_reference": fd_mean.tolist(), "fd_standard_error": fd_se.tolist(),
        "bias_z": z.tolist(), "wall_s": round(wall, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
