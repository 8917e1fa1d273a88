"""What a fit's data fix: its constrained eigen-directions in u = (ln eta_a, ln eta_f,
logit mu_g), each as a combination with a value and a std (issue 15 item 3).

A direction k is an eigenvector v_k of the Fisher matrix F = V diag(w) V^T that :func:`fit`
stores, with w_k > 0. Its value is v_k . u*, and its std is the largest of:

- the data's, 1 / sqrt(w_k);
- that plus the regression's placement of the minimum, v_k^T C v_k (``placement_covariance``,
  where the fitted bowl has one);
- the spread of the starts' last iterates along v_k (the per-parameter ``*_std`` takes the
  start spread the same way).

Example::

    for d in constrained_directions(xr.open_dataset("fit.nc")):
        print(d.words())  # "0.34 ln eta_a + 0.44 ln eta_f + 0.89 logit mu_g = 1.2 +- 0.45"
"""

from __future__ import annotations

import json
import math
from typing import NamedTuple

import numpy as np

from inversion.coordinates import to_unconstrained

__all__ = ["Direction", "constrained_directions", "U_NAMES"]

U_NAMES = ("ln eta_a", "ln eta_f", "logit mu_g")
"""The coordinates of u (mu_g's logit is of (mu_g - lo) / (hi - lo) over the fit's
mu_bounds)."""


class Direction(NamedTuple):
    coefficients: np.ndarray  # [3] unit vector in u, its largest entry positive
    value: float  # coefficients . u* [-]
    std: float  # [-]

    def words(self) -> str:
        """The combination in words, e.g. "0.71 ln eta_a - 0.71 ln eta_f = 0.12 +- 0.3"."""
        terms = [(c, n) for c, n in zip(self.coefficients, U_NAMES, strict=True)
                 if abs(c) >= 0.005]
        text = " ".join(f"{'-' if c < 0 else '+'} {abs(c):.2f} {n}" for c, n in terms)
        value = _at_precision(self.value, self.std)
        return text.removeprefix("+ ") + f" = {value} +- {self.std:.2g}"

    def covers(self, u, k: float = 2.0) -> bool:
        """Whether ``u`` (a point in u) projects within ``k`` stds of the value."""
        return bool(abs(float(self.coefficients @ np.asarray(u, float)) - self.value)
                    <= k * self.std)


def _at_precision(value: float, std: float) -> str:
    """``value`` to the decimal of its std's second significant digit (0.000 for a round-off
    1e-17 +- 0.05, 12.3 for 12.34 +- 3.2); three significant digits where std is not finite."""
    if not (math.isfinite(std) and std > 0.0):
        return f"{value:.3g}"
    decimals = max(0, 1 - math.floor(math.log10(std)))
    return f"{round(value, decimals) + 0.0:.{decimals}f}"  # + 0.0: no "-0.000"


def constrained_directions(ds) -> list[Direction]:
    """The constrained directions of a fit Dataset, most constrained first (none where its
    best point misses the data: ``misfit_matches_data`` 0)."""
    if not int(ds.attrs.get("misfit_matches_data", 1)):
        return []
    mu_bounds = tuple(json.loads(ds.attrs["snowjax_fit"])["mu_bounds"])
    w = np.asarray(ds["fisher_eigenvalues"].values, float)
    v = np.asarray(ds["fisher_eigenvectors"].values, float)
    theta = np.array([float(ds[n]) for n in ("eta_a", "eta_f", "mu_g")])
    u_best = to_unconstrained(theta, mu_bounds)
    cov = (np.asarray(ds["placement_covariance"].values, float)
           if "placement_covariance" in ds else None)
    n = int(ds.attrs.get("completed_iterations", 0))
    last = np.asarray(ds["u"].values[n - 1], float) if n > 0 and "u" in ds else None
    out = []
    for k in np.argsort(-np.where(np.isfinite(w), w, -np.inf)):
        if not (np.isfinite(w[k]) and w[k] > 0):
            continue
        c = v[:, k] / np.linalg.norm(v[:, k])
        c = c if c[np.argmax(np.abs(c))] > 0 else -c
        var = 1.0 / w[k]
        if cov is not None and np.all(np.isfinite(cov)):
            var += float(c @ cov @ c)
        std = math.sqrt(var)
        if last is not None and last.shape[0] > 1:
            std = max(std, float(np.std(last @ c, ddof=1)))
        out.append(Direction(c, float(c @ u_best), std))
    return out
