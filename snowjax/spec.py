"""What defines a run: :class:`RunSpec` (all of it is written into the result file)."""

from __future__ import annotations

import dataclasses
import math

from .params import Config, ParameterError, Params
from .setup import Start

__all__ = ["RunSpec"]


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """A run: parameters, set-up, rule and protocol.

    Args:
      eta_a, eta_f: aggregation and fragmentation numbers, in (0, inf) [-].
      ground_friction: mu_g in [0, 1] [-].
      start: the start options (:class:`snowjax.setup.Start`).
      seed: packing seed.
      config: the static configuration.
      rule: ``"exact"`` or ``"smooth"``; width: the smooth rule's width w [-].
      t_min, t_max: the steady-state test starts at t_min and gives up at t_max [s].
      record_interval: chunk length and snapshot interval [s]; record_duration [s].
      steady_window, steady_tolerance: the plateau test (:func:`snowjax.rollout.steady_state`).
      name: a label; params: the other Table 1 values (F_a, sigma_b, mu_g come from the fields).
      sigma_ref: <sigma> [Pa] that turns (eta_a, eta_f) into (F_a, sigma_b); None: the set-up's
        lithostatic estimate M g cos(theta) / (2 L); a number, e.g. the depth-averaged stress
        measured in the steady flow (:func:`snowjax.sigma_loop.calibrate_sigma`), is used as is.

    Example::

        RunSpec(eta_a=0.1, eta_f=10, ground_friction=0.5, start=Start(v_ini=1.0))
    """

    eta_a: float = 0.1
    eta_f: float = 10.0
    ground_friction: float = 0.5
    start: Start = Start(v_ini=1.0)
    seed: int = 0
    config: Config = Config()
    rule: str = "exact"
    width: float = 0.05
    t_min: float = 10.0
    t_max: float = 150.0
    record_interval: float = 0.1
    record_duration: float = 10.0
    steady_window: float = 10.0
    steady_tolerance: float = 0.03
    name: str = "custom"
    params: Params = Params()
    sigma_ref: float | None = None

    def __post_init__(self):
        for nm in ("eta_a", "eta_f"):
            v = getattr(self, nm)
            if not (v > 0 and math.isfinite(v)):
                raise ParameterError(f"{nm} must be in (0, inf), got {v}")
        if not 0.0 <= self.ground_friction <= 1.0:
            raise ParameterError(
                f"ground friction mu_g must be in [0, 1], got {self.ground_friction}")
        for nm in ("record_interval", "record_duration", "t_max"):
            if not getattr(self, nm) > 0:
                raise ParameterError(f"{nm} must be > 0 s, got {getattr(self, nm)}")
        if self.sigma_ref is not None and not (self.sigma_ref > 0 and math.isfinite(
                self.sigma_ref)):
            raise ParameterError(f"sigma_ref must be None (lithostatic) or in (0, inf) Pa, got "
                                 f"{self.sigma_ref}")
        if self.t_min < 0 or self.t_min > self.t_max:
            raise ParameterError(f"t_min must be in [0, t_max={self.t_max}], got {self.t_min}")
