"""Uncertainties of a fit: the placement of the fitted minimum (delta method), the finite
prior-box posterior from the Fisher eigen-decomposition, and the map of a Gaussian in u to
physical units (std and interval). ``docs/INVERSION.md`` derives them.

Example::

    partial_uncertainties(xr.open_dataset("fit.nc"))["posterior_std"]
"""

from __future__ import annotations

import json
import math

import numpy as np
import xarray as xr
from scipy.special import log_ndtr, ndtr, ndtri

from inversion.coordinates import jacobian_diag, to_physical, to_unconstrained
from inversion.estimators import minimum_location, quadratic_fit

__all__ = ["location_covariance", "partial_uncertainties", "prior_variance", "physical_std",
           "physical_interval", "effective_points", "ar1_points", "PARTIAL_DOC", "ETA_BOUNDS"]

PARAMETERS = ("eta_a", "eta_f", "mu_g")
ETA_BOUNDS = (0.01, 100.0)
"""The default prior box of eta_a and eta_f (``FitSpec.eta_bounds``; files written before it)."""


def effective_points(z) -> tuple[float, float]:
    """(K_eff, rho): how many independent points K residuals hold when neighbours correlate.

    ``z``: [K] normalised residuals (residual / sigma) in height order. rho is their sample
    lag-1 autocorrelation. It is biased low by about (1 + 4 rho) / K in short sequences
    (Kendall 1954), so K_eff uses rho_c = (K rho + 1) / (K - 4) in [0, 1] (for K > 4) and is the
    variance-of-the-mean count of K AR(1) points at rho_c, K / (1 + 2 sum_k (1 - k/K) rho_c^k),
    at least 1 (Bretherton et al. 1999, J. Climate 12, Eq. 30). ``docs/INVERSION.md`` says why
    the fit's Fisher information uses it and how adequate it is.

    Example::

        effective_points(np.sin(np.linspace(0, 3, 40)))   # smooth: 1 point, not 40
    """
    z = np.asarray(z, float)
    z = z[np.isfinite(z)]
    k = z.size
    if k < 3:
        return float(max(k, 1)), 0.0
    c = z - z.mean()
    den = float(c @ c)
    if not den > 0:  # no spread: no correlation to measure
        return float(k), 0.0
    rho = float(c[:-1] @ c[1:]) / den
    rho_c = (k * rho + 1.0) / (k - 4.0) if k > 4 else rho
    return ar1_points(min(max(rho_c, 0.0), 1.0), k), rho


def ar1_points(rho: float, k: int) -> float:
    """K / (1 + 2 sum_{j<K} (1 - j/K) rho^j): the K for which the mean of ``k`` AR(1) points
    of lag-1 correlation ``rho`` [0, 1] has variance 1 / K (at least 1)."""
    lag = np.arange(1, k)
    return float(max(1.0, k / (1.0 + 2.0 * np.sum((1.0 - lag / k) * rho**lag))))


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
                     "uniform on mu_bounds; Gaussian approximation in u, ln eta truncated to "
                     "the box): the std of the parameter under that law, data where they "
                     "constrain, the box where they do not; at least the start spread; equal "
                     "to the std where that is finite",
    "posterior_lo": "lower end of the central 95.4 % posterior interval (u* -+ 2 sigma in u, "
                    "ln eta truncated to the prior box, mapped to physical units)",
    "posterior_hi": "upper end of the central 95.4 % posterior interval",
}

# E f(z) over z ~ N(0, 1) = sum of _WEIGHTS f(_NODES)
_NODES, _WEIGHTS = np.polynomial.hermite_e.hermegauss(200)
_WEIGHTS = _WEIGHTS / math.sqrt(2.0 * math.pi)


_LOG_FLOAT_MAX = math.log(np.finfo(float).max)


def _truncation(m, s, box):
    """Standardised limits (alpha, beta) of N(m, s^2) truncated to ``box`` (or unbounded)."""
    if box is None:
        return -math.inf, math.inf
    return (math.log(box[0]) - m) / s, (math.log(box[1]) - m) / s


def _log_mass(alpha, beta):
    """log(Phi(beta) - Phi(alpha)), accurate in either tail."""
    if beta <= 0.0:
        return float(log_ndtr(beta) + np.log1p(-np.exp(log_ndtr(alpha) - log_ndtr(beta))))
    return float(log_ndtr(-alpha) + np.log1p(-np.exp(log_ndtr(-beta) - log_ndtr(-alpha))))


def physical_std(u, u_std, mu_bounds=(0.05, 1.0), eta_bounds=None) -> np.ndarray:
    """[3] std of (eta_a, eta_f, mu_g) when u ~ N(u, u_std^2) per coordinate, not linearised.

    ln eta is normal (truncated to ``eta_bounds`` when given): its exact log-normal moments.
    mu_g's logit is normal over the whole line: 200-node Gauss-Hermite quadrature. As u_std
    -> 0 this tends to the delta method, jacobian x u_std; for wide laws it is what the
    delta method understates (eta_a = 0.30 with sigma 1.94 in ln: 12.8, not 0.58). u_std = 0
    gives 0 and inf gives inf.

    Example::

        physical_std(to_unconstrained(np.array([0.3, 2.0, 0.4])), np.array([1.9, 0.1, 0.5]))
    """
    u = np.asarray(u, float)
    u_std = np.asarray(u_std, float)
    out = np.zeros(3)
    for k in range(3):
        m, s = float(u[k]), float(u_std[k])
        if not s > 0.0 or not math.isfinite(s):
            out[k] = 0.0 if s == 0.0 else math.inf
            continue
        if k < 2:
            alpha, beta = _truncation(m, s, eta_bounds)
            log_z = _log_mass(alpha, beta)
            # E e^{j u} = e^{j m + j^2 s^2 / 2} (Phi(beta - j s) - Phi(alpha - j s)) / Z
            l1 = m + 0.5 * s * s + _log_mass(alpha - s, beta - s) - log_z
            ratio = s * s + _log_mass(alpha - 2.0 * s, beta - 2.0 * s) + log_z \
                - 2.0 * _log_mass(alpha - s, beta - s)  # ln(E e^{2u} / (E e^u)^2)
            # in logs: a wide law's std overflows a float (s > ~37 in ln eta): then inf
            if not ratio > 0.0:  # 0 (rounding) or NaN (kept, as before)
                out[k] = 0.0 if ratio <= 0.0 else math.nan
                continue
            log_em1 = math.log(math.expm1(ratio)) if ratio < 700.0 else (
                ratio + math.log1p(-math.exp(-ratio)))  # ln(e^ratio - 1), either way exact
            log_std = l1 + 0.5 * log_em1
            out[k] = math.exp(log_std) if log_std < _LOG_FLOAT_MAX else math.inf
        else:
            lo, hi = mu_bounds
            x = m + s * _NODES
            with np.errstate(over="ignore"):  # e^-x = inf far out: the logistic is 0 there
                g = lo + (hi - lo) / (1.0 + np.exp(-x)) - (lo + (hi - lo) / (1.0 + math.exp(-m)))
            mean = float(_WEIGHTS @ g)  # about g(m), so small s keeps its digits
            out[k] = math.sqrt(max(float(_WEIGHTS @ (g * g)) - mean * mean, 0.0))
    return out


def physical_interval(u, u_std, mu_bounds=(0.05, 1.0), eta_bounds=None, k=2.0):
    """([3], [3]) the central interval of (eta_a, eta_f, mu_g) holding the probability of
    u +- k u_std under N(u, u_std^2) (95.4 % for k = 2), ln eta truncated to ``eta_bounds``
    when given; the map is monotone, so its quantiles are the mapped quantiles of u.

    Example::

        lo, hi = physical_interval(to_unconstrained(np.array([0.3, 2.0, 0.4])),
                                   np.array([1.9, 0.1, 0.5]), eta_bounds=(0.01, 100.0))
    """
    u = np.asarray(u, float)
    u_std = np.asarray(u_std, float)
    p_lo, p_hi = float(ndtr(-k)), float(ndtr(k))
    q = np.zeros((2, 3))
    for j in range(3):
        m, s = float(u[j]), float(u_std[j])
        if not math.isfinite(s):
            q[:, j] = (-math.inf, math.inf)
            continue
        if s == 0.0:
            q[:, j] = m
            continue
        alpha, beta = _truncation(m, s, eta_bounds if j < 2 else None)
        a, b = float(ndtr(alpha)), float(ndtr(beta))
        q[:, j] = m + s * ndtri(a + np.array([p_lo, p_hi]) * (b - a))
    with np.errstate(over="ignore"):
        theta = to_physical(q, mu_bounds)
    return theta[0], theta[1]


def prior_variance(mu_bounds, eta_bounds) -> np.ndarray:
    """[3] variances in u of the prior box: ln eta uniform on ``eta_bounds`` (width^2 / 12);
    mu_g uniform on ``mu_bounds``, whose image under the logit is the standard logistic
    distribution (pi^2 / 3, whatever the bounds)."""
    w = math.log(eta_bounds[1] / eta_bounds[0])
    return np.array([w * w / 12.0, w * w / 12.0, math.pi ** 2 / 3.0])


def partial_uncertainties(ds: xr.Dataset, mu_bounds=None,
                          eta_bounds=None) -> dict[str, np.ndarray]:
    """Finite per-parameter uncertainties for a fit whose full ``*_std`` may be infinite.

    In u, the posterior std is sqrt of the diagonal of (V_c (diag(1 / w_c) + V_c^T P V_c)^-1
    V_c^T + Pi)^-1, with F = V diag(w) V^T the Fisher eigen-decomposition that :func:`fit`
    stores, V_c its claimed modes (w > 0), P the packing term (``packing_covariance``, 0 where
    the file has none) and Pi the inverse variances of the prior box (:func:`prior_variance`),
    at least the start spread
    (divided by the Jacobian); where ``u_*_std`` is finite, that. Returns, per parameter:

    - ``posterior_std``: the std of the parameter under N(u*, sigma_u^2), ln eta truncated to
      the box (:func:`physical_std`), at least the start spread; ``*_std`` where that is
      finite (it holds the placement noise of the minimum too). 0 for a fixed parameter.
    - ``posterior_lo``, ``posterior_hi``: the central 95.4 % interval
      (:func:`physical_interval`), the figure to quote for a wide law.
    - ``u_posterior_std``: sigma_u.

    What the data alone fix is stated per direction, not per parameter
    (:func:`inversion.directions.constrained_directions`); ``docs/INVERSION.md`` says why.

    A fit whose best point misses the data (``misfit_matches_data`` 0) gets the prior box
    alone. Works on a fit file written before ``eta_bounds`` was stored (it is then (0.01,
    100)).

    Example::

        partial_uncertainties(xr.open_dataset("fit.nc"))["posterior_hi"]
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
    if not int(ds.attrs.get("misfit_matches_data", 1)):
        w = np.zeros_like(w)  # a best point that misses the data: the prior box alone
    theta = np.array([float(ds[name]) for name in PARAMETERS])
    u_best = to_unconstrained(theta, mu_bounds)
    jac = jacobian_diag(u_best, mu_bounds)
    free = np.abs(v).sum(1) > 0  # a fixed parameter has a zero row
    fr = np.flatnonzero(free)
    claimed = w > 0
    vc = v[:, claimed]
    # the claims' covariance, diag(1 / w) plus the packing term along them, as a precision
    packing = (np.asarray(ds["packing_covariance"].values, float)
               if "packing_covariance" in ds else np.zeros((3, 3)))
    cov_c = np.diag(1.0 / w[claimed]) + vc.T @ packing @ vc
    precision = vc @ np.linalg.inv(cov_c) @ vc.T + np.diag(1.0 / prior_variance(mu_bounds,
                                                                              eta_bounds))
    post_u = np.zeros(3)
    post_u[fr] = np.sqrt(np.diag(np.linalg.inv(precision[np.ix_(fr, fr)])))
    spread = np.array([float(ds[f"{name}_start_spread"]) if f"{name}_start_spread" in ds
                       else np.nan for name in PARAMETERS])
    post_u = np.where(free, np.fmax(post_u, spread / jac), 0.0)
    # where *_std is finite it already holds the placement noise of the minimum, which the
    # file does not keep apart (its covariance): it stands, and so does its u_*_std
    full = np.array([float(ds[f"{name}_std"]) if f"{name}_std" in ds else np.inf
                     for name in PARAMETERS])
    full_u = np.array([float(ds[f"u_{name}_std"]) if f"u_{name}_std" in ds else np.nan
                       for name in PARAMETERS])
    known = np.isfinite(full) & np.isfinite(full_u)
    sigma_u = np.where(known, full_u, post_u)
    post = np.where(free, np.fmax(physical_std(u_best, post_u, mu_bounds, eta_bounds), spread),
                    0.0)
    post = np.where(np.isfinite(full), full, post)
    lo, hi = physical_interval(u_best, sigma_u, mu_bounds, eta_bounds)
    return {"posterior_std": post, "posterior_lo": lo, "posterior_hi": hi,
            "u_posterior_std": sigma_u}
