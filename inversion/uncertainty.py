"""Uncertainties of a fit: the placement of the fitted minimum (delta method), and the finite
prior-box posterior from the Fisher eigen-decomposition. ``docs/INVERSION.md`` derives them.

Example::

    partial_uncertainties(xr.open_dataset("fit.nc"))["posterior_std"]
"""

from __future__ import annotations

import json
import math

import numpy as np
import xarray as xr

from inversion.coordinates import jacobian_diag, to_unconstrained
from inversion.estimators import minimum_location, quadratic_fit

__all__ = ["location_covariance", "partial_uncertainties", "prior_variance", "PARTIAL_DOC",
           "ETA_BOUNDS"]

PARAMETERS = ("eta_a", "eta_f", "mu_g")
ETA_BOUNDS = (0.01, 100.0)
"""The default prior box of eta_a and eta_f (``FitSpec.eta_bounds``; files written before it)."""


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
    "posterior_std": "uncertainty with the fit's prior box (ln eta uniform on eta_bounds, mu_g "
                     "uniform on mu_bounds; Gaussian approximation in u): data where they "
                     "constrain, the box where they do not; at least the start spread; equal "
                     "to the std where that is finite",
}


def prior_variance(mu_bounds, eta_bounds) -> np.ndarray:
    """[3] variances in u of the prior box: ln eta uniform on ``eta_bounds`` (width^2 / 12);
    mu_g uniform on ``mu_bounds``, whose image under the logit is the standard logistic
    distribution (pi^2 / 3, whatever the bounds)."""
    w = math.log(eta_bounds[1] / eta_bounds[0])
    return np.array([w * w / 12.0, w * w / 12.0, math.pi ** 2 / 3.0])


def partial_uncertainties(ds: xr.Dataset, mu_bounds=None,
                          eta_bounds=None) -> dict[str, np.ndarray]:
    """Finite per-parameter uncertainties for a fit whose full ``*_std`` may be infinite.

    ``posterior_std``: where ``*_std`` is infinite, sqrt of the diagonal of
    (V diag(max(w, 0)) V^T + Pi)^-1, with F = V diag(w) V^T the Fisher eigen-decomposition that
    :func:`fit` stores (in u) and Pi the inverse variances of the prior box
    (:func:`prior_variance`), mapped to physical units with the coordinate Jacobian at the best
    point and at least the start spread; along an unconstrained direction it is the box's
    width. Where ``*_std`` is finite, ``*_std`` (it holds the placement noise of the minimum
    too). Finite for every free parameter; 0 for a fixed one.

    What the data alone fix is stated per direction, not per parameter
    (:func:`inversion.directions.constrained_directions`); ``docs/INVERSION.md`` says why.

    Works on a fit file written before ``eta_bounds`` was stored (it is then (0.01, 100)).
    """
    stored = json.loads(ds.attrs["snowjax_fit"]) if "snowjax_fit" in ds.attrs else {}
    if mu_bounds is None:
        mu_bounds = tuple(stored["mu_bounds"])
    if eta_bounds is None:
        eta_bounds = tuple(stored.get("eta_bounds", ETA_BOUNDS))
    w = np.asarray(ds["fisher_eigenvalues"].values, float)
    v = np.asarray(ds["fisher_eigenvectors"].values, float)
    used = np.isfinite(w)
    w, v = w[used], v[:, used]  # [m], [3, m]
    theta = np.array([float(ds[name]) for name in PARAMETERS])
    jac = jacobian_diag(to_unconstrained(theta, mu_bounds), mu_bounds)
    free = np.abs(v).sum(1) > 0  # a fixed parameter has a zero row
    fr = np.flatnonzero(free)
    precision = (v * np.maximum(w, 0.0)) @ v.T + np.diag(1.0 / prior_variance(mu_bounds,
                                                                               eta_bounds))
    post = np.zeros(3)
    post[fr] = np.sqrt(np.diag(np.linalg.inv(precision[np.ix_(fr, fr)])))
    spread = np.array([float(ds[f"{name}_start_spread"]) if f"{name}_start_spread" in ds
                       else np.nan for name in PARAMETERS])
    # where *_std is finite it already holds the placement noise of the minimum, which the
    # file does not keep apart (its covariance): it stands
    full = np.array([float(ds[f"{name}_std"]) if f"{name}_std" in ds else np.inf
                     for name in PARAMETERS])
    post = np.where(np.isfinite(full), full, np.where(free, np.fmax(post * jac, spread), 0.0))
    return {"posterior_std": post}
