"""Bias and variance of the fit's gradient estimators on the simulator (not an analytic toy).

    python benchmarks/estimator_bias_variance.py [--profile front] [--repeats 6] [--pairs 2]
        [--fd-draws 8] [--fd-step 0.3] [--at 0.3,1.5,0.3] [--ad-window-steps 80,320,1280]
        [--ad-windows 4]

At one point u0 (``--at``, physical eta_a, eta_f, mu_g) of the quick fit's protocol
(``snowjax.cli.fit_settings(quick=True)``: the 0.96 m x 2.5 m column, every member starting
from the steady flow of ``data/fit_quick_start.nc``, ``relax`` s, then an ``average`` s
profile; smoothing s in u = (ln eta_a, ln eta_f, logit mu_g)), against ``--profile``:

* the smoothing estimator as the fit uses it: ``--repeats`` independent antithetic estimates
  (:func:`inversion.fit.antithetic_gradient`), each from ``--pairs`` pairs u0 +- s eps;
  their mean, their observed scatter (standard deviation over repeats) and the mean of the
  ``grad_std`` each estimate reports (the fit records it per iteration: is it honest?);
* the AD estimator (``fit --gradient ad``, :mod:`inversion.ad_gradient`) on the same members'
  flows, for each window length in ``--ad-window-steps``: each member's windowed-tangent
  gradient at its own u, averaged over the estimate's members (so it targets the same
  smoothed gradient), with its reported standard error;
* a reference: the central finite difference of the smoothed objective along each axis,
  dF_i = mean_k [J(u0 + h e_i + s eps_k) - J(u0 - h e_i + s eps_k)] / (2 h), with common draws
  eps_k (``--fd-draws``, independent of the estimators'), and its standard error over k.

z_i = (mean estimate - FD) / sqrt(se_mean^2 + se_FD^2) is O(1) for an unbiased estimator; the
FD has its own O(h^2) bias from the curvature of the smoothed objective. Cost is counted in
member-steps (a tangent step counted as one). Ends with one JSON line per estimator.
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
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--fd-draws", type=int, default=8)
    ap.add_argument("--fd-step", type=float, default=0.3, help="h, in u units")
    ap.add_argument("--at", default="0.3,1.5,0.3", help="eta_a,eta_f,mu_g")
    ap.add_argument("--ad-window-steps", default="80,320,1280")
    ap.add_argument("--ad-windows", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cpu-devices", type=int, default=2)
    a = ap.parse_args(argv)

    from snowjax.cli import host_devices

    host_devices(a.cpu_devices)  # before JAX's backend starts
    import jax

    from inversion.ad_gradient import WindowedTangents
    from inversion.fit import Evaluator, antithetic_gradient, to_unconstrained
    from inversion.profiles import load_target
    from inversion.quick_start import quick_initial
    from snowjax.cli import fit_settings

    profile = load_target(a.profile)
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
    starts = ev.warm_states(quick_initial(), len(members))
    losses, _, states, err = ev(members, starts, transient=spec.relax)
    wall = time.perf_counter() - t0
    flow_steps = int(round((spec.relax + spec.average) / base.config.dt))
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
        "benchmark": "estimator_bias_variance", "estimator": "smooth", "profile": a.profile,
        "at": a.at,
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
    cost_smooth = 2 * a.pairs * flow_steps
    for tau in (int(t) for t in a.ad_window_steps.split(",") if t.strip()):
        t1 = time.perf_counter()
        ad = WindowedTangents(ev, tau, min(4, tau))
        first = jax.tree_util.tree_map(lambda x: x[:est.shape[0]], states)
        res = ad(est, first, windows=a.ad_windows)
        ad_wall = time.perf_counter() - t1
        per = res.grad.reshape(2, a.repeats, a.pairs, 3).transpose(1, 0, 2, 3).reshape(
            a.repeats, 2 * a.pairs, 3)  # [R, members of the estimate, 3]
        ga = per.mean(1)
        ga_std = per.std(1, ddof=1) / math.sqrt(per.shape[1])
        ga_mean, ga_scatter = ga.mean(0), ga.std(0, ddof=1)
        za = (ga_mean - fd_mean) / np.sqrt(ga_scatter ** 2 / a.repeats + fd_se ** 2)
        cost_ad = cost_smooth + 2 * a.pairs * a.ad_windows * tau
        print(f"AD, window {tau} steps x {a.ad_windows}: {ad_wall:.0f} s")
        for i, name in enumerate(NAMES):
            print(f"{'d/du_' + name:8s} {ga_mean[i]:10.4f} {ga_scatter[i]:10.4f} "
                  f"{ga_std[:, i].mean():10.4f} {fd_mean[i]:10.4f} {fd_se[i]:9.4f} {za[i]:6.2f}")
        print(json.dumps({
            "benchmark": "estimator_bias_variance", "estimator": "ad", "window_steps": tau,
            "windows": a.ad_windows, "at": a.at, "repeats": a.repeats, "pairs": a.pairs,
            "estimate_mean": ga_mean.tolist(), "estimate_scatter": ga_scatter.tolist(),
            "reported_std_mean": ga_std.mean(0).tolist(), "fd_reference": fd_mean.tolist(),
            "fd_standard_error": fd_se.tolist(), "bias_z": za.tolist(),
            "cost_member_steps": cost_ad, "smoothing_cost_member_steps": cost_smooth,
            "variance_x_cost": (ga_scatter ** 2 * cost_ad).tolist(),
            "smoothing_variance_x_cost": (g_scatter ** 2 * cost_smooth).tolist(),
            "ad_wall_s": round(ad_wall, 1)}), flush=True)


if __name__ == "__main__":
    main()
