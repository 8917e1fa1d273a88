"""Exact PFC-style bond rules: hard thresholds.

Breakage when sigma >= sigma_b or tau >= tau_b; formation when F_c > F_a (strictly).
"""

from typing import NamedTuple


class ExactRule(NamedTuple):
    """Hard thresholds: states 0 or 1 (docs/MODEL.md §4)."""

    def survival(self, sigma, tau, sigma_b, tau_b):
        return ((sigma < sigma_b) & (tau < tau_b)).astype(sigma.dtype)

    def formation(self, contact_force, bond_force):
        return (contact_force > bond_force).astype(contact_force.dtype)
