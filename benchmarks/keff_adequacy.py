"""How well the AR(1) count K_eff describes a fit's residuals (issue 15; docs/INVERSION.md,
"How adequate K_eff is").

    python benchmarks/keff_adequacy.py FIT.nc TARGET [FIT.nc TARGET ...] [--draws 4000]

For each fit file and the profile it was fitted to (a file, or 'front' / 'tail'), the best
fit's normalised residuals z (:func:`inversion.misfit.misfit_terms`, the file's height mode and
floor) are compared with the AR(1) model that :func:`inversion.uncertainty.effective_points`
assumes:

- their sample autocorrelation r_k at lags 1-5, against the median r_k of ``--draws`` AR(1)
  sequences of the same length at the bias-corrected rho (short sequences bias every lag);
- K_eff as the fit computes it, as it did before 2026-12-23 (K (1 - rho) / (1 + rho) from
  the uncorrected rho), and from the lags themselves, K / (1 + 2 sum (1 - k/K) r_k) up to the
  first r_k <= 0 (Bretherton et al. 1999, Eq. 30);
- both estimators on AR(1) sequences of that length at rho 0.3, 0.6, 0.8 and 0.9: the median
  estimate against the true count, and the information a Fisher matrix built on them claims
  over the truth, var(mean) x mean(K_eff) (1 when unbiased).

Prints a table per fit and one for the estimators, then one JSON line.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

LAGS = 5
RHOS = (0.3, 0.6, 0.8, 0.9)


def autocorrelation(z, lags: int = LAGS) -> np.ndarray:
    """[lags] sample autocorrelation of ``z`` at lags 1..lags (mean removed, lag-0
    normalised, as :func:`inversion.uncertainty.effective_points` computes lag 1)."""
    c = np.asarray(z, float) - np.mean(z)
    den = float(c @ c)
    return np.array([float(c[:-k] @ c[k:]) / den for k in range(1, lags + 1)])


def lag_sum_points(z) -> float:
    """K / (1 + 2 sum_k (1 - k/K) r_k), the sum stopped before the first r_k <= 0 (>= 1)."""
    k = len(z)
    r = autocorrelation(z, k - 1)
    stop = int(np.argmax(r <= 0)) if np.any(r <= 0) else k - 1
    lag = np.arange(1, stop + 1)
    return float(max(1.0, k / (1.0 + 2.0 * np.sum((1.0 - lag / k) * r[:stop]))))


def plain_points(z) -> float:
    """The estimator used until 2026-12-23: K (1 - rho) / (1 + rho), rho uncorrected, >= 1."""
    z = np.asarray(z, float)
    c = z - z.mean()
    den = float(c @ c)
    rho = min(max(float(c[:-1] @ c[1:]) / den, 0.0), 1.0) if den > 0 else 0.0
    return float(max(1.0, z.size * (1.0 - rho) / (1.0 + rho)))


def ar1(rho: float, k: int, draws: int, rng) -> np.ndarray:
    """[draws, k] stationary AR(1) sequences of unit variance and lag-1 correlation rho."""
    z = np.empty((draws, k))
    z[:, 0] = rng.standard_normal(draws)
    e = rng.standard_normal((draws, k)) * np.sqrt(1.0 - rho * rho)
    for t in range(1, k):
        z[:, t] = rho * z[:, t - 1] + e[:, t]
    return z


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pairs", nargs="+", help="FIT.nc TARGET [FIT.nc TARGET ...]")
    ap.add_argument("--draws", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if len(a.pairs) % 2:
        ap.error("give FIT.nc TARGET pairs")
    if a.draws < 100:
        ap.error(f"--draws must be >= 100, got {a.draws}")

    import jax.numpy as jnp

    from inversion.misfit import SimulatedProfile, misfit_terms
    from inversion.profiles import load_target
    from inversion.uncertainty import ar1_points, effective_points
    from snowjax.io import read_dataset

    rng = np.random.default_rng(a.seed)
    records, lengths = [], set()
    for fit, target in zip(a.pairs[::2], a.pairs[1::2], strict=True):
        ds = read_dataset(fit)
        spec = json.loads(ds.attrs["snowjax_fit"])
        prof = load_target(target)
        sim = SimulatedProfile(*(jnp.asarray(ds[v].values) for v in (
            "fit_height", "fit_velocity", "fit_velocity_std", "fit_flow_height")))
        t = misfit_terms(sim, prof, height_mode=spec["height_mode"], floor_m_s=spec["floor_m_s"])
        z = np.asarray(t.residual) / np.asarray(t.sigma)
        z = z[np.isfinite(z)]
        k = z.size
        lengths.add(k)
        k_eff, rho = effective_points(z)
        rho_c = min(max((k * rho + 1.0) / (k - 4.0), 0.0), 1.0)
        r = autocorrelation(z)
        model = np.median([autocorrelation(s) for s in ar1(min(rho_c, 0.999), k, a.draws,
                                                            rng)], axis=0)
        rec = dict(fit=fit, target=target, data_points=k, rho=round(rho, 4),
                   rho_corrected=round(rho_c, 4), k_eff=round(k_eff, 3),
                   k_eff_before=round(plain_points(z), 3),
                   k_eff_lag_sum=round(lag_sum_points(z), 3),
                   r_lags=[round(float(x), 3) for x in r],
                   r_lags_ar1_median=[round(float(x), 3) for x in model])
        records.append(rec)
        print(f"{fit} against {target}: K' = {k}, rho = {rho:.3f} (corrected {rho_c:.3f})")
        print("  lag                     " + " ".join(f"{j:>6d}" for j in range(1, LAGS + 1)))
        print("  r_k                     " + " ".join(f"{x:6.2f}" for x in r))
        print(f"  AR(1) at {min(rho_c, 0.999):.3f}, median   " + " ".join(
            f"{x:6.2f}" for x in model))
        print(f"  K_eff: {k_eff:.2f} (before 2026-12-23: {rec['k_eff_before']:.2f}; from the "
              f"lag sum: {rec['k_eff_lag_sum']:.2f})")
    estimators = []
    print("\nthe estimators on AR(1) sequences: median K_eff (true count); "
          "var(mean) x mean(K_eff)")
    for k in sorted(lengths):
        for rho in RHOS:
            z = ar1(rho, k, a.draws, rng)
            new = np.array([effective_points(s)[0] for s in z])
            old = np.array([plain_points(s) for s in z])
            v = float(np.var(z.mean(1)))
            row = dict(k=k, rho=rho, true=round(ar1_points(rho, k), 3),
                       median=round(float(np.median(new)), 3),
                       median_before=round(float(np.median(old)), 3),
                       claimed=round(v * float(np.mean(new)), 3),
                       claimed_before=round(v * float(np.mean(old)), 3))
            estimators.append(row)
            print(f"  K {k:3d} rho {rho:.1f}: true {row['true']:6.2f}; now {row['median']:6.2f}, "
                  f"{row['claimed']:.2f}; before {row['median_before']:6.2f}, "
                  f"{row['claimed_before']:.2f}")
    print(json.dumps({"keff_adequacy": records, "estimators": estimators, "draws": a.draws}))


if __name__ == "__main__":
    main()
