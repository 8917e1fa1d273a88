"""The fit's last stage: the misfit's bowl at the best iterate, the direction slices, the claims
and their uncertainties, written into the fit's Dataset and its log.

The steps, each derived in ``docs/INVERSION.md``: the best start's best iterate u*; a curvature
batch around it and a quadratic fitted to it and to the optimiser's members nearby; the Fisher
information K_eff/2 H; the slices that widen each claimed direction to the misfit's own width;
the packing term that widens them by the best point's spread over other packings; the rule
that a claim must beat the prior box; the per-parameter numbers and the posteriors
with the box.

Example::

    ds = finish(ds, evaluator, spec, states, print)
    ds.attrs["constrained_directions"]
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import xarray as xr

from inversion.coordinates import jacobian_diag, to_physical
from inversion.directions import constrained_directions, slice_bounds
from inversion.estimators import quadratic_hessian
from inversion.misfit import misfit_terms, simulated_profile
from inversion.packings import packing_term
from inversion.slices import (
    FAR_OFFSETS,
    open_sides,
    side_ends,
    side_reach,
    slice_members,
    sliced_eigenvalues,
)
from inversion.uncertainty import (
    PARAMETERS,
    PARTIAL_DOC,
    effective_points,
    location_covariance,
    partial_uncertainties,
    physical_std,
    prior_variance,
)
from snowjax.engine import take
from snowjax.state import describe_error

__all__ = ["finish", "POOR_CHI2", "misfit_warning", "claimed_modes", "curvature_donor",
           "recent_mean", "Bowl", "best_iterate", "fit_bowl"]

POOR_CHI2 = 4.0
"""chi2 (mean squared normalised residual) above which the best fit is reported as not
matching the data: the residuals average 2 of the data's sigma."""


def misfit_warning(chi2: float) -> str | None:
    """The log's warning for a best fit whose chi2 says the model misses the data, else None."""
    if np.isfinite(chi2) and chi2 <= POOR_CHI2:
        return None
    return (f"warning: chi2 = {chi2:.3g} at the best fit (> {POOR_CHI2:g}): the simulated "
            "profile does not match the data within their errors, so the values above are not a "
            "fit of this profile, and the misfit's curvature there constrains nothing: every "
            "direction is reported unconstrained, the posterior is the prior box "
            "(docs/INVERSION.md, 'Identifiability')")


def claimed_modes(eigenvalues, chi2: float) -> np.ndarray:
    """Which Fisher modes a fit reports as constrained: those with eigenvalue > 0, and none
    where the best point misses the data (:func:`misfit_warning`): that point is no minimum of
    the data's misfit, so its curvature is no constraint (a twin far from its truth showed it
    overconfident, issue 15).

    Example::

        claimed_modes([-1.0, 2.0, 5.0], 0.3)  # [False, True, True]
    """
    return (np.asarray(eigenvalues, float) > 0) & (misfit_warning(chi2) is None)


def curvature_donor(last_losses, start: int, per: int) -> int:
    """The member (index into one iteration's batch, ``per`` members per start) whose state
    every curvature member continues from: ``start``'s member with the lowest finite chi2 in
    that iteration, the start's best (its first member if none is finite)."""
    last = np.asarray(last_losses, float).reshape(-1, per)[start]
    ok = np.isfinite(last)
    return start * per + (int(np.argmin(np.where(ok, last, np.inf))) if ok.any() else 0)


def recent_mean(loss, patience: int) -> np.ndarray:
    """[S] each start's mean chi2 over its last ``patience`` measured iterations (``loss``
    [I, S], NaN where a start was not simulated); NaN for a start with none."""
    loss = np.asarray(loss, float)
    out = np.full(loss.shape[1], np.nan)
    for s in range(loss.shape[1]):
        measured = loss[np.isfinite(loss[:, s]), s]
        if measured.size:
            out[s] = measured[-patience:].mean()
    return out


def spread_starts(loss, patience: int, margin: float) -> np.ndarray:
    """[S] bool, the starts whose last iterates make the start spread: those whose
    :func:`recent_mean` chi2 lies within ``margin`` of the lowest. A start the data reject
    (:func:`inversion.fit.excluded_starts`) has not converged to the misfit's valley, and where
    it stopped says nothing about the fit's scatter.

    Example::

        spread_starts([[1.0, 80.0], [0.9, 90.0]], 2, 25.0)   # [True, False]
    """
    mean = recent_mean(loss, patience)
    if not np.isfinite(mean).any():
        return np.ones(mean.shape, bool)
    with np.errstate(invalid="ignore"):
        return mean <= np.nanmin(mean) + margin


def best_iterate(ds: xr.Dataset, patience: int) -> tuple[int, int, np.ndarray]:
    """(start, iteration, u [3]) of the best iterate: the start with the lowest mean chi2 over
    its last ``patience`` measured iterations (:func:`recent_mean`), at its own lowest chi2."""
    n = int(ds.attrs["completed_iterations"])
    loss = ds["loss"].values[:n]
    s_best = int(np.nanargmin(recent_mean(loss, patience)))
    it_best = int(np.nanargmin(loss[:, s_best]))
    return s_best, it_best, ds["u"].values[it_best, s_best]


@dataclasses.dataclass(frozen=True)
class Bowl:
    """The quadratic fitted to the misfit around u* (free coordinates F of 3).

    Attributes:
      u_best: [3] u*, moved to the quadratic's minimum where that lies within 2 curvature steps
        (``polished``).
      offsets: [M, 3] the samples' offsets from the unpolished u*.
      losses: [M] their chi2.
      hessian: [3, 3] H in u (zero in fixed rows and columns).
      hessian_free: [F, F] H's free block.
      placement: [F, F] covariance of the fitted minimum (inf where H is not positive definite).
      polished: whether u_best is the fitted minimum.
      shortfall: how many finite samples short of the quadratic's coefficients the batch fell
        (0: fitted; else H is zero and every direction unconstrained).
    """

    u_best: np.ndarray
    offsets: np.ndarray
    losses: np.ndarray
    hessian: np.ndarray
    hessian_free: np.ndarray
    placement: np.ndarray
    polished: bool
    shortfall: int = 0


def fit_bowl(ds: xr.Dataset, spec, u_best, d, losses) -> Bowl:
    """The quadratic through the curvature batch (offsets ``d`` [C, 3] from ``u_best``, chi2
    ``losses`` [C]) and every member the optimiser ran within R = 2 max(h, s) of u* (free
    coordinates): the misfit is noisy, and the many samples along the path fix its bowl much
    better than 2C+1 local ones."""
    n = int(ds.attrs["completed_iterations"])
    fr = np.flatnonzero(spec.mask)
    su = ds["sample_u"].values[:n].reshape(-1, 3)
    sl = ds["sample_loss"].values[:n].ravel()
    radius = 2.0 * max(spec.curvature_step, spec.smoothing)
    near = np.isfinite(sl) & (np.linalg.norm((su - u_best)[:, fr], axis=1) <= radius)
    d = np.concatenate([d, su[near] - u_best])
    losses_all = np.concatenate([losses, sl[near]])
    ok = np.isfinite(losses_all)
    shortfall = max(0, 1 + fr.size + fr.size * (fr.size + 1) // 2 - int(ok.sum()))
    if shortfall:  # failed members, or too few samples near u*: no bowl to fit
        h_none = np.zeros((3, 3))
        return Bowl(u_best.copy(), d, losses_all, h_none, h_none[np.ix_(fr, fr)],
                    np.full((fr.size, fr.size), np.inf), False, shortfall)
    _, _, h_free = quadratic_hessian(d[ok][:, fr], losses_all[ok])  # the free block only
    # where the fitted quadratic has its minimum, and how well the noisy samples place it
    if np.all(np.linalg.eigvalsh(h_free) > 0):
        d_star, cov_loc = location_covariance(d[ok][:, fr], losses_all[ok])
    else:
        d_star, cov_loc = np.zeros(fr.size), np.full((fr.size, fr.size), np.inf)
    polished = bool(np.linalg.norm(d_star) <= 2.0 * spec.curvature_step)
    if not polished and np.all(np.isfinite(cov_loc)):
        cov_loc = cov_loc + np.outer(d_star, d_star)  # not used: its offset counts as error
    u_best = u_best.copy()
    if polished:
        u_best[fr] += d_star
    h = np.zeros((3, 3))
    h[np.ix_(fr, fr)] = h_free
    return Bowl(u_best, d, losses_all, h, h_free, cov_loc, polished)


def _slice(evaluate, u_best, v_f, w_f, constrained, k_eff, spec, log):
    """(eigenvalues widened by the slices, the slices' record): the misfit along each claimed
    direction (:mod:`inversion.slices`), a second batch further out on each side that did not
    rise enough."""
    fr = np.flatnonzero(spec.mask)
    v_u = np.zeros((3, fr.size))
    v_u[fr] = v_f
    w_claim = np.where(constrained, w_f, np.nan)

    def run(members, delta):
        loss, profiles, _, err = evaluate(members)
        if (bad := np.flatnonzero(np.asarray(err))).size:  # left out: NaN rise
            log(f"{bad.size} slice member(s) failed, left out of the slice: " + "; ".join(
                f"offset {delta[m]:+.2g} u ({describe_error(int(err[m]))})" for m in bad))
        return loss, profiles

    s_members, s_mode, s_delta = slice_members(u_best, v_u, w_claim, eta_bounds=spec.eta_bounds)
    s_loss, s_profiles = run(s_members, s_delta)
    s_rise = k_eff * (s_loss - s_loss[0])  # each batch's rise from its own u*
    far = open_sides(s_mode, s_delta, s_rise)  # measured further out, not extrapolated
    f_members, f_mode, f_delta = slice_members(
        u_best, v_u, w_claim, eta_bounds=spec.eta_bounds, offsets=FAR_OFFSETS, sides=far,
        beyond=side_reach(s_mode, s_delta, w_claim.size))
    further = {(int(k), float(np.sign(d))) for k, d in zip(f_mode[1:], f_delta[1:], strict=True)}
    if further:  # a side the box stops at its first batch's reach gets no second one
        f_loss, f_profiles = run(f_members, f_delta)
        s_profiles = list(s_profiles) + list(f_profiles)
        s_mode, s_delta = np.concatenate([s_mode, f_mode]), np.concatenate([s_delta, f_delta])
        s_loss = np.concatenate([s_loss, f_loss])
        s_rise = np.concatenate([s_rise, k_eff * (f_loss - f_loss[0])])
    w_sliced, s_width, s_ends = sliced_eigenvalues(w_claim, s_mode, s_delta, s_rise)
    s_ends1 = side_ends(s_mode, s_delta, s_rise, w_claim.size, level=1.0)  # 68 %
    stopped = len(far) - len(further)
    at_box = f"; {stopped} at the prior box's edge" if stopped else ""
    log(f"direction slices ({s_loss.size} members, {len(further)} side(s) also at "
        f"{', '.join(f'{o:g}' for o in FAR_OFFSETS)} Fisher stds{at_box}): " + "; ".join(
            f"mode {k}: Fisher std {1 / math.sqrt(w_f[k]):.2g}, slice std {s_width[k]:.2g} "
            f"(2-sigma ends -{s_ends[k, 0]:.2g} / +{s_ends[k, 1]:.2g}, 1-sigma ends "
            f"-{s_ends1[k, 0]:.2g} / +{s_ends1[k, 1]:.2g})"
            for k in np.flatnonzero(constrained)))
    low = int(np.nanargmin(s_rise)) if np.isfinite(s_rise).any() else 0
    if s_rise[low] < -1.0:  # below u* by more than a 1-sigma step's rise
        log(f"warning: the slice member at {s_delta[low]:+.2g} u along mode {s_mode[low]} fits "
            f"better than u* (-2 ln L lower by {-s_rise[low]:.2g}): u* is not the misfit's "
            "minimum along that direction, and its interval is measured from u* "
            "(docs/INVERSION.md, 'Direction slices')")
    sliced = {"unsliced": w_claim, "mode": s_mode, "delta": s_delta, "loss": s_loss,
              "rise": s_rise, "width": s_width, "ends": s_ends, "ends1": s_ends1,
              "lowest": float(s_rise[low]), "profiles": list(s_profiles)}
    return np.where(constrained, w_sliced, w_f), sliced


def _beat_the_box(w_f, v_f, constrained, spec, log, extra_var=0.0):
    """Eigenvalues with every claimed direction whose std (the data's, 1 / w, plus
    ``extra_var`` [F], the packing term's along it) exceeds the prior box's std along it set
    to 0 (unconstrained): such a claim says nothing the box does not."""
    prior_var = prior_variance(spec.mu_bounds, spec.eta_bounds)[np.flatnonzero(spec.mask)]
    with np.errstate(divide="ignore"):
        var = np.where(w_f > 0, 1.0 / np.where(w_f > 0, w_f, 1.0), np.inf) + extra_var
    weak = constrained & (var >= np.einsum("ik,i,ik->k", v_f, prior_var, v_f))
    if weak.any():
        log(f"{int(weak.sum())} direction(s) less constrained by the data than by the prior box:"
            " reported unconstrained")
    return np.where(weak, 0.0, w_f)


def _pad(values, n_free: int, shape) -> np.ndarray:
    """``values`` (leading dimension F) in an array of ``shape`` (leading 3), NaN beyond F."""
    out = np.full(shape, np.nan)
    out[:n_free] = values
    return out


def _slice_variables(sliced: dict, n_free: int) -> dict:
    """The slices' record as Dataset variables."""
    return {
        "slice_end_1sigma": (("mode", "side"), _pad(sliced["ends1"], n_free, (3, 2)), {
            "long_name": "as slice_end, where -2 ln L first rises by 1 (the 68 % "
                         "likelihood-ratio end)"}),
        "slice_end": (("mode", "side"), _pad(sliced["ends"], n_free, (3, 2)), {
            "long_name": "distance in u from u* along the mode's eigenvector (side 0: -, "
                         "1: +) where the slice's -2 ln L first rises by 4 (inf: it does "
                         "not; NaN: not sliced)"}),
        "fisher_eigenvalues_unsliced": (("mode",), _pad(sliced["unsliced"], n_free, 3), {
            "long_name": "eigenvalues of K'/2 H before the direction slices (NaN: not "
                         "claimed)"}),
        "slice_std": (("mode",), _pad(sliced["width"], n_free, 3), {
            "long_name": "std of each claimed direction read off its slice (the larger "
                         "side's likelihood-ratio 2-sigma end / 2; inf: no rise)"}),
        "slice_mode": (("slice_member",), sliced["mode"], {
            "long_name": "the mode each slice member lies along (-1: u*, the reference of "
                         "the members after it in its batch)"}),
        "slice_offset": (("slice_member",), sliced["delta"], {
            "long_name": "offset along the mode's eigenvector in u"}),
        "slice_loss": (("slice_member",), sliced["loss"], {"long_name": "chi2 of each slice "
                                                                        "member"}),
        "slice_rise": (("slice_member",), sliced["rise"], {
            "long_name": "rise of -2 ln L, K_eff (chi2 - chi2 at u* of the same batch)"}),
    }


def finish(ds: xr.Dataset, ev, spec, states, log, initial=None,
           packing_initial=None) -> xr.Dataset:
    """The fit's Dataset ``ds`` with its best values, uncertainties and fitted profile.

    Args:
      ds: the fit's Dataset after its iterations (``completed_iterations`` of them).
      ev: the fit's :class:`inversion.fit.Evaluator`.
      spec: its :class:`inversion.fit.FitSpec`.
      states: batched States of each start's best iteration, its members' flows where its
        chi2 was lowest (None: every batch starts from ``initial``).
      log: a function of one string.
      initial: the warm state every member starts from when ``states`` is None (None: cold).
      packing_initial: {seed: WarmStart} of ``spec.packings`` (:func:`packing_term`).
    """
    n = int(ds.attrs["completed_iterations"])
    s_best, it_best, u_best = best_iterate(ds, spec.patience)
    lo_hi = spec.mu_bounds
    rng = np.random.default_rng(spec.seed + 1)
    c = int(spec.curvature_pairs)
    eps = rng.standard_normal((c, 3)) * spec.mask
    d = np.concatenate([np.zeros((1, 3)), spec.curvature_step * eps,
                        -spec.curvature_step * eps])
    # warm start every curvature member from one state: the best start's member that fitted
    # best in its best iteration (u*'s own flows). One common state (not each slot's own)
    # keeps the batch's differences due to the parameters, and a slot whose flow stopped or
    # failed is not carried on (a stopped cohesive plug stays stopped: that was chi2's floor
    # in a tail fit); nor is a flow that left u*'s regime in later iterations (a tail fit's
    # last flows at chi2 5.4 stayed there at u*, whose own had 0.88)
    per = 2 * spec.pairs
    donor = None if states is None else curvature_donor(ds["sample_loss"].values[it_best],
                                                        s_best, per)

    def evaluate(m):
        if donor is not None:
            st = take(states, np.full(m.shape[0], donor))
            return ev(m, st, spec.relax)
        st = None if initial is None else ev.warm_states(initial, m.shape[0])
        return ev(m, st, spec.spinup)

    losses, profiles, _, _ = evaluate(u_best[None, :] + d)
    bowl = fit_bowl(ds, spec, u_best, d, losses)
    u_best, cov_loc, fr = bowl.u_best, bowl.placement, np.flatnonzero(spec.mask)
    if bowl.shortfall:
        n_ok = int(np.isfinite(bowl.losses).sum())
        log(f"curvature: {n_ok} finite samples near u* ({int(np.isfinite(losses).sum())} of "
            f"the batch's {losses.size}, the rest from the iterations) for the quadratic's "
            f"{n_ok + bowl.shortfall} coefficients: no bowl is fitted and every direction is "
            "reported unconstrained (a larger FitSpec.curvature_pairs; --redo-curvature "
            "reruns the batch)")
    chi2 = float(losses[0])
    # the Fisher information counts the independent points the residuals hold: a smooth
    # misfit of K bins (neighbours correlated) carries K_eff << K (docs/INVERSION.md)
    k_eff, rho = float(ev.n_data), math.nan
    if profiles[0] is not None:
        terms = misfit_terms(simulated_profile(profiles[0]), ev.profile,
                             height_mode=spec.height_mode, floor_m_s=spec.floor_m_s)
        k_eff, rho = effective_points(np.asarray(terms.residual) / np.asarray(terms.sigma))
    w_f, v_f = np.linalg.eigh(0.5 * k_eff * bowl.hessian_free)
    constrained = claimed_modes(w_f, chi2)
    sliced = {}
    if spec.direction_slices and constrained.any():
        w_f, sliced = _slice(evaluate, u_best, v_f, w_f, constrained, k_eff, spec, log)
        constrained = claimed_modes(w_f, chi2)
    c_modes, packed = np.zeros((fr.size, fr.size)), {}
    if spec.packings and constrained.any():
        along = (sliced["mode"], sliced["delta"], sliced["profiles"]) if sliced else None
        c_modes, packed = packing_term(ev, spec, u_best, d[:, fr], profiles, v_f, constrained,
                                       w_f, along, initial, packing_initial, log)
    packing_var = np.diag(c_modes).copy()  # along each mode, kept for the slices' bounds
    w_f = _beat_the_box(w_f, v_f, constrained, spec, log, packing_var)
    constrained = claimed_modes(w_f, chi2)
    c_modes = c_modes * np.outer(constrained, constrained)  # over the claims that stand
    packing_u = v_f @ c_modes @ v_f.T  # [F, F] in u
    matches = misfit_warning(chi2) is None
    with np.errstate(divide="ignore"):
        inv_w = np.where(constrained, 1.0 / np.where(w_f > 0, w_f, 1.0), np.inf)
    var_u = np.zeros(3)  # fixed parameters: no uncertainty from this fit
    fisher_var = np.einsum("ik,k,ik->i", v_f, inv_w, v_f)  # diag of V diag(1/w) V^T
    var_u[fr] = fisher_var + np.diag(cov_loc) + np.diag(packing_u)
    v = np.zeros((3, 3))
    v[np.ix_(fr, np.arange(fr.size))] = v_f
    jac = jacobian_diag(u_best, lo_hi)
    theta_best = to_physical(u_best, lo_hi)
    curv_std = physical_std(u_best, np.sqrt(var_u), lo_hi)  # not linearised (issue 15)
    counted = spread_starts(ds["loss"].values[:n], spec.patience, spec.exclusion_margin)
    final_u = ds["u"].values[n - 1][counted]
    spread = np.std(to_physical(final_u, lo_hi), axis=0, ddof=1) if final_u.shape[0] > 1 \
        else np.full(3, np.nan)
    std = np.fmax(curv_std, spread)
    ds = ds.assign({
        "spread_start": (("start",), counted.astype(np.int8), {
            "long_name": "1: the start's last iterate counts in the start spread (its recent "
                         "mean chi2 within exclusion_margin of the best start's); 0: the data "
                         "reject it"}),
        "hessian": (("parameter", "parameter_"), bowl.hessian,
                    {"long_name": "Hessian of chi2 in u (quadratic fit of the curvature batch)"}),
        "fisher_eigenvalues": (("mode",), _pad(w_f, fr.size, 3), {
            "long_name": "eigenvalues of K_eff/2 H over the free parameters, each claimed one at "
                         "most 1 / slice_std^2 (NaN: unused mode); <= 0: unconstrained "
                         "direction"}),
        "fisher_eigenvectors": (("parameter", "mode"), v, {"long_name": "eigenvectors (columns) "
                                                                        "in u"}),
        "curvature_loss": (("curvature_member",), bowl.losses,
                           {"long_name": "chi2 of the quadratic fit's samples: the curvature "
                                         "batch at u* + d (member 0: u*), then the optimiser's "
                                         "members within R"}),
        "curvature_offset": (("curvature_member", "parameter"), bowl.offsets),
        "placement_covariance": (("parameter", "parameter_"), _placement(cov_loc, fr), {
            "long_name": "covariance in u of the fitted quadratic's minimum (the regression's "
                         "placement; inf where the bowl is not positive definite)"}),
    })
    ds["packing_covariance"] = (("parameter", "parameter_"), _placement(packing_u, fr), {
        "long_name": "the packing term in u over the claims that stand (inversion.packings; "
                     "added to the claims' covariance; 0: not measured)"})
    ds["packing_mode_variance"] = (("mode",), _pad(packing_var, fr.size, 3), {
        "long_name": "the packing term's variance in u along each mode's eigenvector (twice "
                     "the packings' spread of the best point, times packing_small_sample_"
                     "factor; 0: not measured); it widens the slices' bounds too"})
    if "factor" in packed:
        ds.attrs["packing_small_sample_factor"] = packed["factor"]
    ds.attrs["packing_term"] = packed.get("status", "not measured: no other packing "
                                          "(FitSpec.packings)" if not spec.packings else
                                          "not measured: nothing claimed")
    if packed.get("seeds") is not None:
        ds = ds.assign_coords(packing=("packing", packed["seeds"]))
        ds["packing_loss"] = (("packing",), packed["loss"], {
            "long_name": "chi2 at the best point on each packing (the fit's own first), each "
                         "from its packing's start with the spin-up"})
        ds["packing_error"] = (("packing",), packed["error"])
        ds["packing_shift"] = (("packing", "mode"), _pad(packed["shift"].T, fr.size,
                                                         (3, len(packed["seeds"]))).T, {
            "long_name": "each packing's first-order move of the best point along each claimed "
                         "mode's eigenvector in u (NaN: not claimed, or the packing failed)"})
    if sliced:
        ds = ds.assign(_slice_variables(sliced, fr.size))
        ds.attrs["slice_lowest_rise"] = sliced["lowest"]  # < 0: a member fits better than u*
    ds = ds.assign_coords(parameter_=list(PARAMETERS), mode=np.arange(3))
    for k, name in enumerate(PARAMETERS):
        ds[name] = ((), float(theta_best[k]), {"long_name": f"best {name}"})
        ds[f"{name}_std"] = ((), float(std[k]), {"long_name": f"uncertainty of {name}: max of "
                                                              "curvature and start spread"})
        ds[f"{name}_curvature_std"] = ((), float(curv_std[k]), {
            "long_name": f"{name} uncertainty from the curvature batch: Fisher (data) and the "
                         "regression's placement of the minimum (evaluation noise)"})
        ds[f"{name}_start_spread"] = ((), float(spread[k]))
        ds[f"u_{name}_std"] = ((), float(max(math.sqrt(var_u[k]), spread[k] / jac[k]
                                             if np.isfinite(spread[k]) else 0.0)))
    ds.attrs["misfit_matches_data"] = int(matches)
    ds.attrs["data_points"] = int(ev.n_data)
    ds.attrs["effective_data_points"] = k_eff  # the Fisher's K (uncertainty.effective_points)
    ds.attrs["residual_lag1_correlation"] = rho
    partial = partial_uncertainties(ds, lo_hi, spec.eta_bounds)
    for name, doc in PARTIAL_DOC.items():
        for k, pname in enumerate(PARAMETERS):
            ds[f"{pname}_{name}"] = ((), float(partial[name][k]), {"long_name": doc})
    for k, pname in enumerate(PARAMETERS):
        ds[f"u_{pname}_posterior_std"] = ((), float(partial["u_posterior_std"][k]), {
            "long_name": f"posterior std of u_{pname} (ln eta or logit mu_g) with the prior box"})
    ds.attrs["best_start"], ds.attrs["best_iteration"] = s_best, it_best
    ds.attrs["polished"] = int(bowl.polished)  # best = curvature-batch minimum (within 2 h of u*)
    try:
        import resource

        ds.attrs["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    except ImportError:  # pragma: no cover (not on Windows)
        pass
    ds.attrs["unconstrained_directions"] = int(np.sum(~constrained))
    ds.attrs["free_parameters"] = ",".join(spec.free)
    p = profiles[0]
    if p is not None:
        ds = ds.assign_coords(fit_height=("fit_height", p.height, {"units": "m"}))
        ds["fit_velocity"] = (("fit_height",), p.velocity, {"units": "m s-1"})
        ds["fit_velocity_std"] = (("fit_height",), p.velocity_std, {"units": "m s-1"})
        ds["fit_flow_height"] = ((), p.flow_height, {"units": "m"})
        ds["fit_loss"] = ((), chi2, {"long_name": "chi2 at the best parameters"})
    _report(ds, theta_best, std, partial, constrained, chi2, spec, log)
    return ds


def _placement(cov_loc, fr) -> np.ndarray:
    """The placement covariance of the free block in a [3, 3] array (zero elsewhere)."""
    placement = np.zeros((3, 3))
    placement[np.ix_(fr, fr)] = cov_loc
    return placement


def _report(ds, theta_best, std, partial, constrained, chi2, spec, log) -> None:
    """The log's summary of the best values and what the data fix; records the words in
    ``ds.attrs`` (``constrained_directions``, ``slice_bounds``)."""
    log("best: " + ", ".join(f"{nm} = {theta_best[k]:.3g} +- {std[k]:.2g}"
                             for k, nm in enumerate(PARAMETERS)) +
        f" (chi2 {chi2:.3f}; {int(np.sum(~constrained))} unconstrained direction(s))")
    if (warning := misfit_warning(chi2)) is not None:
        log(warning)
    fixed = "; ".join(d.words() for d in constrained_directions(ds))
    ds.attrs["constrained_directions"] = fixed
    log(f"what the data fix (u = ln eta_a, ln eta_f, logit mu_g): {fixed or 'nothing'}")
    bounds = "; ".join(b.words() for b in slice_bounds(ds))
    ds.attrs["slice_bounds"] = bounds
    if bounds:
        log(f"what the slices bound, at 2 sigma (likelihood ratio along a direction): {bounds}")
    if not np.all(constrained):
        log(f"with the prior box (eta in {spec.eta_bounds}, mu_g in {spec.mu_bounds}): " +
            ", ".join(f"{nm} = {theta_best[k]:.3g} +- {partial['posterior_std'][k]:.2g} "
                      f"(95 % in {partial['posterior_lo'][k]:.3g} .. "
                      f"{partial['posterior_hi'][k]:.3g})" for k, nm in enumerate(PARAMETERS)))
