"""A fit file re-read with the effective-points Fisher information that ``snowjax fit`` now
uses (docs/INVERSION.md, "Correlated residuals"), next to what the file says.

    python benchmarks/fisher_reread.py FIT.nc TARGET [--truth eta_a,eta_f,mu_g]

TARGET is the profile the fit was made against (a file, or 'front' / 'tail'). The best fit's
profile stored in FIT.nc is compared with TARGET (:func:`inversion.misfit.misfit_terms`, the
file's height mode and floor), K_eff comes from its residuals
(:func:`inversion.uncertainty.effective_points`), and the stored Fisher eigenvalues are scaled
by K_eff / K'. Prints the constrained directions and the prior-box posteriors both ways (with
``--truth``, how many stds each direction puts the truth away), then one JSON line.
"""

from __future__ import annotations

import argparse
import json


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fit")
    ap.add_argument("target")
    ap.add_argument("--truth", default=None)
    a = ap.parse_args(argv)

    import jax.numpy as jnp
    import numpy as np

    from inversion.directions import constrained_directions
    from inversion.fit import PARAMETERS, partial_uncertainties, to_unconstrained
    from inversion.misfit import SimulatedProfile, misfit_terms
    from inversion.profiles import load_target
    from inversion.uncertainty import effective_points
    from snowjax.io import read_dataset

    ds = read_dataset(a.fit)
    spec = json.loads(ds.attrs["snowjax_fit"])
    prof = load_target(a.target)
    sim = SimulatedProfile(*(jnp.asarray(ds[v].values) for v in (
        "fit_height", "fit_velocity", "fit_velocity_std", "fit_flow_height")))
    t = misfit_terms(sim, prof, height_mode=spec["height_mode"], floor_m_s=spec["floor_m_s"])
    k = int(t.residual.shape[0])
    k_eff, rho = effective_points(np.asarray(t.residual) / np.asarray(t.sigma))
    print(f"{a.fit}: chi2 {float(t.chi2):.3f} (file {float(ds['fit_loss']):.3f}), K' {k}, "
          f"rho {rho:.3f}, K_eff {k_eff:.2f}")
    mu_bounds = tuple(spec["mu_bounds"])
    u_truth = (None if a.truth is None else
               to_unconstrained(np.array([float(v) for v in a.truth.split(",")]), mu_bounds))
    record = {"fit": a.fit, "data_points": k, "residual_lag1_correlation": round(rho, 4),
              "effective_data_points": round(k_eff, 3)}
    for label, scale in (("as written", 1.0), ("with K_eff", k_eff / k)):
        d2 = ds.copy()
        d2["fisher_eigenvalues"] = ds["fisher_eigenvalues"] * scale
        dirs = constrained_directions(d2)
        post = partial_uncertainties(d2)
        print(f"  {label}:")
        out = []
        for d in dirs:
            line = f"    {d.words()}"
            rec = {"words": d.words()}
            if u_truth is not None:
                z = abs(float(d.coefficients @ u_truth) - d.value) / d.std
                line += f"  (truth {z:.2f} std away)"
                rec["truth_stds"] = round(z, 3)
            print(line)
            out.append(rec)
        print("    posterior: " + ", ".join(
            f"{n} {float(ds[n]):.3g} +- {post['posterior_std'][i]:.2g} (95 % "
            f"{post['posterior_lo'][i]:.3g} .. {post['posterior_hi'][i]:.3g})"
            for i, n in enumerate(PARAMETERS)))
        record[label.replace(" ", "_")] = out
    print(json.dumps(record))


if __name__ == "__main__":
    main()
