"""Smooth surrogate bond rules (logistic in the load-to-strength ratio).

  survival  = s((1 - sigma / sigma_b) / w) * s((1 - tau / tau_b) / w)
  formation = s((F_c / F_a - 1) / w)

with s the logistic function and w the relative width ("temperature"). Writing the argument as
a *ratio* makes w dimensionless and the same for every contact whatever the flow's stress level:
w = 0.05 smears the threshold over about +-5 % of the strength (the transition from 12 % to 88 %
of the logistic spans 4 w). As w -> 0 each factor tends to the exact indicator pointwise away
from the threshold, with error exp(-|1 - x| / w) at load ratio x: exponentially fast at fixed
distance, and the measure of the region where the error exceeds epsilon shrinks linearly in w.
Pick w small compared with the relative spread of contact stresses in the flow (a few per cent)
for fidelity, larger (0.1 - 0.3) for smoother gradients in parameter space.

The logistic tails never reach 0 in floating point, so the pair law (``snowjax.forces``) sets
bond states at or below ``BOND_FLOOR`` = 1e-6 to exactly 0 (broken): without it a separated pair
kept a remnant state of ~1e-31 that could never decay. With the floor, a bond is broken once its
load ratio passes 1 + 13.8 w (survival < 1e-6); a formation fraction below 1e-6 is not created.
Measured per flow (tests/test_exact_vs_surrogate.py, ~200 disks, three packings): w = 0.01 gives
the exact rule's bond count and profile within the seed spread; w = 0.5 gives 20 times more bond
state and a 0.3 m/s slower surface.
"""

from typing import NamedTuple

import jax


class SmoothRule(NamedTuple):
    width: float = 0.05

    def survival(self, sigma, tau, sigma_b, tau_b):
        w = self.width
        return jax.nn.sigmoid((1.0 - sigma / sigma_b) / w) * jax.nn.sigmoid((1.0 - tau / tau_b) / w)

    def formation(self, contact_force, bond_force):
        return jax.nn.sigmoid((contact_force / bond_force - 1.0) / self.width)
