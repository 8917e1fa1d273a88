"""Parameters of the model: differentiable leaves and static configuration.

``Params`` is a PyTree (``NamedTuple``) of scalars: every number that may be differentiated,
batched with ``vmap`` or changed in time by a schedule (anything with ``.at(t)``, such as
:class:`LinearRamp`). ``Config`` is a frozen, hashable dataclass passed as a static argument:
it fixes array shapes and compiled code, and changing it recompiles. SI units; 2D disks are
1 m long, so forces are per metre of depth. Defaults are the paper's Table 1. The eta numbers
map to (F_a, sigma_b) through <sigma> from the set-up (:func:`reference_stress`, stored in
every result): docs/MODEL.md §5.

Example::

    F_a, sigma_b = cohesion_from_eta(2.2, 0.9, reference_stress(total_mass, Config()), 0.04)
    params = Params(bond_force=F_a, bond_strength=sigma_b, ground_friction=0.4)
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax.numpy as jnp

__all__ = [
    "Params",
    "Config",
    "LinearRamp",
    "reference_stress",
    "cohesion_from_eta",
    "eta_from_cohesion",
    "validate_params",
    "check_settings",
    "ParameterError",
]


class ParameterError(ValueError):
    """A parameter or configuration value is outside what the model allows."""


class Params(NamedTuple):
    """Differentiable model parameters (scalars; arrays of equal shape under ``vmap``).

    Attributes:
      youngs_modulus: particle Young's modulus E [Pa]; k_n = E * 2 min(r_i, r_j) / (r_i + r_j).
      bond_youngs_modulus: bond Young's modulus E_b [Pa]; kb_n = E_b / (r_i + r_j) [Pa/m].
      stiffness_ratio: kappa = k_n / k_s (PFC's normal-to-shear ratio), also for bonds [-].
      friction: particle-particle Coulomb coefficient mu_p [-].
      ground_friction: particle-ground Coulomb coefficient mu_g [-], in [0, 1].
      damping_normal, damping_shear: dashpot critical-damping ratios beta_n, beta_s [-], [0, 1).
      bond_force: aggregation threshold F_a [N]: a bond forms when F_c > F_a.
      bond_strength: bond tensile strength sigma_b [Pa].
      shear_strength_ratio: tau_b / sigma_b [-] (paper: 0.5).
      gravity: |g| [m s-2].
      slope: slope angle theta [rad]; gravity is (g sin theta, -g cos theta) in the slope frame.
    """

    youngs_modulus: float = 1.0e6
    bond_youngs_modulus: float = 1.0e6
    stiffness_ratio: float = 0.5
    friction: float = 0.5
    ground_friction: float = 0.5
    damping_normal: float = 0.5
    damping_shear: float = 0.5
    bond_force: float = 3.8e3
    bond_strength: float = 4.7e2
    shear_strength_ratio: float = 0.5
    gravity: float = 9.81
    slope: float = math.radians(25.0)

    def at(self, time):  # noqa: ARG002 - same interface as schedules
        """Parameters at simulated time ``time`` [s]: constant parameters ignore it."""
        return self

    def astype(self, dtype) -> Params:
        return Params(*(jnp.asarray(v, dtype) for v in self))


class LinearRamp(NamedTuple):
    """Parameters changing linearly from ``start`` to ``end`` over ``[t0, t1]`` (paper Fig 10).

    Before ``t0`` the parameters are ``start``, after ``t1`` they are ``end``. Each field is
    interpolated linearly in its own units (the paper ramps sigma_b, F_a and mu_g linearly).
    """

    start: Params
    end: Params
    t0: float
    t1: float

    def at(self, time) -> Params:
        s = jnp.clip((time - self.t0) / (self.t1 - self.t0), 0.0, 1.0)
        return Params(*(a + s * (b - a) for a, b in zip(self.start, self.end, strict=True)))

    def astype(self, dtype) -> LinearRamp:
        return LinearRamp(
            self.start.astype(dtype),
            self.end.astype(dtype),
            jnp.asarray(self.t0, dtype),
            jnp.asarray(self.t1, dtype),
        )


_DP_MODES = (0, 1, 2, 3)
_GROUND_MASS = ("harmonic", "ball")
_FORMATION = ("every-step", "after-breakage")
_BONDED_DASHPOT = ("linear", "linear+bond")
_TIME_STEP = ("fixed", "pfc-auto")
_STEP_KERNEL = ("auto", "native", "xla")


@dataclasses.dataclass(frozen=True)
class Config:
    """Static configuration: shapes, time step, numerics. Hashable; changing it recompiles.

    Attributes:
      length, height: period along the slope L and height of the initial packing H [m].
      r_min, r_max: flowing-disk radii, uniform in [r_min, r_max] [m].
      ground_radius: r_g of the fixed ground disks [m]; length must be a multiple of 2 r_g.
      volume_fraction, n_particles: target packing fraction [-], or the number of flowing disks.
      density: particle density [kg m-3]. dtype: "float32" or "float64".
      dt: time step [s], below :func:`snowjax.stability.critical_time_step`; time_step:
        "fixed" (``dt``) or "pfc-auto" (``dt`` set to :func:`snowjax.stability.pfc_time_step`).
      skin: neighbour skin [m] (cutoff 2 r_max + skin); rebuild_safety: rebuild at
        (1 - rebuild_safety) skin, a full skin is an error.
      ground_skin: the skin [m] of a flowing disk's pairs with the ground disks (None:
        ``skin``); the ground never moves, so a plug sliding over it rebuilds once per
        (1 - rebuild_safety) ground_skin of slide (docs/MODEL.md §8).
      capacity_multiplier, row_headroom: head room of the table's cells (factor) and rows (slots).
      dp_mode: PFC dashpot mode 0-3 (default 2: no shear dashpot while sliding; MODEL.md §3).
      ground_damping_mass: "harmonic" (m_c = m_i m_g / (m_i + m_g)) or "ball" (m_c = m_i).
      max_overlap_ratio: overlap / smaller radius that counts as a runaway (MODEL.md §7).
      The paper's unstated choices (MODEL.md §4), each with today's reading as its default:
      bond_formation: "every-step", or "after-breakage" (a pair never re-forms in the step it
        broke); formation_interval: check formation every N steps (1: every step);
      bond_moment_factor: PFC's moment contribution factor in sigma, in [0, 1];
      bonded_dashpot: "linear" (k_n, k_s: PFC) or "linear+bond" (plus b kb_n A_b, b kb_s A_b).
      step_kernel: "auto" (default: the native kernel, :mod:`snowjax.native`, where it
        builds, else XLA with a warning), "native" or "xla"; the same arithmetic to
        round-off (in fp32, another realization of a chaotic flow), derivatives always from
        XLA.
    """

    length: float = 3.2
    height: float = 2.5
    r_min: float = 0.032
    r_max: float = 0.048
    ground_radius: float = 0.04
    volume_fraction: float = 0.85
    n_particles: int | None = None
    density: float = 500.0
    dt: float = 1.0e-4
    skin: float = 0.024
    ground_skin: float | None = 0.048
    capacity_multiplier: float = 1.5
    row_headroom: int = 1
    dp_mode: int = 2
    ground_damping_mass: str = "harmonic"
    dtype: str = "float32"
    rebuild_safety: float = 0.25
    max_overlap_ratio: float = 1.0
    bond_formation: str = "every-step"
    formation_interval: int = 1
    bond_moment_factor: float = 1.0
    bonded_dashpot: str = "linear"
    time_step: str = "fixed"
    step_kernel: str = "auto"

    def __post_init__(self):
        def positive(name):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ParameterError(f"Config.{name} must be a positive finite number, got {v!r}")

        for name in ("length", "height", "r_min", "r_max", "ground_radius", "density", "dt",
                     "skin", "capacity_multiplier"):
            positive(name)
        if self.ground_skin is not None:
            positive("ground_skin")
        if self.r_max < self.r_min:
            raise ParameterError(
                f"Config.r_max ({self.r_max}) must be >= Config.r_min ({self.r_min})"
            )
        if not 0.0 < self.volume_fraction <= 0.9:
            raise ParameterError(
                f"Config.volume_fraction must be in (0, 0.9], got {self.volume_fraction}"
            )
        if self.n_particles is not None and int(self.n_particles) <= 0:
            raise ParameterError(f"Config.n_particles must be positive, got {self.n_particles}")
        ratio = self.length / (2.0 * self.ground_radius)
        if abs(ratio - round(ratio)) > 1e-6:
            raise ParameterError(
                f"Config.length ({self.length} m) must be an integer multiple of the ground-disk "
                f"diameter 2 r_g = {2 * self.ground_radius} m so that the ground row is periodic"
            )
        if not (isinstance(self.row_headroom, int) and self.row_headroom >= 0):
            raise ParameterError(
                f"Config.row_headroom must be a non-negative integer, got {self.row_headroom!r}")
        if self.dp_mode not in _DP_MODES:
            raise ParameterError(f"Config.dp_mode must be one of {_DP_MODES}, got {self.dp_mode}")
        if self.ground_damping_mass not in _GROUND_MASS:
            raise ParameterError(
                f"Config.ground_damping_mass must be one of {_GROUND_MASS}, "
                f"got {self.ground_damping_mass!r}"
            )
        if self.dtype not in ("float32", "float64"):
            raise ParameterError(f"Config.dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.bond_formation not in _FORMATION:
            raise ParameterError(f"Config.bond_formation must be one of {_FORMATION}, got "
                                 f"{self.bond_formation!r}")
        if not (isinstance(self.formation_interval, int) and self.formation_interval >= 1):
            raise ParameterError("Config.formation_interval must be an integer >= 1 (steps), "
                                 f"got {self.formation_interval!r}")
        if not 0.0 <= self.bond_moment_factor <= 1.0:
            raise ParameterError("Config.bond_moment_factor must be in [0, 1], got "
                                 f"{self.bond_moment_factor!r}")
        if self.bonded_dashpot not in _BONDED_DASHPOT:
            raise ParameterError(f"Config.bonded_dashpot must be one of {_BONDED_DASHPOT}, got "
                                 f"{self.bonded_dashpot!r}")
        if self.time_step not in _TIME_STEP:
            raise ParameterError(f"Config.time_step must be one of {_TIME_STEP}, got "
                                 f"{self.time_step!r}")
        if self.step_kernel not in _STEP_KERNEL:
            raise ParameterError(f"Config.step_kernel must be one of {_STEP_KERNEL}, got "
                                 f"{self.step_kernel!r}")
        if self.time_step == "pfc-auto":
            from .stability import pfc_time_step

            object.__setattr__(self, "dt", pfc_time_step(self))
        if not 0.0 <= self.rebuild_safety < 1.0:
            raise ParameterError(
                f"Config.rebuild_safety must be in [0, 1), got {self.rebuild_safety}"
            )

    @property
    def r_mean(self) -> float:
        return 0.5 * (self.r_min + self.r_max)

    @property
    def cutoff(self) -> float:
        return 2.0 * self.r_max + self.skin

    @property
    def n_ground(self) -> int:
        return int(round(self.length / (2.0 * self.ground_radius)))

    def replace(self, **changes) -> Config:
        return dataclasses.replace(self, **changes)


def reference_stress(total_mass: float, config: Config, params: Params = Params()) -> float:
    """Depth-averaged lithostatic stress <sigma> = M g cos(theta) / (2 L) [Pa].

    Args:
      total_mass: mass of the flowing disks per metre of depth [kg].
    """
    weight = total_mass * params.gravity * math.cos(float(params.slope))
    return float(weight / (2.0 * config.length))


def cohesion_from_eta(eta_a, eta_f, sigma_ref: float, r_mean: float):
    """(eta_a, eta_f) -> (F_a [N], sigma_b [Pa]) through paper Eqs 3-4 (differentiable).

    Raises ParameterError for eta outside (0, inf) when called with concrete values.
    """
    for name, v in (("eta_a", eta_a), ("eta_f", eta_f)):
        try:
            fv = float(v)
        except (TypeError, ValueError):  # traced value: no check possible
            continue
        if not (fv > 0 and math.isfinite(fv)):
            raise ParameterError(f"{name} must be in (0, inf), got {v!r}")
    area = 2.0 * r_mean
    return sigma_ref * area / eta_a, sigma_ref / eta_f


def eta_from_cohesion(bond_force, bond_strength, sigma_ref: float, r_mean: float):
    """(F_a, sigma_b) -> (eta_a, eta_f); inverse of :func:`cohesion_from_eta`."""
    return sigma_ref * 2.0 * r_mean / bond_force, sigma_ref / bond_strength


def validate_params(p: Params) -> None:
    """Raise ParameterError naming the first impossible value (concrete parameters only)."""
    rules = {
        "youngs_modulus": (lambda v: v > 0, "> 0 Pa"),
        "bond_youngs_modulus": (lambda v: v > 0, "> 0 Pa"),
        "stiffness_ratio": (lambda v: v > 0, "> 0"),
        "friction": (lambda v: 0 <= v <= 10, "in [0, 10]"),
        "ground_friction": (lambda v: 0 <= v <= 1, "in [0, 1]"),
        "damping_normal": (lambda v: 0 <= v < 1, "in [0, 1)"),
        "damping_shear": (lambda v: 0 <= v < 1, "in [0, 1)"),
        "bond_force": (lambda v: v > 0, "> 0 N"),
        "bond_strength": (lambda v: v > 0, "> 0 Pa"),
        "shear_strength_ratio": (lambda v: v > 0, "> 0"),
        "gravity": (lambda v: v >= 0, ">= 0 m s-2"),
        "slope": (lambda v: -math.pi / 2 < v < math.pi / 2, "in (-pi/2, pi/2) rad"),
    }
    for name, (ok, allowed) in rules.items():
        v = getattr(p, name)
        try:
            fv = float(v)
        except (TypeError, ValueError):
            continue
        if not math.isfinite(fv) or not ok(fv):
            raise ParameterError(f"Params.{name} must be {allowed}, got {v!r}")


PER_MEMBER = ("bond_force", "bond_strength", "ground_friction")
"""Params that each run sets from its own (eta_a, eta_f, mu_g), so no reading may set them."""


def check_settings(config: dict, params: dict) -> None:
    """Raise ValueError for a reading (``--set``) that names no Config or Params field, or a
    Params field that each run sets itself (:data:`PER_MEMBER`).

    Example::

        check_settings({"bond_moment_factor": 0.5}, {"stiffness_ratio": 2.0})   # passes
    """
    unknown = sorted(set(config) - set(Config.__dataclass_fields__)) + sorted(
        f"params.{k}" for k in set(params) - set(Params._fields))
    if unknown:
        raise ValueError(f"unknown setting(s) {unknown}; Config fields: "
                         f"{sorted(Config.__dataclass_fields__)}; Params fields: "
                         f"{sorted(Params._fields)}")
    taken = sorted(set(PER_MEMBER) & set(params))
    if taken:
        raise ValueError(f"params {taken} are set by each job or member from its eta_a, "
                         "eta_f, mu_g")
