"""Uncertainties of a fit: the placement of the fitted minimum (delta method), and the finite
partial uncertainties from the Fisher eigen-decomposition. ``docs/INVERSION.md`` derives them.

Example::

    partial_uncertainties(xr.open_dataset("fit.nc"))["constrained_std"]
"""

from __future__ import annotations

import json

import numpy as np
import xarray as xr

from inversion.coordinates import jacobian_diag, to_unconstrained
from inversion.estimators import minimum_location, quadratic_fit

__all__ = ["location_covariance", "partial_uncertainties", "PARTIAL_DOC"]

PARAMETERS = ("eta_a", "eta_f", "mu_g")


def location_covariance(d, loss):
    """(d*, cov(d*)) of the fitted quadratic's minimum, from the regression's coefficient
    covariance (residual variance x (A^T A)^-1) by the delta method; the evaluation noise of
    the misfit (chaotic flows) enters here, not in the curvature."""
    c, b, h, cov = quadratic_fit(d, loss)
    n = b.size
    iu = np.triu_indices(n)

    def loc(coef):
        bb = coef[1:1 + n]
        hh = np.zeros((n, n))
        hh[iu] = coef[1 + n:]
        hh = hh + hh.T - np.diag(np.diag(hh))
        return minimum_location(bb, hh)

    coef = np.concatenate([[c], b, h[iu]])
    d_star = loc(coef)
    jac = np.zeros((n, coef.size))
    for k in range(coef.size):
        e = np.zeros(coef.size)
        e[k] = 1e-6 * max(1.0, abs(coef[k]))
        jac[:, k] = (loc(coef + e) - loc(coef - e)) / (2 * e[k])
    return d_star, jac @ cov @ jac.T


PARTIAL_DOC = {
    "conditional_std": "uncertainty of this parameter with the other free ones held at the best "
                       "values (1/sqrt of the Fisher diagonal; inf where that is <= 0); data term "
                       "only",
    "constrained_std": "uncertainty within the constrained directions only (Fisher pseudo-"
                       "inverse over the modes with eigenvalue > 0); data term only; it says "
                       "nothing about the unconstrained directions, along which it is unbounded",
}


def partial_uncertainties(ds: xr.Dataset, mu_bounds=None) -> dict[str, np.ndarray]:
    """Finite uncertainties for a fit whose full ``*_std`` may be infinite.

    From the Fisher eigen-decomposition F = V diag(w) V^T that :func:`fit` stores
    (``fisher_eigenvalues``, ``fisher_eigenvectors``, in u) and the best parameters:

    - ``conditional_std``: 1/sqrt(F_ii), each parameter alone with the others held at the best
      values (never larger than the full std; inf where F_ii <= 0);
    - ``constrained_std``: sqrt of the diagonal of V diag(1/w, w > 0; 0 otherwise) V^T, the
      spread that the constrained directions allow; a parameter that lies wholly along an
      unconstrained direction gets 0 here and inf in ``*_std``, so read the two together.

    Both are mapped to physical units with the coordinate Jacobian at the best point, as
    ``*_std`` is, and both omit the regression's placement noise and the start spread that
    ``*_std`` includes. Works on a fit file written before these variables existed."""
    if mu_bounds is None:
        mu_bounds = tuple(json.loads(ds.attrs["snowjax_fit"])["mu_bounds"])
    w = np.asarray(ds["fisher_eigenvalues"].values, float)
    v = np.asarray(ds["fisher_eigenvectors"].values, float)
    used = np.isfinite(w)
    w, v = w[used], v[:, used]  # [m], [3, m]
    theta = np.array([float(ds[name]) for name in PARAMETERS])
    jac = jacobian_diag(to_unconstrained(theta, mu_bounds), mu_bounds)
    fii = np.einsum("ik,k,ik->i", v, w, v)
    free = np.abs(v).sum(1) > 0  # a fixed parameter has a zero row
    with np.errstate(divide="ignore"):
        cond = np.where(fii > 0, 1.0 / np.sqrt(np.where(fii > 0, fii, 1.0)), np.inf)
        inv_w = np.where(w > 0, 1.0 / np.where(w > 0, w, 1.0), 0.0)
    cons = np.sqrt(np.einsum("ik,k,ik->i", v, inv_w, v))
    cond = np.where(free, cond, 0.0)
    return {"conditional_std": cond * jac, "constrained_std": cons * jac}
