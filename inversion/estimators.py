"""Gradient estimators of the fit: the Gaussian-smoothing estimator from antithetic pairs, and
the least-squares quadratic through noisy samples (curvature, minimum). ``docs/INVERSION.md``
explains the choice.

Example::

    grad, grad_std, loss, loss_std = antithetic_gradient(l_plus, l_minus, eps, smoothing=0.3)
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["antithetic_gradient", "quadratic_fit", "quadratic_hessian", "minimum_location"]


def antithetic_gradient(loss_plus, loss_minus, eps, smoothing: float):
    """Gradient of the smoothed objective from antithetic pairs.

    ``loss_plus``, ``loss_minus``: [..., K] losses at u +- s eps; ``eps``: [..., K, 3].
    Returns (grad [..., 3], grad_std [..., 3], smoothed loss [...], its standard error [...]).
    """
    lp, lm, eps = np.asarray(loss_plus, float), np.asarray(loss_minus, float), np.asarray(eps)
    k = lp.shape[-1]
    terms = ((lp - lm) / (2.0 * smoothing))[..., None] * eps  # [..., K, 3]
    grad = terms.mean(-2)
    grad_std = (terms.std(-2, ddof=1) / math.sqrt(k)) if k > 1 else np.full_like(grad, np.nan)
    pair_mean = 0.5 * (lp + lm)
    loss = pair_mean.mean(-1)
    loss_std = (pair_mean.std(-1, ddof=1) / math.sqrt(k)) if k > 1 else np.full_like(loss, np.nan)
    return grad, grad_std, loss, loss_std


def quadratic_fit(d, loss):
    """(c, b, H, covariance of the coefficients (c, b, upper triangle of H)) of the
    least-squares quadratic through (d [M, n], loss [M])."""
    d, loss = np.asarray(d, float), np.asarray(loss, float)
    n = d.shape[1]
    iu = np.triu_indices(n)
    quad = np.stack([d[:, i] * d[:, j] * (0.5 if i == j else 1.0) for i, j in zip(*iu,
                                                                                strict=True)], 1)
    a = np.concatenate([np.ones((d.shape[0], 1)), d, quad], 1)
    if a.shape[0] < a.shape[1]:
        raise ValueError(f"quadratic fit needs >= {a.shape[1]} samples, got {a.shape[0]}")
    coef, *_ = np.linalg.lstsq(a, loss, rcond=None)
    h = np.zeros((n, n))
    h[iu] = coef[1 + n:]
    h = h + h.T - np.diag(np.diag(h))
    dof = a.shape[0] - a.shape[1]
    resid = loss - a @ coef
    s2 = float(resid @ resid) / dof if dof > 0 else np.inf
    with np.errstate(invalid="ignore"):
        cov = s2 * np.linalg.pinv(a.T @ a)
    return float(coef[0]), coef[1:1 + n], h, cov


def quadratic_hessian(d, loss):
    """Least-squares quadratic L(d) = c + b.d + d.H.d / 2 through samples (d [M, n], loss [M]).

    Returns (c, b [n], H [n, n]). Needs M >= 1 + n + n(n+1)/2."""
    c, b, h, _ = quadratic_fit(d, loss)
    return c, b, h


def minimum_location(b, h):
    """d* = -H^-1 b, the stationary point of the quadratic."""
    return -np.linalg.solve(h, b)
