"""Pair interactions: the contact laws of :mod:`snowjax.contact` mapped over all pair slots.

For a pair (i, j) with centre distance d and unit normal n = (x_i - x_j) / d (minimum image in
x), tangent t = (-n_y, n_x), overlap delta = r_i + r_j - d and contact point at mid-overlap
(lever arms a_i = r_i - delta/2, a_j = r_j - delta/2), the relative velocity of i with respect
to j at the contact point is

    v_rel = (v_i - v_j) - (a_i omega_i + a_j omega_j) t,   v_n = v_rel . n,  v_t = v_rel . t.

The force on i is F = F_n n + F_s t (and -F on j); the torques are -a_i F_s on i and -a_j F_s
on j, plus the bond moment M_b on i and -M_b on j: linear and angular momentum are conserved
exactly (the lever arms add up to d). The laws and their assembly: docs/MODEL.md §3-4.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax.numpy as jnp

from .contact import (
    bond_geometry,
    bond_increment,
    bond_stresses,
    coulomb_shear,
    dashpot_coefficient,
    normal_spring_force,
    normal_stiffness,
    reduced_mass,
    shear_stiffness,
)
from .params import Config, Params
from .state import ContactHistory, System

__all__ = ["BOND_FLOOR", "PairEnd", "PairResult", "PairTerms", "pair_interactions", "pair_law",
           "safe_norm"]

BOND_FLOOR = 1e-6
"""Bond states at or below this are set to 0 (broken); see :func:`pair_interactions`."""


def safe_norm(x, y, eps):
    """sqrt(x^2 + y^2) with a finite gradient at (0, 0), where it returns ``eps``."""
    sq = x * x + y * y
    ok = sq > eps * eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), eps)


class PairResult(NamedTuple):
    history: ContactHistory  # updated history [C]
    force: object  # [C, 2] force on i from j (contact + bond) [N]
    torque_i: object  # [C] N m
    torque_j: object  # [C] N m
    branch: object  # [C, 2] x_i - x_j (minimum image) [m]
    touching: object  # [C] bool, overlap > 0
    active: object  # [C] bool, touching or bonded
    normal_force: object  # [C] total normal force of the linear contact [N]
    shear_force: object  # [C] total shear force of the linear contact [N]
    sliding: object  # [C] bool
    overlap: object  # [C] m
    sigma: object  # [C] bond tensile stress [Pa]
    tau: object  # [C] bond shear stress [Pa]
    overlap_ratio: object  # [C] overlap / min(r_i, r_j)


class PairEnd(NamedTuple):
    """One end of a batch of pairs: arrays of one shape (any), one entry per pair."""

    vx: Any  # m s-1
    vy: Any  # m s-1
    omega: Any  # rad s-1
    radius: Any  # m
    mass: Any  # kg (per m of depth)
    mobile: Any  # bool


class PairTerms(NamedTuple):
    """:func:`pair_law` output, components kept apart (shape of the pair batch)."""

    history: ContactHistory
    fx: Any  # force on i from j (contact + bond) [N]
    fy: Any
    torque_i: Any  # N m
    torque_j: Any  # N m
    touching: Any
    active: Any
    normal_force: Any
    shear_force: Any
    sliding: Any
    overlap: Any
    sigma: Any
    tau: Any
    overlap_ratio: Any


def pair_interactions(position, velocity, omega, history: ContactHistory, pairs, system: System,
                      params: Params, config: Config, rule, displacement,
                      step=None) -> PairResult:
    """Evaluate every pair slot of a pair list and advance its history by one time step.

    Args:
      position [N,2] m, velocity [N,2] m s-1, omega [N] rad s-1: disks at time t (velocities at
        t - dt/2, leapfrog). history: ContactHistory [C]. pairs [2, C] int (index N = empty).
      rule: a bond rule (:mod:`snowjax.rules`). step: the step index [] int, for
        ``Config.formation_interval`` (None: formation is checked).
    """
    n = position.shape[0]
    i, j = pairs[0], pairs[1]
    ic, jc = jnp.where(i < n, i, 0), jnp.where(j < n, j, 0)

    def end(k):
        return PairEnd(velocity[k, 0], velocity[k, 1], omega[k], system.radius[k],
                       system.mass[k], system.mobile[k])

    branch = displacement(position[ic], position[jc])
    t = pair_law(branch[:, 0], branch[:, 1], end(ic), end(jc), i < n, history, params, config,
                 rule, step=step)
    return PairResult(t.history, jnp.stack([t.fx, t.fy], axis=-1), t.torque_i, t.torque_j, branch,
                      t.touching, t.active, t.normal_force, t.shear_force, t.sliding, t.overlap,
                      t.sigma, t.tau, t.overlap_ratio)


def pair_law(bx, by, a: PairEnd, b: PairEnd, valid, history: ContactHistory, params: Params,
             config: Config, rule, stage=None, step=None) -> PairTerms:
    """The contact and bond law of a batch of pairs (i, j), elementwise over any shape.

    Args:
      bx, by: branch vector x_i - x_j (minimum image) [m]; a, b: the ends i and j; valid: False
        for padding; history: the pairs' ContactHistory. Returns the force on i (minus that on
        j), both torques and the advanced history.
      stage: optional ``stage(fn, *operands) -> fn(*operands)`` that runs the law's first two
        stages (kinematics, loads); the table step passes one that computes each stage into
        buffers (see ``snowjax.step``). Values are unchanged.
      step: the step index [] int (``Config.formation_interval``; None: formation is checked).
    """
    run = stage or (lambda fn, *args: fn(*args))
    kin = run(_kinematics, bx, by, a, b)
    loads = run(functools.partial(_loads, config=config, rule=rule, step=step), kin, a, b, valid,
                history, params)
    return _outputs(kin, loads, a, b, valid, bx.dtype)


class _Kinematics(NamedTuple):
    nx: Any
    ny: Any
    overlap: Any
    v_n: Any
    v_t: Any


class _Loads(NamedTuple):
    fn: Any
    fs: Any
    fs_spring: Any
    sliding: Any
    kept: Any
    bond: Any
    fb_n: Any
    fb_s: Any
    m_b: Any
    sigma: Any
    tau: Any


def _kinematics(bx, by, a: PairEnd, b: PairEnd) -> _Kinematics:
    dist = safe_norm(bx, by, 1e-9)
    nx, ny = bx / dist, by / dist
    tx, ty = -ny, nx
    overlap = a.radius + b.radius - dist
    arm_i = a.radius - 0.5 * overlap
    arm_j = b.radius - 0.5 * overlap
    spin = arm_i * a.omega + arm_j * b.omega
    vrx = (a.vx - b.vx) - spin * tx
    vry = (a.vy - b.vy) - spin * ty
    return _Kinematics(nx, ny, overlap, vrx * nx + vry * ny, vrx * tx + vry * ty)


def _loads(kin: _Kinematics, a: PairEnd, b: PairEnd, valid, history: ContactHistory,
           params: Params, config: Config, rule, step=None) -> _Loads:
    dt = config.dt
    r_i, r_j = a.radius, b.radius
    m_i, m_j = a.mass, b.mass
    ground = ~(a.mobile & b.mobile)
    overlap, v_n, v_t = kin.overlap, kin.v_n, kin.v_t
    touching = (overlap > 0) & valid
    # --- linear contact ---------------------------------------------------------------------
    k_n = normal_stiffness(r_i, r_j, params.youngs_modulus)
    k_s = shear_stiffness(k_n, params.stiffness_ratio)
    if config.ground_damping_mass == "harmonic":
        m_c = reduced_mass(m_i, m_j)
    else:  # "ball": the mobile disk's own mass against the fixed ground
        m_c = jnp.where(ground, jnp.where(a.mobile, m_i, m_j), reduced_mass(m_i, m_j))
    geom = bond_geometry(r_i, r_j, params.bond_youngs_modulus, params.stiffness_ratio)
    k_n_damp, k_s_damp = k_n, k_s
    if config.bonded_dashpot == "linear+bond":  # the dashpot also sees the bond's stiffness
        k_n_damp = k_n + history.bond * geom.k_n
        k_s_damp = k_s + history.bond * geom.k_s
    fn_spring = jnp.where(touching, normal_spring_force(overlap, k_n), 0.0)
    fn_damp = -dashpot_coefficient(params.damping_normal, m_c, k_n_damp) * v_n
    fn = jnp.where(touching, fn_spring + fn_damp, 0.0)
    if config.dp_mode in (1, 3):
        fn = jnp.maximum(fn, 0.0)

    mu = jnp.where(ground, params.ground_friction, params.friction)
    fs_spring, sliding = coulomb_shear(history.shear, k_s, v_t, dt, mu, fn_spring)
    fs_spring = jnp.where(touching, fs_spring, 0.0)  # the spring resets when the contact opens
    sliding = sliding & touching
    fs_damp = -dashpot_coefficient(params.damping_shear, m_c, k_s_damp) * v_t
    if config.dp_mode in (2, 3):
        fs_damp = jnp.where(sliding, 0.0, fs_damp)
    fs = jnp.where(touching, fs_spring + fs_damp, 0.0)

    # --- parallel bond ----------------------------------------------------------------------
    fb_n, fb_s, m_b = bond_increment(history.bond_normal, history.bond_shear, history.bond_moment,
                                     geom, v_n, v_t, a.omega, b.omega, dt)
    sigma, tau = bond_stresses(fb_n, fb_s, m_b, geom, config.bond_moment_factor)
    sigma_b = params.bond_strength
    tau_b = params.shear_strength_ratio * params.bond_strength
    kept = jnp.minimum(history.bond, rule.survival(sigma, tau, sigma_b, tau_b))
    kept = jnp.where(valid, kept, 0.0)
    contact_force = jnp.sqrt(fn * fn + fs * fs)
    can_bond = touching & ~ground
    formed = jnp.where(can_bond, rule.formation(contact_force, params.bond_force), 0.0)
    # Bond states below BOND_FLOOR are broken (exactly 0). The smooth rules' logistic tails never
    # reach 0 in floating point, and a remnant of 1e-31 would keep a separated pair "bonded"
    # (and trip the lost-bond check at the next rebuild) while carrying no load. The exact rule
    # (states 0 or 1) is unaffected; the dropped contributions are below 1e-6 of a bond.
    kept = jnp.where(kept > BOND_FLOOR, kept, 0.0)
    if config.bond_formation == "after-breakage":  # the part that broke now cannot re-form now
        formed = formed * (1.0 - (history.bond - kept))
    if config.formation_interval > 1 and step is not None:
        formed = jnp.where(step % config.formation_interval == 0, formed, 0.0)
    formed = jnp.where(formed > BOND_FLOOR, formed, 0.0)
    bond = jnp.maximum(kept, formed)
    return _Loads(fn, fs, fs_spring, sliding, kept, bond, fb_n, fb_s, m_b, sigma, tau)


def _outputs(kin: _Kinematics, ld: _Loads, a: PairEnd, b: PairEnd, valid, dtype) -> PairTerms:
    nx, ny, overlap = kin.nx, kin.ny, kin.overlap
    tx, ty = -ny, nx
    touching = (overlap > 0) & valid
    arm_i = a.radius - 0.5 * overlap
    arm_j = b.radius - 0.5 * overlap
    kept, bond = ld.kept, ld.bond
    # Forces applied now: the surviving fraction of the beam, each part at the stored load.
    # The stored load is the load of the part that carries it: it is kept while any part
    # survives and reset only when the bond has broken whole (kept = 0), so a bond that forms
    # after a complete break starts unloaded. The rule's states 0 and 1 give PFC's update; a
    # kept / new rescaling instead makes the smooth rule's tangent grow by ~1/w per step
    # (docs/MODEL.md section 4, docs/RESULTS.md "Gradient horizon").
    fb_n_now, fb_s_now, m_b_now = kept * ld.fb_n, kept * ld.fb_s, kept * ld.m_b
    scale = (kept > 0.0).astype(kept.dtype)
    new_history = ContactHistory(
        shear=ld.fs_spring,
        bond=bond.astype(dtype),
        bond_normal=(scale * ld.fb_n).astype(dtype),
        bond_shear=(scale * ld.fb_s).astype(dtype),
        bond_moment=(scale * ld.m_b).astype(dtype),
    )
    f_normal = ld.fn + fb_n_now
    f_shear = ld.fs + fb_s_now
    fx = jnp.where(valid, f_normal * nx + f_shear * tx, 0.0)
    fy = jnp.where(valid, f_normal * ny + f_shear * ty, 0.0)
    torque_i = jnp.where(valid, -arm_i * f_shear + m_b_now, 0.0)
    torque_j = jnp.where(valid, -arm_j * f_shear - m_b_now, 0.0)
    active = touching | (bond > 0)
    return PairTerms(new_history, fx, fy, torque_i, torque_j, touching, active, ld.fn, ld.fs,
                     ld.sliding, jnp.where(valid, overlap, 0.0), ld.sigma, ld.tau,
                     jnp.where(valid, overlap / jnp.minimum(a.radius, b.radius), 0.0))
