"""How much load the bonds of a final state carry: the mechanism behind the cohesive scenarios
(``docs/REPRODUCE.md``, "Disagreements").

:func:`bond_load` reads the ``final_*`` variables of a ``snowjax run`` or ``reproduce`` file and
returns, over its bonded pairs: the share that carries any force or moment, the median and 99th
percentile of the tensile stress over the strength (sigma / sigma_b), and the bending share of
the tensile stress of the highly loaded bonds (sigma >= sigma_b / 2).

Example::

    bond_load(xr.open_dataset("docs/reproduce/scenario_2.nc"))["loaded_fraction"]
"""

from __future__ import annotations

import numpy as np

__all__ = ["bond_load"]

HIGH = 0.5
"""sigma / sigma_b at and above which a bond counts as highly loaded [-]."""


def bond_load(ds) -> dict:
    """Bond-load statistics of ``ds``'s final state (a Dataset with ``final_pairs``,
    ``final_bond``, ``final_bond_normal`` [N], ``final_bond_moment`` [N m], ``final_radius``
    [m] and the ``param_*``/``config_*`` attributes); nan where there is no bond."""
    pairs = np.asarray(ds["final_pairs"].values)
    radius = np.asarray(ds["final_radius"].values, float)
    n = radius.shape[0]
    bonded = (np.asarray(ds["final_bond"].values) > 0.5) & (pairs[0] < n) & (pairs[1] < n)
    i, j = pairs[0, bonded], pairs[1, bonded]
    fb_n = np.asarray(ds["final_bond_normal"].values, float)[bonded]
    m_b = np.asarray(ds["final_bond_moment"].values, float)[bonded]
    factor = float(ds.attrs.get("config_bond_moment_factor", 1.0))
    r_b = np.minimum(radius[i], radius[j])
    area, inertia = 2.0 * r_b, (2.0 / 3.0) * r_b**3
    tension, bending = -fb_n / area, factor * np.abs(m_b) * r_b / inertia
    ratio = (tension + bending) / float(ds.attrs["param_bond_strength"])
    high = ratio >= HIGH
    share = bending[high] / (np.abs(tension[high]) + bending[high]) if high.any() else []
    nan = float("nan")
    return dict(
        n_bonds=int(bonded.sum()),
        loaded_fraction=float(np.mean((fb_n != 0) | (m_b != 0))) if bonded.any() else nan,
        median_stress_ratio=float(np.median(ratio)) if bonded.any() else nan,
        p99_stress_ratio=float(np.percentile(ratio, 99)) if bonded.any() else nan,
        high_fraction=float(np.mean(high)) if bonded.any() else nan,
        bending_share_high=float(np.mean(share)) if high.any() else nan)
