"""The packing term of a fit's claims: how far the best point would move on other packings.

The same parameters give different flows on different packings of the column, and a fit on
one packing sees none of that. The term measures each packing's residuals r_p at the best
point u*, takes the residuals' Jacobian J in u from the curvature batch, and moves u* along
the claimed directions V by the Gauss-Newton step that fits each packing's deviation from the
packings' mean, a_p = -(A^T A)^-1 A^T (r_p - mean r) / sigma, A's columns the residuals'
slope along each claimed direction (its slice members', else J's). Twice the covariance of
a_p over the packings (the fit's packing and the data's flow are two draws), widened for its
few degrees of freedom (:func:`small_sample_factor`), V C V^T in u, is added to the claims'
own (docs/INVERSION.md, "The packing term").

Example::

    jac = residual_jacobian(offsets, residuals, sigma)            # [K, F]
    shifts, cov = packing_shifts(jac @ v_claimed, packing_residuals, sigma)
    cov_u = v_claimed @ cov @ v_claimed.T  # [F, F]: added to the claims' covariance in u
"""

from __future__ import annotations

import numpy as np

__all__ = ["residual_jacobian", "packing_shifts", "small_sample_factor", "mode_responses",
           "check_packings",
           "packing_profiles",
           "profile_residuals", "packing_term"]


def check_packings(packings, seed: int | None = None) -> tuple[int, ...]:
    """``packings`` as a tuple of distinct packing seeds (ints >= 0), none equal to the fit's
    own ``seed`` (None: not checked); else ValueError saying what is allowed."""
    out = []
    for p in packings:
        if isinstance(p, bool) or not isinstance(p, int | np.integer) or p < 0:
            raise ValueError(f"fit: packings are packing seeds (integers >= 0), got {p!r}")
        out.append(int(p))
    if len(set(out)) != len(out):
        raise ValueError(f"fit: packings must be distinct seeds, got {tuple(out)}")
    if seed is not None and int(seed) in out:
        raise ValueError(f"fit: packings {tuple(out)} holds the fit's own packing seed {seed}: "
                         "give the other packings only")
    return tuple(out)


def residual_jacobian(offsets, residuals, sigma) -> np.ndarray:
    """[K, F] d(residual / sigma) / du: the least-squares plane through the residuals.

    Args:
      offsets: [M, F] members' offsets from u* in the free coordinates (ln eta, logit mu_g).
      residuals: [M, K] m/s, each member's simulated minus measured velocity at the data's
        heights; rows with a non-finite value are left out.
      sigma: [K] m/s, the misfit's sigma at u*.

    Example::

        residual_jacobian([[0.0], [0.25], [-0.25]], [[0.0], [0.5], [-0.5]], [1.0])  # [[2.0]]
    """
    d = np.asarray(offsets, float)
    z = np.asarray(residuals, float) / np.asarray(sigma, float)
    ok = np.isfinite(z).all(1) & np.isfinite(d).all(1)
    if ok.sum() < d.shape[1] + 1:
        raise ValueError(f"residual_jacobian: {int(ok.sum())} finite members for "
                         f"{d.shape[1] + 1} coefficients (an intercept and one slope per free "
                         "parameter)")
    design = np.concatenate([np.ones((int(ok.sum()), 1)), d[ok]], 1)
    coef, *_ = np.linalg.lstsq(design, z[ok], rcond=None)
    return coef[1:].T


def packing_shifts(response, packing_residuals, sigma):
    """(shifts [P, C], covariance [C, C]): each packing's Gauss-Newton move of u* along the
    claimed directions, and their covariance over the packings.

    Args:
      response: [K, C] d(r / sigma) / da along each claimed direction (:func:`mode_responses`).
      packing_residuals: [P, K] m/s, the residuals at u* on P >= 2 packings (the fit's own
        included), each with the same protocol.
      sigma: [K] m/s, the misfit's sigma at u*.

    Example::

        shifts, cov = packing_shifts(jac @ v_f[:, claimed], r_p, sigma)
    """
    z = np.asarray(packing_residuals, float) / np.asarray(sigma, float)
    if z.shape[0] < 2 or not np.isfinite(z).all():
        raise ValueError(f"packing_shifts: needs >= 2 packings with finite residuals, got "
                         f"{int(np.isfinite(z).all(1).sum())} of {z.shape[0]}")
    dev = z - z.mean(0)
    shifts = -np.linalg.lstsq(np.asarray(response, float), dev.T, rcond=None)[0].T  # [P, C]
    cov = shifts.T @ shifts / (z.shape[0] - 1)
    return shifts, cov


def small_sample_factor(dof: int) -> float:
    """(t_dof(Phi(2)) / 2)^2: the factor on a variance estimated from ``dof`` degrees of
    freedom that makes its 2-std interval as likely to hold a new draw as a Gaussian's
    2-sigma interval (95.4 %) under the Student-t law: 2.73 for 3, 1.30 for 10, 1 in the
    limit.

    Example::

        small_sample_factor(3)  # 2.73: four packings
    """
    from scipy.stats import norm, t

    if dof < 1:
        raise ValueError(f"small_sample_factor: needs >= 1 degree of freedom, got {dof}")
    return float((t.ppf(norm.cdf(2.0), dof) / 2.0) ** 2)


def mode_responses(jacobian, directions, widths, slices=None) -> tuple[np.ndarray, list]:
    """([K, C] d(r / sigma) / da along each claimed direction, [C] where each came from).

    Each direction's response is the slope of its slice members' residuals over the claim's
    2-sigma range (the secant the claim's width spans: the local slope of a misfit that the
    slices widened overstates it), else the curvature batch's ``jacobian`` along it.

    Args:
      jacobian: [K, F] (:func:`residual_jacobian`). directions: [F, C] claimed (columns).
      widths: [C] each claim's std in u.
      slices: (mode [M] index into the C claims, -1 for u*; offset [M] in u; z [M, K] each
        member's residual / sigma) or None.

    Example::

        response, source = mode_responses(jac, v_f[:, claimed], stds, (mode, delta, z))
    """
    resp = np.asarray(jacobian, float) @ np.asarray(directions, float)
    where = ["curvature batch"] * resp.shape[1]
    if slices is not None:
        mode, delta, z = (np.asarray(x, float) for x in slices)
        for j in range(resp.shape[1]):
            use = ((mode == j) & (np.abs(delta) <= 2.0 * widths[j]) | (mode == -1)) \
                & np.isfinite(z).all(1)
            if np.unique(delta[use]).size >= 3:  # u* and two more offsets at least
                resp[:, j] = residual_jacobian(delta[use, None], z[use], np.ones(z.shape[1]))[:, 0]
                where[j] = f"{int(use.sum())} slice members"
    return resp, where


def profile_residuals(profile, ev, spec) -> tuple[np.ndarray, np.ndarray]:
    """(residual [K] m/s, sigma [K] m/s) of one simulated profile (a rollout's ``profiles``,
    or None: NaN) against the fit's data, zero residual where the flow has no material."""
    from inversion.misfit import misfit_terms, simulated_profile

    if profile is None:
        return np.full(ev.n_data, np.nan), np.full(ev.n_data, np.nan)
    t = misfit_terms(simulated_profile(profile), ev.profile, height_mode=spec.height_mode,
                     floor_m_s=spec.floor_m_s)
    return np.asarray(t.residual) * np.asarray(t.coverage), np.asarray(t.sigma)


def packing_profiles(ev, u, spec, initial=None, packing_initial=None):
    """(losses [P], residuals [P, K] m/s, sigma [K] m/s, error codes [P]) at one point ``u``
    [3] on the fit's own packing and on each of ``spec.packings``, each member started like the
    fit's iterations: from its packing's warm state with ``spec.spinup`` s of spin-up (cold
    where it has none). Each packing is a batch of one on one device (split over two devices
    it would step a padding member too); the fit's devices run theirs side by side, one thread
    each (docs/PERFORMANCE.md, sessions 38-39).

    Args:
      ev: the fit's :class:`inversion.fit.Evaluator` (its packing is ``ev.base.seed``).
      u: [3] the point, in u. spec: the fit's FitSpec.
      initial: the fit's own warm state (None: cold).
      packing_initial: {seed: WarmStart} of the other packings (a missing seed starts cold).

    Example::

        loss, r, sigma, err = packing_profiles(ev, u_best, spec, initial, {1: ws1, 2: ws2})
    """
    import dataclasses

    import jax

    from snowjax.rollout import in_threads
    from snowjax.setup import column_from_state

    packing_initial = packing_initial or {}
    u = np.asarray(u, float)[None, :]
    seeds = (None, *spec.packings)
    # every packing's start, checked before any thread runs (a warm state holds its column's
    # disks: no packing to make; a cold one is packed in its thread)
    starts = {}
    for p in seeds:
        ws = initial if p is None else packing_initial.get(int(p))
        if p is None:
            starts[p] = (ev.base, ev.engine.column, ws)
        else:
            column = None if ws is None else column_from_state(ev.base.config, ws, int(p))
            starts[p] = (dataclasses.replace(ev.base, seed=int(p)), column, ws)

    def one(p, device):  # one packing's engine at a time on each device (memory)
        base, column, ws = starts[p]
        with jax.default_device(device):  # an engine on one device commits nothing itself
            e = type(ev)(ev.profile, base, spec, column=column, devices=[device])
            loss, profiles, _, err = e(u, None if ws is None else e.warm_states(ws, 1),
                                       spec.spinup)
        r, s = profile_residuals(profiles[0], e, spec)
        return float(loss[0]), r, s, int(err[0])

    devices = ev.engine.devices
    n = len(devices)
    lanes = in_threads(one, [[(p, d) for p in seeds[k::n]] for k, d in enumerate(devices)
                             if seeds[k::n]])
    got = [lanes[k % n][k // n] for k in range(len(seeds))]
    losses, residuals, sigmas, errors = zip(*got, strict=True)
    return np.array(losses), np.array(residuals), sigmas[0], np.array(errors)


def packing_term(ev, spec, u_best, offsets, profiles, v_f, claimed, w_f, slices=None,
                 initial=None, packing_initial=None, log=print):
    """(C [F, F], record): the covariance over the packings of the best point's move along
    each claimed mode (zero rows and columns elsewhere), in the modes' basis, and what was
    measured (``seeds``, ``loss``, ``error``, ``shift`` [P, F], ``status``).

    Args:
      ev, spec: the fit's Evaluator and FitSpec. u_best: [3] the best point in u.
      offsets: [M, F] the curvature batch's offsets (free coordinates), ``profiles`` its M
        profiles (the Jacobian's members).
      v_f: [F, F] the modes (columns). claimed: [F] bool. w_f: [F] their information (the
        claims' width, slices included).
      slices: (mode [S] into v_f's columns, -1 for u*; offset [S] in u; profiles [S]) of the
        direction slices, or None.
      initial, packing_initial: the fit's own start and {seed: WarmStart} of the others.
      log: a function of one string.
    """
    idx = np.flatnonzero(claimed)
    c_modes = np.zeros((v_f.shape[1], v_f.shape[1]))
    seeds = np.array((int(ev.base.seed),) + tuple(spec.packings))
    loss, res, sigma, err = packing_profiles(ev, u_best, spec, initial, packing_initial)
    ok = np.isfinite(res).all(1) & (err == 0)
    shift = np.full((seeds.size, v_f.shape[1]), np.nan)
    record = {"seeds": seeds, "loss": loss, "error": err, "shift": shift}
    where = ", ".join(f"{s}: {'failed' if not k else f'{c:.3g}'}"
                      for s, c, k in zip(seeds, loss, ok, strict=True))
    if not ok[0] or ok.sum() < 2:
        record["status"] = ("not measured: the fit's own packing failed at u*" if not ok[0]
                            else "not measured: every other packing failed at u*")
        log(f"warning: packing term {record['status'][len('not measured: '):]} (chi2 by "
            f"packing {where}); the claims hold for packing {seeds[0]} only")
        return c_modes, record
    m_res = np.array([profile_residuals(p, ev, spec)[0] for p in profiles])
    jac = residual_jacobian(offsets, m_res, sigma)
    own = 1.0 / np.sqrt(w_f[idx])
    sl = None
    if slices is not None:
        s_mode, s_delta, s_profiles = slices
        to_claim = {int(k): j for j, k in enumerate(idx)}
        sl = (np.array([to_claim.get(int(m), -2) if m >= 0 else -1 for m in s_mode]), s_delta,
              np.array([profile_residuals(p, ev, spec)[0] for p in s_profiles]) / sigma)
    response, source = mode_responses(jac, v_f[:, idx], own, sl)
    shifts, cov = packing_shifts(response, res[ok], sigma)
    # the fit's packing and the data's flow are two draws, so their moves differ by twice the
    # packings' variance; estimated from P - 1 degrees of freedom, widened to the Student-t
    # law's 2-std coverage
    factor = small_sample_factor(int(ok.sum()) - 1)
    cov = 2.0 * factor * cov
    shift[np.ix_(np.flatnonzero(ok), idx)] = shifts
    c_modes[np.ix_(idx, idx)] = cov
    record["status"] = f"applied: {int(ok.sum())} packings"
    record["factor"] = factor
    log(f"packing term (chi2 at u* by packing {where}; each from its start, "
        f"{spec.spinup:g} s of spin-up; twice the moves' variance, x {factor:.3g} for its "
        f"{int(ok.sum()) - 1} degrees of freedom): " + "; ".join(
            f"mode {k}: std {own[j]:.2g} -> {np.sqrt(own[j] ** 2 + cov[j, j]):.2g} "
            f"(response from the {source[j]})" for j, k in enumerate(idx)))
    return c_modes, record
