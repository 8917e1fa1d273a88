"""The bond-rule interface: how bonds form and break.

A rule maps the bond state b in [0, 1] (1 = bonded) and a contact's loads to the new state,
in two stages evaluated every step::

  kept = min(b, survival(sigma, tau, sigma_b, tau_b))           (fragmentation)
  new  = max(kept, formation(F_c, F_a) * can_bond * touching)   (aggregation)

Stored beam loads are kept while kept > 0 and reset when the bond breaks whole, so a bond
formed after a break starts unloaded (PFC); why not a kept / new rescaling: docs/MODEL.md §4.
Implementations: :class:`snowjax.rules.exact.ExactRule` (hard thresholds) and
:class:`snowjax.rules.smooth.SmoothRule` (logistic; the exact rule is its zero-width limit).
A rule is a PyTree (NamedTuple), so its width can be traced. Why min / max: docs/MODEL.md §6.
"""

from typing import Protocol


class BondRule(Protocol):
    def survival(self, sigma, tau, sigma_b, tau_b):
        """Fraction of a bond that can survive the stresses (sigma, tau) [Pa]; in [0, 1]."""

    def formation(self, contact_force, bond_force):
        """Bonded fraction that the contact force F_c [N] can create against F_a [N]; in [0, 1]."""
