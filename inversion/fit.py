"""Fit (eta_a, eta_f, mu_g) to a measured velocity profile: Gaussian-smoothed misfit, antithetic
gradient estimates run as one batch, optax in unconstrained coordinates, curvature uncertainty.

Why this estimator (see ``benchmarks/gradient_horizon.py`` for the measurement): the flow is
chaotic, so ``jax.grad`` through the dynamics matches finite differences only over short horizons
(~0.1 s) and is noise after ~1 s, while the misfit compares a time-averaged profile. We therefore
differentiate the *smoothed* objective

    L_s(u) = E_eps[ L(u + s eps) ],   eps ~ N(0, I_3),

whose gradient is an expectation of function values (no backpropagation, so memory is bounded by
one forward batch): with K antithetic pairs per start,

    g = 1/K sum_k  (L(u + s eps_k) - L(u - s eps_k)) / (2 s)  eps_k.

It is unbiased for grad L_s; its variance is estimated from the K per-pair terms (``grad_std`` =
their standard deviation / sqrt(K)). The bias with respect to grad L is O(s^2) for a smooth L
(exactly 0 for a quadratic), and tests/test_fit.py checks both facts on analytic objectives.
All members of an iteration (starts x 2K) are one :class:`snowjax.sweep.BatchEngine` batch.

Coordinates: u = (ln eta_a, ln eta_f, logit((mu_g - lo) / (hi - lo))), so any u is a valid
parameter set. Each member starts (warm) from the final state of the same slot at the previous
iteration: the parameters move by ~s, so a short relaxation (``relax``) replaces the transient;
the first iteration runs a longer ``spinup`` from the spec's start.

Optimiser: ``optax.chain(clip_by_global_norm(clip), adam(learning_rate))`` applied to each start
independently (``vmap`` over starts of ``init`` and ``update``). Stopping, per start: the best
smoothed loss of that start has not improved by more than ``rel_tol`` (relative) for
``patience`` iterations, or ``max_iter`` is reached. Every iterate is recorded (u, parameters,
smoothed loss and its standard error, gradient and its standard error) in the result Dataset,
rewritten atomically after each iteration; an interrupted fit resumes from the file (the optax
state is stored too; the flow states are not, so the resumed iteration spins up again).

Uncertainty: at the best iterate (lowest smoothed loss over the last ``patience`` iterations of
any start), a curvature batch evaluates the misfit at u* +- h eps_j (``curvature_pairs`` pairs)
and at u*, every member continuing from one common flow (that of the best start's best-fitting
member of the last iteration, relaxed for ``relax``; after a resume, or with ``redo_curvature``,
the initial state with the full ``spinup``); a least-squares quadratic fit to these and to every
member the optimiser simulated within 2 max(h, s) of u* gives the Hessian H of chi2 (the mean
over the K' data points of squared normalised residuals). With chi2 = (1/K') sum r^2 and
Gaussian residuals, the negative log-likelihood is K'/2 chi2, so cov(u) = (K'/2 H)^-1.
Directions with a non-positive eigenvalue are reported as unconstrained (infinite standard
deviation) and the eigenvectors are written out. The misfit of a chaotic flow is noisy (nearby
parameters give different realisations), so the Fisher part alone is overconfident; the
regression's own coefficient covariance (residual variance x (A^T A)^-1) gives, by the delta
method, the covariance of the fitted minimum d* = -H^-1 b, which is added. When d* lies within 2
h of u*, the estimate is moved to u* + d* (``polished``); otherwise u* is kept and |d*|^2 is
added to the variance. Physical standard deviations use the delta method (d eta/du = eta, d mu_g
/ du = (hi - lo) s(u)(1 - s(u))). The reported ``*_std`` is the larger of the curvature value
and the spread of the converged starts (the fits' run-to-run scatter), so noise that the
curvature does not see is not hidden. Where a direction is unconstrained, ``*_constrained_std``
and ``*_conditional_std`` (:func:`partial_uncertainties`) say what the data do fix.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import time as _time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import xarray as xr

from inversion.misfit import SimulatedProfile, dense_layer, make_misfit
from inversion.profiles import VelocityProfile

__all__ = ["FitSpec", "to_unconstrained", "to_physical", "antithetic_gradient", "fit",
           "quadratic_hessian", "PARAMETERS"]

PARAMETERS = ("eta_a", "eta_f", "mu_g")


@dataclasses.dataclass(frozen=True)
class FitSpec:
    """Everything that defines a fit (written into the result file as JSON)."""

    starts: tuple = ((1.0, 1.0, 0.5), (0.3, 3.0, 0.35), (3.0, 0.3, 0.65))
    smoothing: float = 0.15  # s, in u units (ln eta: 15 %)
    pairs: int = 2  # antithetic pairs per start and iteration
    learning_rate: float = 0.15
    clip: float = 1.0
    max_iter: int = 15
    rel_tol: float = 0.02
    patience: int = 4
    spinup: float = 5.0  # s, first iteration
    relax: float = 1.0  # s, after each warm start
    average: float = 2.0  # s, averaging window of each profile
    record_interval: float = 0.1  # s
    curvature_pairs: int = 8
    curvature_step: float = 0.25  # h, in u units
    mu_bounds: tuple = (0.05, 1.0)
    height_mode: str = "absolute"
    floor_m_s: float = 0.5  # misfit uncertainty floor (inversion.misfit)
    warm_start: bool = False  # True: continue each slot's flow (steady flows only)
    free: tuple = PARAMETERS  # parameters to fit; the others stay at their start values
    seed: int = 0

    def __post_init__(self):
        starts = tuple(tuple(float(v) for v in s) for s in self.starts)
        if not starts:
            raise ValueError("fit: at least one start is needed")
        lo, hi = (float(v) for v in self.mu_bounds)
        if not 0.0 <= lo < hi <= 1.0:
            raise ValueError(f"fit: mu_bounds must satisfy 0 <= lo < hi <= 1, got {self.mu_bounds}")
        for s in starts:
            if len(s) != 3:
                raise ValueError(f"fit: a start is (eta_a, eta_f, mu_g), got {s}")
            a, f, g = s
            if not (a > 0 and f > 0 and math.isfinite(a) and math.isfinite(f)):
                raise ValueError(f"fit: eta_a and eta_f must be in (0, inf), got {s}")
            if not lo < g < hi:
                raise ValueError(f"fit: start mu_g {g} must lie strictly inside mu_bounds "
                                 f"({lo}, {hi})")
        for name in ("smoothing", "learning_rate", "clip", "relax", "average", "record_interval",
                     "curvature_step"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"fit: {name} must be > 0, got {getattr(self, name)}")
        for name in ("pairs", "max_iter", "patience", "curvature_pairs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"fit: {name} must be >= 1, got {getattr(self, name)}")
        if self.spinup < 0:
            raise ValueError(f"fit: spinup must be >= 0, got {self.spinup}")
        if self.average < 2 * self.record_interval:
            raise ValueError("fit: average must span at least two record intervals")
        free = tuple(str(p) for p in self.free)
        if not free or any(p not in PARAMETERS for p in free) or len(set(free)) != len(free):
            raise ValueError(f"fit: free must be distinct names among {PARAMETERS}, got "
                             f"{self.free!r}")
        object.__setattr__(self, "free", tuple(p for p in PARAMETERS if p in free))
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "mu_bounds", (lo, hi))

    @property
    def mask(self) -> np.ndarray:
        """[3] 1.0 for the free parameters, 0.0 for the fixed ones."""
        return np.array([1.0 if p in self.free else 0.0 for p in PARAMETERS])

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


# -- coordinates ---------------------------------------------------------------------------

def to_unconstrained(theta, mu_bounds=(0.05, 1.0)):
    """(eta_a, eta_f, mu_g) [..., 3] -> u [..., 3]."""
    theta = np.asarray(theta, float)
    lo, hi = mu_bounds
    x = (theta[..., 2] - lo) / (hi - lo)
    return np.stack([np.log(theta[..., 0]), np.log(theta[..., 1]), np.log(x / (1.0 - x))], -1)


def to_physical(u, mu_bounds=(0.05, 1.0)):
    """u [..., 3] -> (eta_a, eta_f, mu_g) [..., 3]."""
    u = np.asarray(u, float)
    lo, hi = mu_bounds
    s = 1.0 / (1.0 + np.exp(-u[..., 2]))
    return np.stack([np.exp(u[..., 0]), np.exp(u[..., 1]), lo + (hi - lo) * s], -1)


def jacobian_diag(u, mu_bounds=(0.05, 1.0)):
    """d theta / d u [..., 3] (the map is diagonal)."""
    u = np.asarray(u, float)
    lo, hi = mu_bounds
    s = 1.0 / (1.0 + np.exp(-u[..., 2]))
    return np.stack([np.exp(u[..., 0]), np.exp(u[..., 1]), (hi - lo) * s * (1.0 - s)], -1)


# -- estimator -----------------------------------------------------------------------------

def antithetic_gradient(loss_plus, loss_minus, eps, smoothing: float):
    """Gradient of the smoothed objective from antithetic pairs.

    ``loss_plus``, ``loss_minus``: [..., K] losses at u +- s eps; ``eps``: [..., K, 3].
    Returns (grad [..., 3], grad_std [..., 3], smoothed loss [...], its standard error [...]).
    """
    lp, lm, eps = np.asarray(loss_plus, float), np.asarray(loss_minus, float), np.asarray(eps)
    k = lp.shape[-1]
    terms = ((lp - lm) / (2.0 * smoothing))[..., None] * eps  # [..., K, 3]
    grad = terms.mean(-2)
    grad_std = (terms.std(-2, ddof=1) / math.sqrt(k)) if k > 1 else np.full_like(grad, np.nan)
    pair_mean = 0.5 * (lp + lm)
    loss = pair_mean.mean(-1)
    loss_std = (pair_mean.std(-1, ddof=1) / math.sqrt(k)) if k > 1 else np.full_like(loss, np.nan)
    return grad, grad_std, loss, loss_std


def quadratic_hessian(d, loss):
    """Least-squares quadratic L(d) = c + b.d + d.H.d / 2 through samples (d [M, n], loss [M]).

    Returns (c, b [n], H [n, n]). Needs M >= 1 + n + n(n+1)/2."""
    c, b, h, _ = quadratic_fit(d, loss)
    return c, b, h


def minimum_location(b, h):
    """d* = -H^-1 b, the stationary point of the quadratic."""
    return -np.linalg.solve(h, b)


def location_covariance(d, loss):
    """(d*, cov(d*)) of the fitted quadratic's minimum, from the regression's coefficient
    covariance (residual variance x (A^T A)^-1) by the delta method; the evaluation noise of
    the misfit (chaotic flows) enters here, not in the curvature."""
    c, b, h, cov = quadratic_fit(d, loss)
    n = b.size
    iu = np.triu_indices(n)

    def loc(coef):
        bb = coef[1:1 + n]
        hh = np.zeros((n, n))
        hh[iu] = coef[1 + n:]
        hh = hh + hh.T - np.diag(np.diag(hh))
        return minimum_location(bb, hh)

    coef = np.concatenate([[c], b, h[iu]])
    d_star = loc(coef)
    jac = np.zeros((n, coef.size))
    for k in range(coef.size):
        e = np.zeros(coef.size)
        e[k] = 1e-6 * max(1.0, abs(coef[k]))
        jac[:, k] = (loc(coef + e) - loc(coef - e)) / (2 * e[k])
    return d_star, jac @ cov @ jac.T


def quadratic_fit(d, loss):
    """(c, b, H, covariance of the coefficients (c, b, upper triangle of H)) of the
    least-squares quadratic through (d [M, n], loss [M])."""
    d, loss = np.asarray(d, float), np.asarray(loss, float)
    n = d.shape[1]
    iu = np.triu_indices(n)
    quad = np.stack([d[:, i] * d[:, j] * (0.5 if i == j else 1.0) for i, j in zip(*iu,
                                                                                strict=True)], 1)
    a = np.concatenate([np.ones((d.shape[0], 1)), d, quad], 1)
    if a.shape[0] < a.shape[1]:
        raise ValueError(f"quadratic fit needs >= {a.shape[1]} samples, got {a.shape[0]}")
    coef, *_ = np.linalg.lstsq(a, loss, rcond=None)
    h = np.zeros((n, n))
    h[iu] = coef[1 + n:]
    h = h + h.T - np.diag(np.diag(h))
    dof = a.shape[0] - a.shape[1]
    resid = loss - a @ coef
    s2 = float(resid @ resid) / dof if dof > 0 else np.inf
    with np.errstate(invalid="ignore"):
        cov = s2 * np.linalg.pinv(a.T @ a)
    return float(coef[0]), coef[1:1 + n], h, cov


# -- the simulator side --------------------------------------------------------------------

class Evaluator:
    """Misfit of batches of members [B, 3] (in u) on one packing, warm-started slot by slot."""

    def __init__(self, profile: VelocityProfile, base, spec: FitSpec, column=None):
        from snowjax.setup import build_column
        from snowjax.sweep import BatchEngine

        self.spec, self.base = spec, base
        if column is None:
            column = build_column(base.config, base.seed)
        self.engine = BatchEngine(column, base)
        self.config = base.config
        self.misfit = make_misfit(profile, height_mode=spec.height_mode,
                                  floor_m_s=spec.floor_m_s)
        self.n_data = int(dense_layer(profile)[1].shape[0])
        self.chunk = max(1, int(round(spec.record_interval / base.config.dt)))

    def warm_states(self, ws, batch: int):
        """``batch`` copies of the :class:`snowjax.run.WarmStart` ``ws`` (a steady flow of the
        same column, e.g. a ``snowjax reproduce`` file's final state) as batched States."""
        from snowjax.run import warm_state

        eng = self.engine
        one = warm_state(eng.sim, ws, eng.system, self.config, eng.start.neighbors)
        return eng.adopt([one] * int(batch))

    def __call__(self, u, states=None, transient: float = 1.0, progress=None):
        """Losses [B] and profiles of members u [B, 3]; ``states``: batched States to start
        from (None: the spec's start). Returns (losses, profiles, final states, error codes)."""
        from snowjax.run import coarse_grain_frames

        eng = self.engine
        u = np.asarray(u, float)
        b = u.shape[0]
        st = eng.init(b) if states is None else states
        # pad the batch to a multiple of the device count (repeats of the last member, dropped
        # below), so that an odd curvature batch is still split over all devices
        pad = (-b) % len(eng.devices)
        if pad:
            u = np.concatenate([u, np.repeat(u[-1:], pad, 0)])
            st = jax.tree_util.tree_map(
                lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]), st)
        theta = to_physical(u, self.spec.mu_bounds)
        params = eng.params(theta[:, 0], theta[:, 1], theta[:, 2])
        n_tr = int(round(transient / self.spec.record_interval))
        n_av = max(2, int(round(self.spec.average / self.spec.record_interval)))
        for k in range(n_tr):
            st, _ = eng.run_chunk(st, params, self.chunk)
            if progress is not None:
                progress(k + 1, n_tr + n_av)
        frames = []
        for k in range(n_av):
            st, _ = eng.run_chunk(st, params, self.chunk)
            frames.append(eng.snapshots(st, params))
            if progress is not None:
                progress(n_tr + k + 1, n_tr + n_av)
        if pad:
            st = jax.tree_util.tree_map(lambda x: x[:b], st)
        err = np.asarray(st.error)
        losses, profiles = np.full(b, np.nan), []
        for m in range(b):
            if err[m]:
                profiles.append(None)
                continue
            p = coarse_grain_frames([jax.tree_util.tree_map(lambda x, m=m: x[m], f)
                                     for f in frames], self.config)
            sim = SimulatedProfile(jnp.asarray(p.height), jnp.asarray(p.velocity),
                                   jnp.asarray(p.velocity_std), jnp.asarray(p.flow_height))
            losses[m] = float(self.misfit(sim))
            profiles.append(p)
        return losses, profiles, st, err


# -- the result file -----------------------------------------------------------------------

def _same_profile(ds: xr.Dataset, profile: VelocityProfile) -> bool:
    """Whether ``ds`` (a fit file) was made against ``profile``: the same numbers and labels."""
    arrays = (("data_height", profile.height), ("data_velocity", profile.velocity),
              ("data_velocity_std", profile.velocity_std))
    for name, values in arrays:
        stored = ds[name].values if name in ds.variables else None
        if stored is None or stored.shape != np.shape(values) or not np.allclose(
                stored, values, rtol=1e-12, atol=0.0, equal_nan=True):
            return False
    return all(ds.attrs.get(f"profile_{k}") == str(v) for k, v in profile.metadata().items())


def _empty(spec: FitSpec, base, profile: VelocityProfile, n_iter: int) -> xr.Dataset:
    from snowjax import __version__
    from snowjax.io import spec_to_json

    s = len(spec.starts)
    dims3 = ("iteration", "start", "parameter")
    nan3 = np.full((n_iter, s, 3), np.nan)
    nan2 = np.full((n_iter, s), np.nan)
    ds = xr.Dataset(
        {
            "u": (dims3, nan3.copy(), {"long_name": "unconstrained coordinates (ln eta_a, ln "
                                                    "eta_f, logit mu_g)"}),
            "theta": (dims3, nan3.copy(), {"long_name": "parameters (eta_a, eta_f, mu_g)"}),
            "loss": (("iteration", "start"), nan2.copy(),
                     {"long_name": "smoothed misfit chi2 (mean of the 2K samples)"}),
            "loss_std": (("iteration", "start"), nan2.copy(),
                         {"long_name": "standard error of the smoothed misfit"}),
            "grad": (dims3, nan3.copy(), {"long_name": "antithetic gradient of the smoothed "
                                                       "misfit in u"}),
            "grad_std": (dims3, nan3.copy(), {"long_name": "standard error of grad "
                                                           "(estimator spread)"}),
            "sample_u": (("iteration", "member", "parameter"),
                         np.full((n_iter, s * 2 * spec.pairs, 3), np.nan),
                         {"long_name": "u of every simulated member (start-major: +eps pairs, "
                                       "then -eps pairs)"}),
            "sample_loss": (("iteration", "member"), np.full((n_iter, s * 2 * spec.pairs), np.nan),
                            {"long_name": "chi2 of every simulated member"}),
            "failed_members": (("iteration", "start"), np.zeros((n_iter, s), np.int32),
                               {"long_name": "members of the start with a simulation error"}),
            "converged": (("iteration", "start"), np.zeros((n_iter, s), np.int8),
                          {"long_name": "stopping criterion met at this iteration"}),
            "data_velocity": (("data_height",), np.asarray(profile.velocity),
                              {"units": "m s-1", "long_name": "measured velocity"}),
            "data_velocity_std": (("data_height",), np.asarray(profile.velocity_std),
                                  {"units": "m s-1", "long_name": "measured spread"}),
        },
        coords={"iteration": np.arange(n_iter), "start": np.arange(s),
                "parameter": list(PARAMETERS),
                "data_height": ("data_height", np.asarray(profile.height), {"units": "m"})},
    )
    meta = {f"profile_{k}": str(v) for k, v in profile.metadata().items()}
    ds.attrs.update({
        "title": "snowjax fit", "Conventions": "CF-1.10", "snowjax_version": __version__,
        "history": f"{_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}: "
                   f"snowjax fit (snowjax {__version__})",
        "snowjax_fit": spec.to_json(), "snowjax_spec": spec_to_json(base), "status": "running",
        "completed_iterations": 0, **meta,
    })
    return ds


def _opt(spec: FitSpec):
    return optax.chain(optax.clip_by_global_norm(spec.clip), optax.adam(spec.learning_rate))


def _save_opt_state(ds: xr.Dataset, state) -> None:
    leaves = jax.tree_util.tree_leaves(state)
    for k, leaf in enumerate(leaves):
        a = np.asarray(leaf)
        name = f"opt_state_{k}"
        if name in ds:
            ds = ds.drop_vars(name)
        ds[name] = (tuple(f"opt_state_{k}_dim{d}" for d in range(a.ndim)), a)
    return ds


def _load_opt_state(ds: xr.Dataset, template):
    leaves, treedef = jax.tree_util.tree_flatten(template)
    new = [jnp.asarray(ds[f"opt_state_{k}"].values, dtype=np.asarray(leaf).dtype)
           for k, leaf in enumerate(leaves)]
    return jax.tree_util.tree_unflatten(treedef, new)


# -- the fit -------------------------------------------------------------------------------

def fit(profile: VelocityProfile, base, spec: FitSpec = FitSpec(), out=None, column=None,
        progress: bool = False, log: Callable[[str], None] | None = None,
        initial=None, initial_source: str = "", redo_curvature: bool = False) -> xr.Dataset:
    """Fit (eta_a, eta_f, mu_g) of ``base`` (a :class:`snowjax.run.RunSpec`, smooth rule) to
    ``profile``. With ``out`` the Dataset is rewritten after each iteration and resumed from.

    ``initial``: a :class:`snowjax.run.WarmStart` of the same column (e.g. the steady state of a
    paper scenario near the expected optimum) that every member starts from instead of the
    spec's cold start; the first iteration (and every cold iteration) still runs ``spinup``
    seconds before averaging. ``initial_source`` names it in the result's attributes.

    ``redo_curvature``: with a finished ``out``, run its curvature batch again (every member
    from ``initial``, or cold, with the full ``spinup``; the iterates are kept) and rewrite the
    best values and uncertainties; a file still iterating is resumed as usual."""
    from snowjax.io import read_dataset, spec_to_json, write_dataset

    if base.rule != "smooth":
        raise ValueError("fit: the gradient needs the smooth bond rule (RunSpec.rule='smooth')")
    out = Path(out) if out is not None else None
    n_s, k_p = len(spec.starts), int(spec.pairs)
    lo_hi = spec.mu_bounds
    opt = _opt(spec)
    u = jnp.asarray(to_unconstrained(np.array(spec.starts), lo_hi))
    opt_state = jax.vmap(opt.init)(u)
    ds, first, redoing = None, 0, False
    if out is not None and out.exists():
        ds = read_dataset(out)
        differ = []
        if ds.attrs.get("snowjax_fit") != spec.to_json():
            stored = json.loads(ds.attrs.get("snowjax_fit", "{}"))
            now = json.loads(spec.to_json())
            keys = sorted(k for k in set(stored) | set(now) if stored.get(k) != now.get(k))
            differ.append("fit settings (" + ", ".join(
                f"{k}: {stored.get(k)!r} in the file, {now.get(k)!r} now" for k in keys) + ")")
        if ds.attrs.get("snowjax_spec") != spec_to_json(base):
            differ.append("simulation settings (the RunSpec)")
        if not _same_profile(ds, profile):
            differ.append(f"profile (the file fits {ds.attrs.get('profile_name', '?')!r}, this "
                          f"call {profile.metadata().get('name', '?')!r}, or their numbers differ)")
        if ds.attrs.get("initial_state", "") != initial_source:
            differ.append(f"initial state ({ds.attrs.get('initial_state', '') or 'cold start'!r}"
                          f" in the file, {initial_source or 'cold start'!r} now)")
        if differ:
            raise ValueError(f"{out} holds a different fit: " + "; ".join(differ) +
                             "; rerun with the same settings to resume, or use another --out")
        first = int(ds.attrs["completed_iterations"])
        if first:
            u = jnp.asarray(json.loads(ds.attrs["next_u"]))
            opt_state = _load_opt_state(ds, opt_state)
            if ds.attrs["status"] == "complete":
                if not redo_curvature:
                    return ds
                first, redoing = spec.max_iter, True  # straight to the curvature batch
                # keep what the iterations wrote (the variables of an empty fit file, the
                # optax state); the rest is the curvature batch's, rewritten by _finish
                keep = set(_empty(spec, base, profile, 1).data_vars)
                ds = ds.drop_vars([k for k in ds.data_vars if k not in keep
                                   and not k.startswith("opt_state_")]
                                  + [c for c in ("parameter_", "mode", "fit_height")
                                     if c in ds.coords])
                ds.attrs["history"] += (
                    f"\n{_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}: "
                    "curvature batch redone from the initial state")
    if ds is None:
        ds = _empty(spec, base, profile, spec.max_iter)
        ds.attrs["initial_state"] = initial_source
    ev = Evaluator(profile, base, spec, column=column)
    start_states = None if initial is None else ev.warm_states(initial, n_s * 2 * k_p)
    log = log or (lambda msg: None)
    rng = np.random.default_rng(spec.seed)
    eps_all = rng.standard_normal((spec.max_iter, n_s, k_p, 3)) * spec.mask  # fixed: no noise
    done = ds["converged"].values.max(0).astype(bool) if first else np.zeros(n_s, bool)
    states = None
    wall0 = _time.perf_counter()
    ds.attrs["status"] = "running"
    try:
        for it in range(first, spec.max_iter):
            if done.all():  # resumed after every start had stopped: to the curvature batch
                break
            eps = eps_all[it]
            un = np.asarray(u)
            plus = un[:, None, :] + spec.smoothing * eps
            minus = un[:, None, :] - spec.smoothing * eps
            members = np.concatenate([plus, minus], 1).reshape(n_s * 2 * k_p, 3)
            if states is None:  # cold (or from ``initial``): the full spin-up
                losses, _, new_states, err = ev(members, start_states, spec.spinup)
            else:
                losses, _, new_states, err = ev(members, states, spec.relax)
            states = new_states if spec.warm_start else None
            err = np.asarray(err)
            if states is not None and err.any():
                states = heal_states(states, err, 2 * k_p)
                if states is None:
                    log(f"iteration {it + 1}: every member failed; the next one starts anew")
                else:
                    log(f"iteration {it + 1}: {int(np.count_nonzero(err))} member(s) failed; "
                        "their slots continue from a healthy member's flow")
            ds["sample_u"].values[it] = members
            ds["sample_loss"].values[it] = losses
            losses = losses.reshape(n_s, 2, k_p)
            failed = np.asarray(err).reshape(n_s, 2 * k_p).astype(bool).sum(1)
            # a failed member voids its pair: both get the start's mean finite loss, so that the
            # pair adds nothing to the gradient (the estimate then averages fewer pairs)
            bad = ~np.isfinite(losses).all(1, keepdims=True)  # [S, 1, K]
            with np.errstate(invalid="ignore"):
                fill = np.nanmean(np.where(np.isfinite(losses), losses, np.nan), axis=(1, 2),
                                  keepdims=True) if np.isfinite(losses).any() else 0.0
            losses = np.where(bad, fill, losses)
            g, g_std, loss, loss_std = antithetic_gradient(losses[:, 0], losses[:, 1], eps,
                                                           spec.smoothing)
            g = np.where(done[:, None], 0.0, g)
            ds["u"].values[it] = un
            ds["theta"].values[it] = to_physical(un, lo_hi)
            ds["loss"].values[it], ds["loss_std"].values[it] = loss, loss_std
            ds["grad"].values[it], ds["grad_std"].values[it] = g, g_std
            ds["failed_members"].values[it] = failed
            # stopping: no relative improvement of the best loss by rel_tol within patience
            hist = ds["loss"].values[: it + 1]
            for s in range(n_s):
                if done[s] or it + 1 <= spec.patience:
                    continue
                best_before = np.nanmin(hist[: it + 1 - spec.patience, s])
                recent = np.nanmin(hist[it + 1 - spec.patience:, s])
                if not recent < best_before * (1.0 - spec.rel_tol):
                    done[s] = True
            ds["converged"].values[it] = done
            updates, opt_state = jax.vmap(opt.update)(jnp.asarray(g), opt_state, u)
            u = jnp.where(jnp.asarray(done)[:, None], u, optax.apply_updates(u, updates))
            ds.attrs["completed_iterations"] = it + 1
            ds.attrs["wall_time_s"] = float(ds.attrs.get("wall_time_s", 0.0)) + (
                _time.perf_counter() - wall0)
            wall0 = _time.perf_counter()
            ds = _save_opt_state(ds, opt_state)
            # the next iterate, for resuming
            ds.attrs["next_u"] = json.dumps(np.asarray(u).tolist())
            if out is not None:
                write_dataset(ds, out)
            th = to_physical(un, lo_hi)
            log(f"iteration {it + 1}/{spec.max_iter}: " + "; ".join(
                f"start {s}: chi2 {loss[s]:.3f} +- {loss_std[s]:.3f} at eta_a {th[s, 0]:.3g} "
                f"eta_f {th[s, 1]:.3g} mu_g {th[s, 2]:.3f}{' (stopped)' if done[s] else ''}"
                for s in range(n_s)))
            if done.all():
                break
        ds = _finish(ds, ev, spec, states, log, initial)
        if redoing:  # the first curvature batch stays counted in wall_time_s
            ds.attrs["curvature_redo_wall_time_s"] = _time.perf_counter() - wall0
        else:
            ds.attrs["wall_time_s"] = float(ds.attrs.get("wall_time_s", 0.0)) + (
                _time.perf_counter() - wall0)  # the curvature batch included
        ds.attrs["status"] = "complete"
    except KeyboardInterrupt:
        ds.attrs["status"] = "interrupted"
        if out is not None:
            write_dataset(ds, out)
        raise
    if out is not None:
        write_dataset(ds, out)
    return ds


def heal_states(states, err, group: int):
    """Batched States with every failed member (``err`` [B] nonzero) replaced by a healthy one.

    A failed member's state keeps its error code and its broken configuration, so a member
    that continued from it would fail again. The donor is the first healthy member of the same
    start (members ``s * group ... (s + 1) * group - 1``), else the first healthy member of the
    batch. Returns None when every member failed (the next iteration then starts anew)."""
    err = np.asarray(err).astype(bool)
    ok = np.flatnonzero(~err)
    if ok.size == 0:
        return None
    idx = np.arange(err.size)
    for m in np.flatnonzero(err):
        same = ok[(ok // group) == (m // group)]
        idx[m] = same[0] if same.size else ok[0]
    if np.array_equal(idx, np.arange(err.size)):
        return states
    return jax.tree_util.tree_map(lambda x: x[idx], states)


def curvature_donor(last_losses, start: int, per: int) -> int:
    """The member (index into the last iteration's batch, ``per`` members per start) whose
    state every curvature member continues from: ``start``'s member with the lowest finite
    chi2 in the last iteration (its first member if none is finite)."""
    last = np.asarray(last_losses, float).reshape(-1, per)[start]
    ok = np.isfinite(last)
    return start * per + (int(np.argmin(np.where(ok, last, np.inf))) if ok.any() else 0)


def _finish(ds: xr.Dataset, ev: Evaluator, spec: FitSpec, states, log,
            initial=None) -> xr.Dataset:
    """Best iterate, curvature batch, uncertainties, fitted profile."""
    n = int(ds.attrs["completed_iterations"])
    loss = ds["loss"].values[:n]
    window = loss[max(0, n - spec.patience):]
    s_best = int(np.nanargmin(np.nanmean(window, 0)))
    it_best = int(np.nanargmin(loss[:, s_best]))
    u_best = ds["u"].values[it_best, s_best]
    lo_hi = spec.mu_bounds
    rng = np.random.default_rng(spec.seed + 1)
    c = int(spec.curvature_pairs)
    eps = rng.standard_normal((c, 3)) * spec.mask
    d = np.concatenate([np.zeros((1, 3)), spec.curvature_step * eps,
                        -spec.curvature_step * eps])
    members = u_best[None, :] + d
    # warm start every curvature member from one state: the best start's member that fitted
    # best in the last iteration. One common state (not each slot's own) keeps the batch's
    # differences due to the parameters, and a slot whose flow stopped or failed is not
    # carried on (a stopped cohesive plug stays stopped: that was chi2's floor in a tail fit)
    st = None
    if states is not None:
        per = 2 * spec.pairs
        donor = curvature_donor(ds["sample_loss"].values[n - 1], s_best, per)
        st = jax.tree_util.tree_map(lambda x: x[np.full(members.shape[0], donor)], states)
        losses, profiles, _, err = ev(members, st, spec.relax)
    else:
        st = None if initial is None else ev.warm_states(initial, members.shape[0])
        losses, profiles, _, err = ev(members, st, spec.spinup)
    # the quadratic is fitted to the curvature batch and to every member the optimiser ran
    # within radius R of u* (R = 2 max(h, s), free coordinates): the misfit is noisy, and
    # the many samples along the path fix its bowl much better than 2C+1 local ones
    fr = np.flatnonzero(spec.mask)
    su = ds["sample_u"].values[:n].reshape(-1, 3)
    sl = ds["sample_loss"].values[:n].ravel()
    radius = 2.0 * max(spec.curvature_step, spec.smoothing)
    near = np.isfinite(sl) & (np.linalg.norm((su - u_best)[:, fr], axis=1) <= radius)
    d = np.concatenate([d, su[near] - u_best])
    losses_all = np.concatenate([losses, sl[near]])
    ok = np.isfinite(losses_all)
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
    w_f, v_f = np.linalg.eigh(0.5 * ev.n_data * h_free)
    with np.errstate(divide="ignore"):
        inv_w = np.where(w_f > 0, 1.0 / np.where(w_f > 0, w_f, 1.0), np.inf)
    var_u = np.zeros(3)  # fixed parameters: no uncertainty from this fit
    fisher_var = np.einsum("ik,k,ik->i", v_f, inv_w, v_f)  # diag of V diag(1/w) V^T
    var_u[fr] = fisher_var + np.diag(cov_loc)
    w = np.full(3, np.nan)
    v = np.zeros((3, 3))
    w[: fr.size] = w_f
    v[np.ix_(fr, np.arange(fr.size))] = v_f
    jac = jacobian_diag(u_best, lo_hi)
    theta_best = to_physical(u_best, lo_hi)
    curv_std = np.sqrt(var_u) * jac
    final_u = ds["u"].values[n - 1]
    spread = np.std(to_physical(final_u, lo_hi), axis=0, ddof=1) if final_u.shape[0] > 1 \
        else np.full(3, np.nan)
    std = np.fmax(curv_std, spread)
    ds = ds.assign({
        "hessian": (("parameter", "parameter_"), h,
                    {"long_name": "Hessian of chi2 in u (quadratic fit of the curvature batch)"}),
        "fisher_eigenvalues": (("mode",), w, {"long_name": "eigenvalues of K'/2 H over the free "
                                                          "parameters (NaN: unused mode); <= 0: "
                                                          "unconstrained direction"}),
        "fisher_eigenvectors": (("parameter", "mode"), v, {"long_name": "eigenvectors (columns) "
                                                                        "in u"}),
        "curvature_loss": (("curvature_member",), losses_all,
                           {"long_name": "chi2 of the quadratic fit's samples: the curvature "
                                         "batch at u* + d (member 0: u*), then the optimiser's "
                                         "members within R"}),
        "curvature_offset": (("curvature_member", "parameter"), d),
    })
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
    partial = partial_uncertainties(ds, lo_hi)
    for name, values in partial.items():
        for k, pname in enumerate(PARAMETERS):
            ds[f"{pname}_{name}"] = ((), float(values[k]), {"long_name": _PARTIAL_DOC[name]})
    ds.attrs["best_start"], ds.attrs["best_iteration"] = s_best, it_best
    ds.attrs["polished"] = int(polished)  # best = curvature-batch minimum (within 2 h of u*)
    try:
        import resource

        ds.attrs["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    except ImportError:  # pragma: no cover (not on Windows)
        pass
    ds.attrs["unconstrained_directions"] = int(np.sum(w_f <= 0))
    ds.attrs["free_parameters"] = ",".join(spec.free)
    p = profiles[0]
    if p is not None:
        ds = ds.assign_coords(fit_height=("fit_height", p.height, {"units": "m"}))
        ds["fit_velocity"] = (("fit_height",), p.velocity, {"units": "m s-1"})
        ds["fit_velocity_std"] = (("fit_height",), p.velocity_std, {"units": "m s-1"})
        ds["fit_flow_height"] = ((), p.flow_height, {"units": "m"})
        ds["fit_loss"] = ((), float(losses[0]), {"long_name": "chi2 at the best parameters"})
    log("best: " + ", ".join(f"{nm} = {theta_best[k]:.3g} +- {std[k]:.2g}"
                             for k, nm in enumerate(PARAMETERS)) +
        f" (chi2 {losses[0]:.3f}; {int(np.sum(w_f <= 0))} unconstrained direction(s))")
    if np.any(w_f <= 0):
        log("within the constrained directions only: " + ", ".join(
            f"{nm} +- {partial['constrained_std'][k]:.2g}" for k, nm in enumerate(PARAMETERS)) +
            "; the others held at the best values: " + ", ".join(
            f"{nm} +- {partial['conditional_std'][k]:.2g}" for k, nm in enumerate(PARAMETERS)))
    return ds


_PARTIAL_DOC = {
    "conditional_std": "uncertainty of this parameter with the other free ones held at the best "
                       "values (1/sqrt of the Fisher diagonal; inf where that is <= 0); data term "
                       "only",
    "constrained_std": "uncertainty within the constrained directions only (Fisher pseudo-"
                       "inverse over the modes with eigenvalue > 0); data term only; it says "
                       "nothing about the unconstrained directions, along which it is unbounded",
}


def partial_uncertainties(ds: xr.Dataset, mu_bounds=None) -> dict[str, np.ndarray]:
    """Finite uncertainties for a fit whose full ``*_std`` may be infinite.

    From the Fisher eigen-decomposition F = V diag(w) V^T that :func:`fit` stores
    (``fisher_eigenvalues``, ``fisher_eigenvectors``, in u) and the best parameters:

    - ``conditional_std``: 1/sqrt(F_ii), each parameter alone with the others held at the best
      values (never larger than the full std; inf where F_ii <= 0);
    - ``constrained_std``: sqrt of the diagonal of V diag(1/w, w > 0; 0 otherwise) V^T, the
      spread that the constrained directions allow; a parameter that lies wholly along an
      unconstrained direction gets 0 here and inf in ``*_std``, so read the two together.

    Both are mapped to physical units with the coordinate Jacobian at the best point, as
    ``*_std`` is, and both omit the regression's placement noise and the start spread that
    ``*_std`` includes. Works on a fit file written before these variables existed."""
    if mu_bounds is None:
        mu_bounds = tuple(json.loads(ds.attrs["snowjax_fit"])["mu_bounds"])
    w = np.asarray(ds["fisher_eigenvalues"].values, float)
    v = np.asarray(ds["fisher_eigenvectors"].values, float)
    used = np.isfinite(w)
    w, v = w[used], v[:, used]  # [m], [3, m]
    theta = np.array([float(ds[name]) for name in PARAMETERS])
    jac = jacobian_diag(to_unconstrained(theta, mu_bounds), mu_bounds)
    fii = np.einsum("ik,k,ik->i", v, w, v)
    free = np.abs(v).sum(1) > 0  # a fixed parameter has a zero row
    with np.errstate(divide="ignore"):
        cond = np.where(fii > 0, 1.0 / np.sqrt(np.where(fii > 0, fii, 1.0)), np.inf)
        inv_w = np.where(w > 0, 1.0 / np.where(w > 0, w, 1.0), 0.0)
    cons = np.sqrt(np.einsum("ik,k,ik->i", v, inv_w, v))
    cond = np.where(free, cond, 0.0)
    return {"conditional_std": cond * jac, "constrained_std": cons * jac}


def plot_fit(ds: xr.Dataset, path) -> Path:
    """PNG of the fitted profile over the data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
    y = ds["data_height"].values
    ax[0].errorbar(ds["data_velocity"].values, y, xerr=ds["data_velocity_std"].values, fmt="o",
                   color="k", ms=4, label=f"data: {ds.attrs.get('profile_name', '')}")
    if "fit_velocity" in ds:
        yf = ds["fit_height"].values
        ok = yf <= float(ds["fit_flow_height"]) + 1e-9
        u, s = ds["fit_velocity"].values[ok], ds["fit_velocity_std"].values[ok]
        chi2 = f" (chi2 {float(ds['fit_loss']):.3g})" if "fit_loss" in ds else ""
        ax[0].plot(u, yf[ok], "C0-", label="fit" + chi2 + ": " + ", ".join(
            f"{k} {float(ds[k]):.3g}+-{float(ds[k + '_std']):.2g}" for k in PARAMETERS))
        ax[0].fill_betweenx(yf[ok], u - s, u + s, color="C0", alpha=0.2)
    ax[0].set_xlabel("velocity [m/s]")
    ax[0].set_ylabel("height above ground [m]")
    ax[0].legend(fontsize=7, loc="upper left")
    n = int(ds.attrs["completed_iterations"])
    for s in ds["start"].values:  # iterations counted from 1, as the log counts them
        ax[1].errorbar(np.arange(1, n + 1), ds["loss"].values[:n, s],
                       yerr=ds["loss_std"].values[:n, s], marker=".", label=f"start {s}")
    if "best_iteration" in ds.attrs:
        it, st = int(ds.attrs["best_iteration"]), int(ds.attrs["best_start"])
        ax[1].plot(it + 1, ds["loss"].values[it, st], "k*", ms=12, label="best iterate")
    ax[1].set_xlabel("iteration")
    ax[1].set_ylabel("smoothed chi2")
    ax[1].set_yscale("log")
    ax[1].legend(fontsize=8)
    fig.suptitle(f"snowjax fit ({ds.attrs.get('status', '')}); data: "
                 f"{ds.attrs.get('profile_method', '')}", fontsize=9)
    from snowjax.plot import save_figure

    return save_figure(fig, path, dpi=120, tight=True)


def synthetic_profile(base, theta: Sequence[float], spec: FitSpec, column=None,
                      rule: str = "exact", spread_floor: float = 0.05) -> VelocityProfile:
    """A twin-experiment profile: the simulator (``rule``, default exact) at known parameters,
    run with the fit's protocol (spinup, then the averaging window), sampled at 0.125 m."""
    from snowjax.run import coarse_grain_frames
    from snowjax.setup import build_column
    from snowjax.sweep import BatchEngine

    b = dataclasses.replace(base, rule=rule)
    if column is None:
        column = build_column(b.config, b.seed)
    eng = BatchEngine(column, b)
    params = eng.params([theta[0]], [theta[1]], [theta[2]])
    st = eng.init(1)
    chunk = max(1, int(round(spec.record_interval / b.config.dt)))
    for _ in range(int(round(spec.spinup / spec.record_interval))):
        st, _ = eng.run_chunk(st, params, chunk)
    frames = []
    for _ in range(max(2, int(round(spec.average / spec.record_interval)))):
        st, _ = eng.run_chunk(st, params, chunk)
        frames.append(jax.tree_util.tree_map(lambda x: x[0], eng.snapshots(st, params)))
    if int(np.asarray(st.error)[0]):
        raise RuntimeError("synthetic profile: the simulation failed")
    p = coarse_grain_frames(frames, b.config)
    top = 0.125 * math.floor(0.9 * p.flow_height / 0.125)
    y = np.arange(0.125, top + 1e-9, 0.125)
    u = np.interp(y, p.height, p.velocity)
    s = np.fmax(np.interp(y, p.height, p.velocity_std), spread_floor)
    return VelocityProfile(
        y, u, s, source=f"snowjax twin experiment ({rule} rule) at eta_a={theta[0]}, "
        f"eta_f={theta[1]}, mu_g={theta[2]}", method="synthetic, simulated",
        name="twin", licence="generated by snowjax", dense_height_m=float(y[-1]),
        window=(spec.spinup, spec.spinup + spec.average))
