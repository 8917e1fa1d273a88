"""Smooth surrogate bond rules (logistic in the load-to-strength ratio)::

  survival  = s((1 - sigma / sigma_b) / w) * s((1 - tau / tau_b) / w)
  formation = s((F_c / F_a - 1) / w)

s is the logistic function and w the dimensionless relative width: w = 0.05 spreads the
threshold over about +-5 % of the strength; w -> 0 gives the exact rule. The pair law sets
states at or below ``snowjax.forces.BOND_FLOOR`` to 0. The limit w -> 0: docs/MODEL.md §6;
choosing w: docs/NOTES.md §3; measured per flow: docs/RESULTS.md ("Exact versus surrogate").

Example::

    SmoothRule(0.05).formation(jnp.array([90.0, 110.0]), 100.0)  # [0.12, 0.88]
"""

from typing import NamedTuple

import jax


class SmoothRule(NamedTuple):
    """Logistic bond rule of relative width ``width`` [-] (> 0; a traceable leaf)."""

    width: float = 0.05

    def survival(self, sigma, tau, sigma_b, tau_b):
        w = self.width
        return jax.nn.sigmoid((1.0 - sigma / sigma_b) / w) * jax.nn.sigmoid((1.0 - tau / tau_b) / w)

    def formation(self, contact_force, bond_force):
        return jax.nn.sigmoid((contact_force / bond_force - 1.0) / self.width)
