"""What a fit's data fix: its constrained eigen-directions in u = (ln eta_a, ln eta_f,
logit mu_g), each as a combination with a value and a std (issue 15 item 3).

A direction k is an eigenvector v_k of the Fisher matrix F = V diag(w) V^T that :func:`fit`
stores, with w_k > 0. Its value is v_k . u*, and its std is the largest of:

- the data's, 1 / sqrt(w_k);
- that plus the regression's placement of the minimum, v_k^T C v_k (``placement_covariance``,
  where the fitted bowl has one), and the packings' move of the best point, v_k^T P v_k
  (``packing_covariance``, :mod:`inversion.packings`);
- the spread of the starts' last iterates along v_k, over the starts the data do not reject
  (``spread_start``; the per-parameter ``*_std`` takes the start spread the same way).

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
from inversion.slices import side_reach

__all__ = ["Direction", "Bound", "constrained_directions", "slice_bounds", "U_NAMES"]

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
    packing = (np.asarray(ds["packing_covariance"].values, float)
               if "packing_covariance" in ds else np.zeros((3, 3)))
    n = int(ds.attrs.get("completed_iterations", 0))
    last = np.asarray(ds["u"].values[n - 1], float) if n > 0 and "u" in ds else None
    if last is not None and "spread_start" in ds:  # the starts the data do not reject
        last = last[np.asarray(ds["spread_start"].values, bool)]
    out = []
    for k in np.argsort(-np.where(np.isfinite(w), w, -np.inf)):
        if not (np.isfinite(w[k]) and w[k] > 0):
            continue
        c = v[:, k] / np.linalg.norm(v[:, k])
        c = c if c[np.argmax(np.abs(c))] > 0 else -c
        var = 1.0 / w[k]
        if cov is not None and np.all(np.isfinite(cov)):
            var += float(c @ cov @ c)
        var += float(c @ packing @ c)
        std = math.sqrt(var)
        if last is not None and last.shape[0] > 1:
            std = max(std, float(np.std(last @ c, ddof=1)))
        out.append(Direction(c, float(c @ u_best), std))
    return out


class Bound(NamedTuple):
    coefficients: np.ndarray  # [3] unit vector in u, its largest entry positive
    lo: float  # c . u > lo at 2 sigma (-inf: no lower bound)
    hi: float  # c . u < hi at 2 sigma (inf: no upper bound)

    def words(self) -> str:
        """The bound in words, e.g. "0.97 ln eta_f - 0.23 logit mu_g > -1.5"."""
        terms = [(c, n) for c, n in zip(self.coefficients, U_NAMES, strict=True)
                 if abs(c) >= 0.005]
        text = " ".join(f"{'-' if c < 0 else '+'} {abs(c):.2f} {n}"
                        for c, n in terms).removeprefix("+ ")
        if math.isfinite(self.lo) and math.isfinite(self.hi):
            return f"{self.lo:.2g} < {text} < {self.hi:.2g}"
        return f"{text} > {self.lo:.2g}" if math.isfinite(self.lo) else f"{text} < {self.hi:.2g}"

    def holds(self, u) -> bool:
        """Whether ``u`` (a point in u) satisfies the bound."""
        x = float(self.coefficients @ np.asarray(u, float))
        return bool(self.lo <= x <= self.hi)


def slice_bounds(ds) -> list[Bound]:
    """What the direction slices (``inversion.slices``) bound where they claim no std: each
    sliced mode that ends unconstrained (eigenvalue <= 0: the slice found no rise, or a width
    beyond the prior box's) and has a finite 2-sigma end on a side, as the likelihood-ratio
    bound c . u > lo and/or c . u < hi (none where the best point misses the data, or the file
    has no slices). An end past the side's farthest slice member is extrapolated, not
    measured, and bounds nothing. The packing term's variance along the mode
    (``packing_mode_variance``, v) moves each end e from u* to sqrt(e^2 + 4 v).

    Example::

        for b in slice_bounds(xr.open_dataset("fit.nc")):
            print(b.words())   # "0.21 ln eta_a + 0.17 ln eta_f + 0.96 logit mu_g > -2.1"
    """
    if "slice_end" not in ds or not int(ds.attrs.get("misfit_matches_data", 1)):
        return []
    mu_bounds = tuple(json.loads(ds.attrs["snowjax_fit"])["mu_bounds"])
    w = np.asarray(ds["fisher_eigenvalues"].values, float)
    v = np.asarray(ds["fisher_eigenvectors"].values, float)
    ends = np.array(ds["slice_end"].values, float)  # a copy: extrapolated ends become inf
    theta = np.array([float(ds[n]) for n in ("eta_a", "eta_f", "mu_g")])
    u_best = to_unconstrained(theta, mu_bounds)
    if "slice_offset" in ds:  # an end no member reached is an extrapolation: no bound
        reach = side_reach(ds["slice_mode"].values, ds["slice_offset"].values, ends.shape[0])
        ends[np.isfinite(ends) & (ends > reach * (1 + 1e-9))] = math.inf
    if "packing_mode_variance" in ds:  # the packings' spread along the mode, in quadrature
        pv = np.nan_to_num(np.asarray(ds["packing_mode_variance"].values, float))
        ends = np.sqrt(ends ** 2 + 4.0 * pv[:, None])
    out = []
    for k in range(w.size):
        if not np.isfinite(ends[k]).any() or (np.isfinite(w[k]) and w[k] > 0):
            continue
        c = v[:, k] / np.linalg.norm(v[:, k])  # the slice's own orientation
        minus, plus = (e if np.isfinite(e) else math.inf for e in ends[k])  # NaN: not sliced
        lo, hi = float(c @ u_best) - minus, float(c @ u_best) + plus
        if c[np.argmax(np.abs(c))] < 0:  # the reported orientation: largest entry positive
            c, lo, hi = -c, -hi, -lo
        out.append(Bound(c, lo, hi))
    return out
