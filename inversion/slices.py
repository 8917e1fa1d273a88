"""The misfit sliced along each claimed direction: a check of the local bowl's width.

The Fisher matrix comes from a quadratic fitted near the best point u*. Where the misfit is
not quadratic (a flat valley with steep walls), the bowl can claim a direction far narrower
than the misfit is. The slice measures it: chi2 at u* + delta c_k for each constrained
eigen-direction c_k, delta in multiples of its Fisher std 1 / sqrt(w_k) (and a second batch
further out on each side that did not rise enough), and reads the likelihood-ratio interval
off the rise R = K_eff (chi2(delta) - chi2(0)) (the rise of -2 ln L): each side's end is where
R first reaches 4 (linear between the measured points; from the farthest point's rise,
quadratically, where R stays below 4 within the slice). The slice's std is the larger side's
end / 2. A direction's eigenvalue becomes min(w_k, 1 / std^2): the slice widens a claim, never
narrows it, and a side with no rise above 0 makes the direction unconstrained (eigenvalue 0).
A side that the prior box (eta_bounds) cuts to nothing is left out. ``docs/INVERSION.md``,
'Direction slices', says why.

Example::

    members, mode, delta = slice_members(u_best, v, w, eta_bounds=(0.01, 100.0))
    w_new, width, ends = sliced_eigenvalues(w, mode, delta, k_eff * (chi2 - chi2[0]))
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["SLICE_OFFSETS", "FAR_OFFSETS", "slice_members", "open_sides", "sliced_eigenvalues",
           "side_end", "side_ends", "side_reach"]

SLICE_OFFSETS = (1.0, 2.0, 4.0)
"""|delta| of each side's members, in the direction's Fisher std."""

FAR_OFFSETS = (8.0, 16.0)
"""|delta| of a second batch on each side whose rise stayed below :data:`LEVEL` (so that its
end is measured, not extrapolated)."""

LEVEL = 4.0
"""The rise of -2 ln L at the 2-sigma end of a Gaussian likelihood's interval."""


def slice_members(u_best, v, w, eta_bounds=None, offsets=SLICE_OFFSETS, sides=None,
                  beyond=None):
    """(members [M, 3], mode [M], delta [M]): u* first (mode -1, delta 0), then u* + delta c_k
    for each mode k with w_k > 0 and each delta in -+ offsets x 1 / sqrt(w_k), |delta| cut
    where ln eta_a or ln eta_f would leave ``eta_bounds`` (the prior box; None: no cut; a
    point the cut would repeat is left out).

    ``u_best``: [3] u* (inside the box); ``v``: [3, m] eigenvectors (columns) in u; ``w``: [m]
    eigenvalues (NaN or <= 0: not claimed, not sliced); ``sides``: the (mode, sign) pairs to
    slice (None: both sides of every claimed mode); ``beyond``: [m, 2] the |delta| each
    (- side, + side) has already been sliced to (:func:`side_reach`): only points further out
    are made (None: all). A side that the box stops at its old reach gets no member."""
    u_best = np.asarray(u_best, float)
    v, w = np.asarray(v, float), np.asarray(w, float)
    rows, mode, delta = [u_best], [-1], [0.0]
    for k in range(w.size):
        if not (np.isfinite(w[k]) and w[k] > 0):
            continue
        c = v[:, k] / np.linalg.norm(v[:, k])
        s = 1.0 / math.sqrt(w[k])
        for sign in (-1.0, 1.0):
            if sides is not None and (k, sign) not in sides:
                continue
            reach = math.inf  # how far the box lets the slice go on this side
            if eta_bounds is not None:
                lo, hi = (math.log(b) for b in eta_bounds)
                for j in (0, 1):
                    if not lo <= u_best[j] <= hi:
                        continue  # u* outside the box: no cut in this coordinate
                    step = sign * c[j]
                    if step > 1e-12:
                        reach = min(reach, (hi - u_best[j]) / step)
                    elif step < -1e-12:
                        reach = min(reach, (lo - u_best[j]) / step)
            last = 0.0 if beyond is None else float(beyond[k][int(sign > 0)]) * (1 + 1e-9)
            for o in offsets:
                t = min(o * s, max(reach, 0.0))
                if t <= last:
                    continue  # the box's edge, or a point already sliced
                last = t
                rows.append(u_best + sign * t * c)
                mode.append(k)
                delta.append(sign * t)
    return np.array(rows), np.array(mode), np.array(delta)


def open_sides(mode, delta, rise, level: float = LEVEL) -> set:
    """The (mode, sign) sides of a slice whose finite rise stays below ``level`` at every
    point: their end would be extrapolated, so a batch at :data:`FAR_OFFSETS` measures it.

    Example::

        open_sides([-1, 0, 0], [0.0, -1.0, 1.0], [0.0, 5.0, 0.5])   # {(0, 1.0)}
    """
    mode, delta, rise = (np.asarray(a) for a in (mode, delta, rise))
    out = set()
    for k, _, sign, side in _sides(mode, delta, np.unique(mode[mode >= 0])):
        r = rise[side]
        if not (np.isfinite(r) & (r >= level)).any():
            out.add((int(k), sign))
    return out


def _sides(mode, delta, modes):
    """(k, j, sign, mask) for each measured side of each mode k in ``modes``: j = 0 (sign -1)
    or 1 (sign +1), mask the side's members."""
    for k in modes:
        for j, sign in enumerate((-1.0, 1.0)):
            side = (mode == k) & (np.sign(delta) == sign)
            if side.any():
                yield k, j, sign, side


def side_end(delta, rise, level: float = LEVEL) -> float:
    """Where a side's rise first reaches ``level``: |delta| [> 0] by linear interpolation from
    (0, 0) through the measured (|delta|, rise) in order of |delta|; past the farthest point,
    the quadratic through it (|delta| sqrt(level / rise)); inf where no point rises above 0.
    Non-finite rises (failed members) are left out.

    Example::

        side_end([1.0, 2.0], [1.0, 4.0])   # 2.0: a quadratic bowl with std 1
    """
    d = np.abs(np.asarray(delta, float))
    r = np.asarray(rise, float)
    ok = np.isfinite(r)
    d, r = d[ok], r[ok]
    order = np.argsort(d)
    d, r = d[order], r[order]
    prev_d, prev_r = 0.0, 0.0
    for dk, rk in zip(d, r, strict=True):
        if rk >= level:
            return float(prev_d + (dk - prev_d) * (level - prev_r) / (rk - prev_r))
        prev_d, prev_r = float(dk), max(float(rk), 0.0)
    if d.size == 0 or not r[-1] > 0:
        return math.inf
    return float(d[-1] * math.sqrt(level / r[-1]))


def side_ends(mode, delta, rise, n_modes: int, level: float = LEVEL) -> np.ndarray:
    """[n_modes, 2] each mode's (- side, + side) end (:func:`side_end` at ``level``); NaN for a
    mode not sliced, or a side the box cut to nothing."""
    mode, delta, rise = (np.asarray(a) for a in (mode, delta, rise))
    ends = np.full((n_modes, 2), np.nan)
    for k, j, _, side in _sides(mode, delta, range(n_modes)):
        ends[k, j] = side_end(delta[side], rise[side], level)
    return ends


def side_reach(mode, delta, n_modes: int) -> np.ndarray:
    """[n_modes, 2] the farthest |delta| each mode's (- side, + side) members reach (0 where a
    side has none): an end beyond it is extrapolated, not measured.

    Example::

        side_reach([-1, 0, 0, 0], [0.0, -1.0, 1.0, 2.0], 1)   # [[1.0, 2.0]]
    """
    mode, delta = np.asarray(mode), np.asarray(delta, float)
    reach = np.zeros((n_modes, 2))
    for k, j, _, side in _sides(mode, delta, range(n_modes)):
        reach[k, j] = float(np.abs(delta[side]).max())
    return reach


def sliced_eigenvalues(w, mode, delta, rise):
    """(w [m], width [m], ends [m, 2]): each sliced mode's eigenvalue min(w_k, 1 / std_k^2),
    std_k the larger side's end / 2 (0 where it is inf: unconstrained); width = std_k and
    ends = :func:`side_ends` (each |delta| > 0 or inf; NaN: not sliced, or a side the box cut
    to nothing). ``mode``, ``delta``, ``rise`` as :func:`slice_members` and the measured rise
    of -2 ln L, K_eff (chi2 - chi2 at u*).

    Example::

        sliced_eigenvalues([4.0], [0, 0], [-1.0, 1.0], [0.25, 0.25])   # ([0.25], [2.0], ...)
    """
    w = np.asarray(w, float).copy()
    ends = side_ends(mode, delta, rise, w.size)
    width = np.full(w.size, np.nan)
    for k in range(w.size):
        if not (np.asarray(mode) == k).any():
            continue
        measured = ends[k][~np.isnan(ends[k])]
        std = 0.5 * float(measured.max()) if measured.size else math.inf
        width[k] = std
        w[k] = 0.0 if not math.isfinite(std) else min(w[k], 1.0 / (std * std))
    return w, width, ends
