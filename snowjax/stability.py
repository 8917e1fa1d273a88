"""Critical time step of the explicit (leapfrog) scheme.

For an undamped oscillator the central-difference scheme is stable for dt < 2 / omega; with a
damping ratio beta the limit shrinks to dt < (2 / omega) (sqrt(1 + beta^2) - beta). The highest
frequency is bounded with the stiffest pair (contact and bond springs in parallel, shear
stiffness k_s = k_n / kappa, the disk's rotation making its tangential effective mass m/3), a
disk touching up to ``max_coordination`` neighbours (6 in 2D), and the lightest disk.

:func:`pfc_time_step` is PFC's automatic rule instead (``Config(time_step="pfc-auto")``):
0.8 sqrt(m / k) per translational and rotational degree of freedom, with k the sum of the
stiffnesses of the disk's contacts; docs/MODEL.md §7 compares the two.
"""

from __future__ import annotations

import math

from .params import Config, ParameterError, Params

__all__ = ["critical_time_step", "check_time_step", "pfc_time_step", "PFC_SAFETY_FACTOR"]

PFC_SAFETY_FACTOR = 0.8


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


def pfc_time_step(config: Config, params: Params = Params(), coordination: int = 4) -> float:
    """PFC's automatic time step [s] for the stiffest state a disk reaches here.

    0.8 min(sqrt(m / k_t), sqrt(I / k_r)) for the lightest disk (``config.r_min``) with
    ``coordination`` bonded contacts: k_t sums their normal and shear springs, contact and
    bond (k_n + k_s + kb_n A_b + kb_s A_b each); k_r their shear springs times r^2 plus the
    bonds' bending stiffness kb_n I_b (I_b = 2 r^3 / 3). With the defaults: 1.72e-4 s.

    Example::

        Config(time_step="pfc-auto").dt  # 1.72e-4 s
    """
    r = config.r_min
    m = config.density * math.pi * r * r
    inertia = 0.5 * m * r * r
    kappa = float(params.stiffness_ratio)
    kn = float(params.youngs_modulus)
    kbn_area = float(params.bond_youngs_modulus)  # kb_n A_b = E_b / (2 r) * 2 r
    k_t = coordination * (kn + kn / kappa + kbn_area + kbn_area / kappa)
    bending = float(params.bond_youngs_modulus) / (2 * r) * (2.0 * r ** 3 / 3.0)
    k_r = coordination * ((kn + kbn_area) / kappa * r * r + bending)
    return PFC_SAFETY_FACTOR * min(math.sqrt(m / k_t), math.sqrt(inertia / k_r))


def check_time_step(config: Config, params: Params = Params()) -> float:
    """Raise ParameterError if ``config.dt`` is above the stability limit; return the limit.

    With ``config.time_step == "pfc-auto"`` the step is PFC's rule, for ``params``' stiffnesses,
    and the limit returned is that rule's (the runaway and NaN checks still guard the run)."""
    if config.time_step == "pfc-auto":
        auto = pfc_time_step(config, params)
        if not math.isclose(config.dt, auto, rel_tol=1e-9):
            raise ParameterError(
                f"time_step 'pfc-auto' gave dt = {config.dt:.4g} s for the default stiffnesses, "
                f"but these parameters need {auto:.4g} s; set Config.dt = {auto:.4g} s with "
                "time_step 'fixed'")
        return auto
    limit = critical_time_step(config, params)
    if config.dt > limit:
        raise ParameterError(
            f"time step dt = {config.dt:g} s is above the stability limit {limit:.3g} s for "
            f"E = {float(params.youngs_modulus):g} Pa, E_b = {float(params.bond_youngs_modulus):g}"
            f" Pa, r_min = {config.r_min} m; use dt <= {limit:.3g} s (default 1e-4 s)"
        )
    return limit
