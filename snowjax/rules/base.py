"""The bond-rule interface: how bonds form and break.

A rule maps the current bond state b in [0, 1] (1 = fully bonded) and the loads on a contact to
the new state, in two stages evaluated every step:

  kept = min(b, survival(sigma, tau, sigma_b, tau_b))           (fragmentation)
  new  = max(kept, formation(F_c, F_a) * can_bond * touching)   (aggregation)

The min / max form makes the state a function of the *extremes* of the load history, not of the
number of steps taken, so the result depends on the time step no more than the exact rule does
(a per-step multiplicative decay would not have that property). Stored beam forces are rescaled
by kept / new so that a newly formed fraction of a bond starts from zero load, as PFC's bonds do.

Implementations: :class:`snowjax.rules.exact.ExactRule` (hard thresholds, PFC) and
:class:`snowjax.rules.smooth.SmoothRule` (logistic surrogates; the exact rule is its zero-width
limit). A rule is a PyTree (NamedTuple) so that its width can be a traced parameter.
"""

from typing import Protocol


class BondRule(Protocol):
    def survival(self, sigma, tau, sigma_b, tau_b):
        """Fraction of a bond that can survive the stresses (sigma, tau) [Pa]; in [0, 1]."""

    def formation(self, contact_force, bond_force):
        """Bonded fraction that the contact force F_c [N] can create against F_a [N]; in [0, 1]."""
