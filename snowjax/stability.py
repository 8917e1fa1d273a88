"""Critical time step of the explicit (leapfrog) scheme.

For an undamped oscillator the central-difference scheme is stable for dt < 2 / omega; with a
damping ratio beta the limit shrinks to dt < (2 / omega) (sqrt(1 + beta^2) - beta). The highest
frequency is bounded with the stiffest pair (contact and bond springs in parallel, shear
stiffness k_s = k_n / kappa, the disk's rotation making its tangential effective mass m/3), a
disk touching up to ``max_coordination`` neighbours (6 in 2D), and the lightest disk.
"""

from __future__ import annotations

import math

from .params import Config, ParameterError, Params

__all__ = ["critical_time_step", "check_time_step"]


def critical_time_step(config: Config, params: Params = Params(), max_coordination: int = 6):
    """Largest stable time step [s] of the leapfrog scheme (docs/MODEL.md §7).

    Uses the lightest disk (``config.r_min``, ``config.density``), the stiffest pair (contact
    and bond springs in parallel, from ``params``) and ``max_coordination`` neighbours.

    Example::

        critical_time_step(Config())  # 1.31e-4 s with the defaults
    """
    r = config.r_min
    m = config.density * math.pi * r * r
    kn = float(params.youngs_modulus)  # 2 min(r)/(r_i + r_j) <= 1
    kbn = float(params.bond_youngs_modulus) / (2 * r) * (2 * r)  # kb_n * A_b for equal radii
    kappa = float(params.stiffness_ratio)
    k_normal = kn + kbn
    k_shear = (kn + kbn) / kappa
    # Normal mode: reduced mass of two light disks, m/2; tangential mode: (m/3)/2.
    omega = max(math.sqrt(k_normal / (m / 2)), math.sqrt(k_shear / (m / 6)))
    omega *= math.sqrt(max_coordination)
    beta = max(float(params.damping_normal), float(params.damping_shear))
    return 2.0 / omega * (math.sqrt(1.0 + beta * beta) - beta)


def check_time_step(config: Config, params: Params = Params()) -> float:
    """Raise ParameterError if ``config.dt`` is above the stability limit; return the limit."""
    limit = critical_time_step(config, params)
    if config.dt > limit:
        raise ParameterError(
            f"time step dt = {config.dt:g} s is above the stability limit {limit:.3g} s for "
            f"E = {float(params.youngs_modulus):g} Pa, E_b = {float(params.bond_youngs_modulus):g}"
            f" Pa, r_min = {config.r_min} m; use dt <= {limit:.3g} s (default 1e-4 s)"
        )
    return limit
