"""Fit (eta_a, eta_f, mu_g) to a measured velocity profile.

The misfit is smoothed with Gaussian noise in unconstrained coordinates; its gradient is
estimated from antithetic pairs that run, for all starts together, as one batched rollout;
Adam (optax) with clipping steps each start; a curvature batch at the optimum gives the
uncertainty. The method and its derivation: ``docs/INVERSION.md``.

Example::

    ds = fit(load_default("front"), base, FitSpec(max_iter=10), out="fit.nc")
    float(ds["mu_g"]), float(ds["mu_g_std"])
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import time as _time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import xarray as xr

from inversion.coordinates import jacobian_diag, to_physical, to_unconstrained
from inversion.estimators import antithetic_gradient, quadratic_hessian
from inversion.finish import (
    POOR_CHI2,
    best_iterate,
    claimed_modes,
    curvature_donor,
    finish,
    misfit_warning,
    recent_mean,
)
from inversion.misfit import dense_layer, make_misfit, simulated_profile
from inversion.packings import check_packings
from inversion.profiles import VelocityProfile
from inversion.uncertainty import (
    ETA_BOUNDS,
    PARAMETERS,
    location_covariance,
    partial_uncertainties,
)
from snowjax.engine import take
from snowjax.plot import plot_fit
from snowjax.setup import column_from_state

__all__ = ["FitSpec", "Evaluator", "fit", "fit_protocol", "heal_states", "stalled_starts",
           "excluded_starts",
           # re-exported from their own modules, for existing imports
           "PARAMETERS", "curvature_donor", "misfit_warning", "claimed_modes", "POOR_CHI2",
           "simulated_profile",
           "to_unconstrained", "to_physical", "jacobian_diag", "antithetic_gradient",
           "quadratic_hessian", "location_covariance", "partial_uncertainties", "plot_fit"]

GRADIENTS = ("smooth", "ad")

EXCLUSION_RUN = 2
"""Iterations running in which a start must trail the leader to stop (:func:`excluded_starts`)."""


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
    stop_sigma: float = 2.0  # an improvement within this many combined stds is none (0: off)
    exclusion_margin: float = 25.0  # chi2; a start this far behind the leader stops (inf: never)
    spinup: float = 5.0  # s, first iteration
    relax: float = 1.0  # s, after each warm start
    average: float = 2.0  # s, averaging window of each profile
    record_interval: float = 0.1  # s
    curvature_pairs: int = 8
    curvature_step: float = 0.25  # h, in u units
    mu_bounds: tuple = (0.05, 1.0)
    eta_bounds: tuple = ETA_BOUNDS  # the prior box of eta_a, eta_f (posterior_std)
    height_mode: str = "absolute"
    floor_m_s: float = 0.5  # misfit uncertainty floor (inversion.misfit)
    warm_start: bool = False  # True: continue each slot's flow (steady flows only)
    restart: bool = False  # True (with warm_start): every iteration starts again from the
    # initial state, each start's iterate spun up as in iteration 1 (path-dependent flows)
    free: tuple = PARAMETERS  # parameters to fit; the others stay at their start values
    seed: int = 0
    gradient: str = "smooth"  # "smooth" (antithetic pairs) or "ad" (inversion.ad_gradient)
    ad_window: float = 0.032  # s, tau of the AD windows (restarted tangents)
    ad_windows: int = 4  # AD windows per member and iteration
    ad_snapshots: int = 4  # frames coarse-grained per AD window
    scan: tuple = ()  # points scored first; the best len(starts) replace the starts' values
    # (scan.py; the file's attribute scan_starts holds the chosen ones)
    direction_slices: bool = True  # check each claimed direction's width (slices.py)
    packings: tuple = ()  # seeds of other packings whose flows at u* widen the claims
    # (packings.py; () : the claims hold for the fit's own packing only)

    def __post_init__(self):
        starts = tuple(tuple(float(v) for v in s) for s in self.starts)
        if not starts:
            raise ValueError("fit: at least one start is needed")
        scan = tuple(tuple(float(v) for v in s) for s in self.scan)
        if scan and len(scan) < len(starts):
            raise ValueError(f"fit: a scan of {len(scan)} points cannot choose {len(starts)} "
                             "starts; scan at least as many points as there are starts")
        lo, hi = (float(v) for v in self.mu_bounds)
        if not 0.0 <= lo < hi <= 1.0:
            raise ValueError(f"fit: mu_bounds must satisfy 0 <= lo < hi <= 1, got {self.mu_bounds}")
        e_lo, e_hi = (float(v) for v in self.eta_bounds)
        if not (0.0 < e_lo < e_hi < math.inf):
            raise ValueError(f"fit: eta_bounds must satisfy 0 < lo < hi < inf, got "
                             f"{self.eta_bounds}")
        for k, s in enumerate(starts + scan):
            what = "start" if k < len(starts) else "scan point"
            if len(s) != 3:
                raise ValueError(f"fit: a {what} is (eta_a, eta_f, mu_g), got {s}")
            a, f, g = s
            if not (a > 0 and f > 0 and math.isfinite(a) and math.isfinite(f)):
                raise ValueError(f"fit: eta_a and eta_f must be in (0, inf), got {s}")
            if not (e_lo <= a <= e_hi and e_lo <= f <= e_hi):
                raise ValueError(f"fit: {what} eta_a, eta_f {a}, {f} must lie inside eta_bounds "
                                 f"({e_lo}, {e_hi})")
            if not lo < g < hi:
                raise ValueError(f"fit: {what} mu_g {g} must lie strictly inside mu_bounds "
                                 f"({lo}, {hi})")
        for name in ("smoothing", "learning_rate", "clip", "relax", "average", "record_interval",
                     "curvature_step"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"fit: {name} must be > 0, got {getattr(self, name)}")
        if self.gradient not in GRADIENTS:
            raise ValueError(f"fit: gradient must be one of {GRADIENTS}, got {self.gradient!r}")
        if not float(self.ad_window) > 0:
            raise ValueError(f"fit: ad_window must be > 0 s, got {self.ad_window}")
        if int(self.ad_windows) < 2:
            raise ValueError(f"fit: ad_windows must be >= 2 (its scatter is the standard error), "
                             f"got {self.ad_windows}")
        for name in ("pairs", "max_iter", "patience", "curvature_pairs", "ad_snapshots"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"fit: {name} must be >= 1, got {getattr(self, name)}")
        if self.spinup < 0:
            raise ValueError(f"fit: spinup must be >= 0, got {self.spinup}")
        if not (isinstance(self.seed, int | np.integer) and self.seed >= 0):
            raise ValueError(f"fit: seed must be an integer >= 0, got {self.seed}")
        if not 0 <= float(self.stop_sigma) < math.inf:
            raise ValueError(f"fit: stop_sigma must be >= 0 and finite (0: the relative test "
                             f"only), got {self.stop_sigma}")
        if not float(self.exclusion_margin) > 0:
            raise ValueError(f"fit: exclusion_margin must be > 0 (inf: no start is excluded), "
                             f"got {self.exclusion_margin}")
        if self.restart and not self.warm_start:
            raise ValueError("fit: restart re-runs the warm starts' shared spin-up every "
                             "iteration; it needs warm_start=True")
        if self.average < 2 * self.record_interval:
            raise ValueError("fit: average must span at least two record intervals")
        free = tuple(str(p) for p in self.free)
        if not free or any(p not in PARAMETERS for p in free) or len(set(free)) != len(free):
            raise ValueError(f"fit: free must be distinct names among {PARAMETERS}, got "
                             f"{self.free!r}")
        object.__setattr__(self, "packings", check_packings(self.packings))
        object.__setattr__(self, "free", tuple(p for p in PARAMETERS if p in free))
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "scan", scan)
        object.__setattr__(self, "mu_bounds", (lo, hi))
        object.__setattr__(self, "eta_bounds", (e_lo, e_hi))

    @property
    def mask(self) -> np.ndarray:
        """[3] 1.0 for the free parameters, 0.0 for the fixed ones."""
        return np.array([1.0 if p in self.free else 0.0 for p in PARAMETERS])

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    def same_as(self, stored: str | None) -> bool:
        """Whether ``stored`` (a fit file's ``snowjax_fit``) holds these settings; a setting
        added since the file was written counts at its default."""
        if stored is None:
            return False
        if stored == self.to_json():
            return True
        try:
            return FitSpec(**json.loads(stored)) == self
        except (ValueError, TypeError):
            return False


# -- the simulator side --------------------------------------------------------------------

def fit_protocol(spec: FitSpec, transient: float):
    """The fit's protocol: ``transient`` s, then ``spec.average`` s of snapshots (at least 2)."""
    from snowjax.rollout import Protocol

    dt_rec = spec.record_interval
    n_av = max(2, int(round(spec.average / dt_rec)))
    return Protocol(record_interval=dt_rec, record_duration=n_av * dt_rec, t_min=transient,
                    t_max=transient, fixed=True, min_frames=n_av)


class Evaluator:
    """Misfit of batches of members [B, 3] (in u) on one packing, warm-started slot by slot;
    ``devices``: the JAX devices its batches are split over (default: all local devices)."""

    def __init__(self, profile: VelocityProfile, base, spec: FitSpec, column=None, devices=None):
        from snowjax.engine import BatchEngine
        from snowjax.setup import build_column

        self.spec, self.base = spec, base
        if column is None:
            column = build_column(base.config, base.seed)
        self.engine = BatchEngine(column, base, devices=devices)
        self.config = base.config
        self.profile = profile
        self.misfit = make_misfit(profile, height_mode=spec.height_mode,
                                  floor_m_s=spec.floor_m_s)
        self.n_data = int(dense_layer(profile)[1].shape[0])
        self._ad = None  # the AD estimator, built on first use (spec.gradient == "ad")

    @property
    def chunk_wall(self) -> float:
        """s spent stepping the batched chunks (padded and failed slots included), all calls."""
        return self.engine.chunk_wall

    def warm_states(self, ws, batch: int):
        """``batch`` copies of the :class:`snowjax.engine.WarmStart` ``ws`` (a steady flow of
        the same column, e.g. a ``snowjax reproduce`` file's final state) as batched States."""
        one = self.engine.warm_state(ws)
        return self.engine.adopt([one] * int(batch))

    def spin(self, u, states=None, seconds: float = 1.0):
        """The final States and error codes of members u [B, 3] after ``seconds`` s of flow
        from ``states`` (None: the spec's start), with no recording."""
        from snowjax.rollout import Protocol, Record, rollout

        protocol = Protocol(record_interval=self.spec.record_interval, record_duration=0.0,
                            t_min=seconds, t_max=seconds, fixed=True, min_frames=0)
        results = rollout(self.engine, self._members(u, states), protocol, Record(profiles=False),
                          refill=False)
        if any(r is None or r.status == "interrupted" for r in results):
            raise KeyboardInterrupt("fit interrupted during a spin-up")
        return (self.engine.adopt([r.state for r in results]),
                np.array([r.error_code for r in results]))

    def _members(self, u, states):
        """:class:`snowjax.rollout.Member` s at u [B, 3], from ``states`` (None: the spec's)."""
        from snowjax.rollout import Member

        u = np.asarray(u, float)
        theta = to_physical(u, self.spec.mu_bounds)
        params = self.engine.params(theta[:, 0], theta[:, 1], theta[:, 2])
        return [Member(dataclasses.replace(self.base, eta_a=float(theta[k, 0]),
                                           eta_f=float(theta[k, 1]),
                                           ground_friction=float(theta[k, 2])),
                       take(params, k), start=None if states is None else take(states, k))
                for k in range(u.shape[0])]

    def __call__(self, u, states=None, transient: float = 1.0, progress=None):
        """Losses [B] and profiles of members u [B, 3]; ``states``: batched States to start
        from (None: the spec's start). Returns (losses, profiles, final states, error codes).

        Every member runs ``transient`` s, then averages ``spec.average`` s, through
        :func:`snowjax.rollout.rollout` (one batch, a fixed protocol)."""
        from snowjax.rollout import Record, rollout

        eng = self.engine
        b = np.shape(u)[0]
        protocol = fit_protocol(self.spec, transient)
        members = self._members(u, states)
        n_chunks = protocol.transient_chunks + protocol.n_frames
        count = [0]

        def tick(done, total, t):
            count[0] += 1
            if progress is not None:
                progress(count[0], n_chunks)

        results = rollout(eng, members, protocol, Record(), slots=b, refill=False,
                          progress=tick)
        if any(r is None or r.status == "interrupted" for r in results):
            raise KeyboardInterrupt("fit interrupted during an iteration")
        err = np.array([r.error_code for r in results])
        st = eng.adopt([r.state for r in results])
        losses, profiles = np.full(b, np.nan), []
        for m, r in enumerate(results):
            if err[m] or r.profiles is None:
                profiles.append(None)
                continue
            losses[m] = float(self.misfit(simulated_profile(r.profiles)))
            profiles.append(r.profiles)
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
        initial=None, initial_source: str = "", redo_curvature: bool = False,
        packing_initial=None) -> xr.Dataset:
    """Fit (eta_a, eta_f, mu_g) of ``base`` (a :class:`snowjax.run.RunSpec`, smooth rule) to
    ``profile``. With ``out`` the Dataset is rewritten after each iteration and resumed from.

    ``initial``: a :class:`snowjax.run.WarmStart` of the same column (e.g. the steady state of a
    paper scenario near the expected optimum) that every member starts from instead of the
    spec's cold start; the first iteration (and every cold iteration) still runs ``spinup``
    seconds before averaging. ``initial_source`` names it in the result's attributes. Without
    a ``column`` its disks are the column (:func:`snowjax.setup.column_from_state`: ValueError
    where they are not packing ``base.seed``); with neither, ``base.seed`` is packed.

    ``redo_curvature``: with a finished ``out``, run its curvature batch again (every member
    from ``initial``, or cold, with the full ``spinup``; the iterates are kept) and rewrite the
    best values and uncertainties, with ``spec.packings`` (which may differ from the file's: a
    packing term added to a finished fit); a file still iterating is resumed as usual.

    ``packing_initial``: {seed: WarmStart} of the packings in ``spec.packings`` (each that
    starts like ``initial`` on its own packing; a seed left out starts cold), for the claims'
    packing term (:mod:`inversion.packings`)."""
    from snowjax.io import read_result, same_spec, write_dataset

    if base.rule != "smooth":
        raise ValueError("fit: the gradient needs the smooth bond rule (RunSpec.rule='smooth')")
    check_packings(spec.packings, base.seed)
    unknown = sorted(set(packing_initial or {}) - set(spec.packings))
    if unknown:
        raise ValueError(f"fit: packing_initial has states of packings {unknown} that "
                         f"spec.packings {spec.packings} does not hold")
    out = Path(out) if out is not None else None
    n_s, k_p = len(spec.starts), int(spec.pairs)
    lo_hi = spec.mu_bounds
    opt = _opt(spec)
    u = jnp.asarray(to_unconstrained(np.array(spec.starts), lo_hi))
    opt_state = jax.vmap(opt.init)(u)
    ds, first, redoing = None, 0, False
    if out is not None and out.exists():
        ds = read_result(out, attrs=("snowjax_fit",))
        differ = []
        stored_fit = ds.attrs.get("snowjax_fit")
        if redo_curvature and stored_fit is not None:  # the packing term is the finish's own
            stored_fit = json.dumps({**json.loads(stored_fit), "packings": list(spec.packings)})
        if not spec.same_as(stored_fit):
            stored = json.loads(ds.attrs.get("snowjax_fit", "{}"))
            now = json.loads(spec.to_json())
            keys = sorted(k for k in set(stored) | set(now) if stored.get(k) != now.get(k))
            differ.append("fit settings (" + ", ".join(
                f"{k}: {stored.get(k)!r} in the file, {now.get(k)!r} now" for k in keys) + ")")
        if not same_spec(ds.attrs.get("snowjax_spec"), base):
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
                    if log is not None:
                        log(f"fit: {out} is a complete fit, nothing to run (another --out, or "
                            "deleting it, fits again)")
                    return ds
                first, redoing = spec.max_iter, True  # straight to the curvature batch
                ds.attrs["snowjax_fit"] = spec.to_json()  # its packings may be new
                # keep what the iterations wrote (the variables of an empty fit file, the
                # optax state); the rest is the curvature batch's, rewritten by finish
                keep = set(_empty(spec, base, profile, 1).data_vars)
                ds = ds.drop_vars([k for k in ds.data_vars if k not in keep and not
                                   k.startswith(("opt_state_", "scan_", "iteration_"))]
                                  + [c for c in ("parameter_", "mode", "fit_height", "packing")
                                     if c in ds.coords])
                ds.attrs["history"] += (
                    f"\n{_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}: "
                    "curvature batch redone from the initial state")
    if ds is None:
        ds = _empty(spec, base, profile, spec.max_iter)
        ds.attrs["initial_state"] = initial_source
    if first and not redoing and log is not None:
        log(f"fit: resuming {out} after iteration {first}")
    if column is None and initial is not None:  # its disks are the column: nothing to pack
        column = column_from_state(base.config, initial, base.seed)
    ev = Evaluator(profile, base, spec, column=column)
    start_states = None if initial is None else ev.warm_states(initial, n_s * 2 * k_p)
    log = log or (lambda msg: None)
    rng = np.random.default_rng(spec.seed)
    eps_all = rng.standard_normal((spec.max_iter, n_s, k_p, 3)) * spec.mask  # fixed: no noise
    done = ds["converged"].values.max(0).astype(bool) if first else np.zeros(n_s, bool)
    states = None
    # each start's flows at its lowest chi2 so far (the curvature batch's donor): a flow that
    # left the best iterate's regime afterwards is not carried back to it
    best_states, best_loss, best_iter = None, np.full(n_s, np.inf), np.full(n_s, -1)
    if spec.scan and not first:  # the starts are the scan's best points
        ds, chosen, states = _scan(ds, ev, spec, initial, log)
        u = jnp.asarray(chosen)
        if out is not None:
            write_dataset(ds, out)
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
            # a stopped start is not simulated again unless it leads (see simulated_starts)
            run = simulated_starts(ds["loss"].values[:it], done, spec.patience)
            simulated = np.repeat(run, 2 * k_p)  # [members]
            rows = np.flatnonzero(simulated)
            chunk0 = ev.chunk_wall
            prev = start_states if states is None else states
            if states is None:
                from_, transient = shared_spinup(ev, un, run, 2 * k_p, start_states, log, it)
            else:
                from_, transient = _take(states, rows, members.shape[0]), spec.relax
            run_losses, _, run_states, run_err = ev(members[rows], from_, transient)
            losses = np.full(members.shape[0], np.nan)
            losses[rows] = run_losses
            err = np.zeros(members.shape[0], np.asarray(run_err).dtype)
            err[rows] = np.asarray(run_err)
            new_states = _put(ev.engine, prev, rows, run_states, members.shape[0])
            # restart: the next iteration starts again from the initial state (shared_spinup)
            states = new_states if spec.warm_start and not spec.restart else None
            if states is not None and err.any():
                states = heal_states(states, err, 2 * k_p)
                if states is None:
                    log(f"iteration {it + 1}: every member failed; the next one starts anew")
                else:
                    log(f"iteration {it + 1}: {int(np.count_nonzero(err))} member(s) failed; "
                        "their slots continue from a healthy member's flow")
            ds["sample_u"].values[it] = np.where(simulated[:, None], members, np.nan)
            ds["sample_loss"].values[it] = losses
            losses = losses.reshape(n_s, 2, k_p)
            failed = err.reshape(n_s, 2 * k_p).astype(bool).sum(1)
            # a failed member voids its pair: both get the start's mean finite loss, so that the
            # pair adds nothing to the gradient (the estimate then averages fewer pairs)
            lr = losses[run]
            bad = ~np.isfinite(lr).all(1, keepdims=True)  # [S_run, 1, K]
            with np.errstate(invalid="ignore"):
                fill = np.nanmean(np.where(np.isfinite(lr), lr, np.nan), axis=(1, 2),
                                  keepdims=True) if np.isfinite(lr).any() else 0.0
            lr = np.where(bad, fill, lr)
            g, g_std = np.zeros((n_s, 3)), np.full((n_s, 3), np.nan)
            loss, loss_std = np.full(n_s, np.nan), np.full(n_s, np.nan)
            g[run], g_std[run], loss[run], loss_std[run] = antithetic_gradient(
                lr[:, 0], lr[:, 1], eps[run], spec.smoothing)
            if spec.gradient == "ad":  # the same members' flows, their windowed tangents
                g[run], g_std[run] = ad_gradient(ev, members[rows], run_states, run_err,
                                                 int(run.sum()))
            g = np.where(done[:, None], 0.0, g)
            ds["u"].values[it] = un
            ds["theta"].values[it] = to_physical(un, lo_hi)
            ds["loss"].values[it], ds["loss_std"].values[it] = loss, loss_std
            if spec.warm_start:
                with np.errstate(invalid="ignore"):
                    better = np.isfinite(loss) & (loss < best_loss)
                best_loss[better], best_iter[better] = loss[better], it
                best_states = _keep_best(ev.engine, best_states, new_states, better, 2 * k_p)
            ds["grad"].values[it], ds["grad_std"].values[it] = g, g_std
            ds["failed_members"].values[it] = failed
            # stopping: no improvement of the best loss within patience that beats rel_tol
            # and the estimates' noise
            done |= stalled_starts(ds["loss"].values[: it + 1], ds["loss_std"].values[: it + 1],
                                   spec.patience, spec.rel_tol, spec.stop_sigma)
            excluded = excluded_starts(ds["loss"].values[: it + 1],
                                       ds["loss_std"].values[: it + 1],
                                       spec.exclusion_margin) & ~done
            done |= excluded
            ds["converged"].values[it] = done
            updates, opt_state = jax.vmap(opt.update)(jnp.asarray(g), opt_state, u)
            u = jnp.where(jnp.asarray(done)[:, None], u, optax.apply_updates(u, updates))
            ds.attrs["completed_iterations"] = it + 1
            elapsed = _time.perf_counter() - wall0
            ds.attrs["wall_time_s"] = float(ds.attrs.get("wall_time_s", 0.0)) + elapsed
            if "iteration_wall_time_s" not in ds:  # a file written before it was kept
                ds["iteration_wall_time_s"] = (("iteration",), np.full(ds.sizes["iteration"],
                                                                       np.nan))
            ds["iteration_wall_time_s"].values[it] = elapsed
            ds["iteration_wall_time_s"].attrs.update(
                units="s", long_name="wall time of the iteration: simulation, compilation, "
                                     "estimator, the previous iteration's file write")
            if "iteration_chunk_wall_time_s" not in ds:
                ds["iteration_chunk_wall_time_s"] = (
                    ("iteration",), np.full(ds.sizes["iteration"], np.nan),
                    {"units": "s", "long_name": "of iteration_wall_time_s, the time spent in "
                                                "the batched chunks of steps (the rest: "
                                                "snapshots, coarse-graining, estimator, I/O)"})
            ds["iteration_chunk_wall_time_s"].values[it] = ev.chunk_wall - chunk0
            wall0 = _time.perf_counter()
            ds = _save_opt_state(ds, opt_state)
            # the next iterate, for resuming
            ds.attrs["next_u"] = json.dumps(np.asarray(u).tolist())
            if out is not None:
                write_dataset(ds, out)
            th = to_physical(un, lo_hi)
            log(f"iteration {it + 1}/{spec.max_iter} ({elapsed:.0f} s): " + "; ".join(
                (f"start {s}: chi2 {loss[s]:.3f} +- {loss_std[s]:.2g}" if run[s] else
                 f"start {s}: not simulated") + f" at eta_a {th[s, 0]:.3g} eta_f "
                f"{th[s, 1]:.3g} mu_g {th[s, 2]:.3f}{' (stopped)' if done[s] else ''}"
                for s in range(n_s)))
            if excluded.any():
                log(f"start(s) {', '.join(str(s) for s in np.flatnonzero(excluded))} stopped: "
                    f"chi2 - 2 std above the leader's chi2 + 2 std by more than "
                    f"{spec.exclusion_margin:g} in each of the last {EXCLUSION_RUN} iterations: "
                    "the data "
                    f"reject its iterate against the leader's by more than "
                    f"{spec.exclusion_margin:g} in -2 ln L (docs/INVERSION.md, 'Stopping')")
            if done.all():
                break
        chunk0 = ev.chunk_wall
        if best_states is not None:
            s_b, it_b, _ = best_iterate(ds, spec.patience)
            if best_iter[s_b] != it_b:  # u*'s flows ran before a resume: not kept
                best_states = None
        ds = finish(ds, ev, spec, best_states, log, initial, packing_initial)
        if redoing:  # the first curvature batch stays counted in wall_time_s
            ds.attrs["curvature_redo_wall_time_s"] = _time.perf_counter() - wall0
            ds.attrs["curvature_redo_chunk_wall_time_s"] = ev.chunk_wall - chunk0
        else:
            ds.attrs["curvature_chunk_wall_time_s"] = ev.chunk_wall - chunk0  # its stepping
            ds.attrs["curvature_wall_time_s"] = _time.perf_counter() - wall0
            ds.attrs["wall_time_s"] = float(ds.attrs.get("wall_time_s", 0.0)) + (
                ds.attrs["curvature_wall_time_s"])  # the curvature batch included
        ds.attrs["status"] = "complete"
    except KeyboardInterrupt:
        ds.attrs["status"] = "interrupted"
        if out is not None:
            write_dataset(ds, out)
        raise
    if out is not None:
        write_dataset(ds, out)
    return ds


def _scan(ds: xr.Dataset, ev: Evaluator, spec: FitSpec, initial, log):
    """(ds with the scan's variables, the starts [S, 3] in u, batched States for iteration 1 or
    None): the scan's points scored as one batch from ``initial`` after ``spec.spinup`` s, the
    best ``len(spec.starts)`` chosen. A file that holds the scan is not scanned again (its
    flows are gone, so iteration 1 spins up anew). With ``spec.warm_start`` each start's
    members continue its scan point's flow."""
    from inversion.scan import best_points

    n_s, per = len(spec.starts), 2 * int(spec.pairs)
    if "scan_loss" in ds:
        chosen = np.asarray(json.loads(ds.attrs["scan_starts"]), float)
        log(f"scan: the starts chosen by {ds.attrs.get('scan_points', '?')} points' scan in the "
            "file")
        return ds, chosen, None
    pts = np.array(spec.scan, float)
    u_scan = to_unconstrained(pts, spec.mu_bounds)
    t0 = _time.perf_counter()
    st = None if initial is None else ev.warm_states(initial, pts.shape[0])
    losses, _, new_states, err = ev(u_scan, st, spec.spinup)
    best = best_points(losses, n_s)
    chosen = u_scan[best]
    ds = ds.assign({
        "scan_theta": (("scan_point", "parameter"), pts, {"long_name": "parameters of each "
                                                                        "scan point"}),
        "scan_loss": (("scan_point",), losses, {"long_name": "chi2 of each scan point after "
                                                             "the spin-up (NaN: it failed)"}),
    })
    ds.attrs.update(scan_starts=json.dumps(chosen.tolist()), scan_points=int(pts.shape[0]),
                    scan_chosen=",".join(str(int(k)) for k in best),
                    scan_wall_time_s=_time.perf_counter() - t0)
    log(f"scan ({_time.perf_counter() - t0:.0f} s): " + "; ".join(
        f"({a:.3g}, {f:.3g}, {g:.3g}) chi2 {loss:.3g}" for (a, f, g), loss in
        zip(pts, losses, strict=True)) + " -> starts " + ", ".join(
        "(" + ", ".join(f"{v:.3g}" for v in pts[k]) + ")" for k in best))
    states = None
    if spec.warm_start and not np.asarray(err)[best].any():
        idx = np.repeat(best, per)
        states = jax.tree_util.tree_map(lambda x: x[idx], new_states)
    return ds, chosen, states


def ad_gradient(ev: Evaluator, members, states, err, n_starts: int):
    """The AD estimate per start ([S, 3] gradient and standard error): the windowed tangents
    (:class:`inversion.ad_gradient.WindowedTangents`) of every member that did not fail, at its
    own u (so the mean over a start's members estimates the smoothed objective's gradient, as
    the antithetic pairs do), averaged over its windows; pairs as in
    :func:`inversion.ad_gradient.pair_mean_gradient`."""
    from .ad_gradient import WindowedTangents, pair_mean_gradient

    spec = ev.spec
    if ev._ad is None:
        steps = max(1, int(round(spec.ad_window / ev.config.dt)))
        ev._ad = WindowedTangents(ev, steps, min(spec.ad_snapshots, steps))
    bad = np.asarray(err).astype(bool)
    est = ev._ad(members, states, windows=spec.ad_windows, skip=bad)
    return pair_mean_gradient(est.grad.reshape(n_starts, -1, 3), ~bad.reshape(n_starts, -1))


def simulated_starts(loss, done, patience: int) -> np.ndarray:
    """[S] bool, the starts an iteration simulates: those not stopped, and the one that leads
    (:func:`inversion.finish.recent_mean`'s lowest, from the iterations ``loss`` [I, S] so far)
    even if stopped, so that its members keep sampling the bowl the curvature batch fits
    (:func:`inversion.finish.fit_bowl`). A stopped start that trails costs steps and adds
    nothing: its iterate no longer moves."""
    run = ~np.asarray(done, bool)
    mean = recent_mean(np.asarray(loss, float), patience) if len(loss) else np.array([])
    if np.isfinite(mean).any():
        run[int(np.nanargmin(mean))] = True
    return run


def shared_spinup(ev: Evaluator, u, run, per: int, states, log, it: int):
    """(States, transient) for the members of the starts ``run`` [S] (``per`` each) of an
    iteration with no flows of its own: each start's iterate u [S, 3] first runs ``spinup -
    relax`` s from ``states`` (batched, one per member; None: the spec's start), then every
    member continues from its start's flow for ``relax`` s at its own parameters, as in every
    later iteration. So a member still runs ``spinup`` s before its average, most of it in one
    member per start instead of ``per``. Without ``warm_start`` (the flow's history is part of
    the protocol), with ``spinup <= relax``, or when a start's flow fails, every member spins
    up on its own: (its ``states``, ``spinup``)."""
    spec = ev.spec

    def own():
        return _take(states, np.flatnonzero(np.repeat(run, per)), run.size * per), spec.spinup

    if not spec.warm_start or spec.spinup <= spec.relax:
        return own()
    first = np.flatnonzero(run) * per
    centres, err = ev.spin(np.asarray(u)[run], _take(states, first, run.size * per),
                           spec.spinup - spec.relax)
    if np.asarray(err).any():
        log(f"iteration {it + 1}: the spin-up of start(s) "
            f"{', '.join(str(s) for s in np.flatnonzero(run)[np.asarray(err) != 0])} failed; "
            f"every member spins up {spec.spinup:g} s on its own")
        return own()
    return take(centres, np.repeat(np.arange(first.size), per)), spec.relax


def stalled_starts(loss, loss_std, patience: int, rel_tol: float, sigma: float) -> np.ndarray:
    """[S] bool, the starts whose last ``patience`` iterations of ``loss``, ``loss_std`` [I, S]
    (NaN: not simulated) did not improve on their earlier best: the recent best chi2 is not
    below the earlier best by ``rel_tol`` (relative), or not by ``sigma`` times the two
    estimates' combined standard error (0: the relative test only). An improvement the noise
    does not resolve is no evidence that the start still descends.

    Example::

        stalled_starts([[2.1], [1.2], [1.5], [1.3], [1.0]], [[0.6], [1.1], [1.2], [0.4], [0.3]],
                       4, 0.02, 2.0)  # [True]: 2.1 -> 1.0 is within 2 * 0.67
    """
    loss, std = np.asarray(loss, float), np.asarray(loss_std, float)
    out = np.zeros(loss.shape[1], bool)
    if loss.shape[0] <= patience:
        return out
    for s in range(loss.shape[1]):
        before, recent = loss[:-patience, s], loss[-patience:, s]
        if not (np.isfinite(before).any() and np.isfinite(recent).any()):
            continue
        b, r = int(np.nanargmin(before)), int(np.nanargmin(recent))
        noise = sigma * math.hypot(std[b, s], std[loss.shape[0] - patience + r, s])
        out[s] = not recent[r] < before[b] * (1.0 - rel_tol) or (
            sigma > 0 and math.isfinite(noise) and not recent[r] < before[b] - noise)
    return out


def excluded_starts(loss, loss_std, margin: float, run: int = EXCLUSION_RUN) -> np.ndarray:
    """[S] bool, the starts the data reject against the leader: in each of the last ``run``
    iterations of ``loss``, ``loss_std`` [I, S] (NaN: not simulated), the start's chi2 - 2 std
    exceeds the chi2 + 2 std of that iteration's lowest start by more than ``margin``. Since
    -2 ln L = K_eff chi2 with K_eff >= 1, a margin of 25 rejects the start's iterate at 5 sigma
    at least, whatever the residuals' correlation.

    Example::

        excluded_starts([[1.0, 80.0], [0.9, 90.0]], [[0.1, 5.0], [0.1, 5.0]], 25.0)
        # [False, True]
    """
    loss, std = np.asarray(loss, float), np.asarray(loss_std, float)
    out = np.zeros(loss.shape[1], bool)
    if loss.shape[0] < run or not math.isfinite(margin):
        return out
    out[:] = True
    for row, row_std in zip(loss[-run:], std[-run:], strict=True):
        if not np.isfinite(row).any():
            return np.zeros_like(out)
        lead = int(np.nanargmin(row))
        with np.errstate(invalid="ignore"):
            out &= row - 2.0 * row_std > row[lead] + 2.0 * row_std[lead] + margin
    return out


def _keep_best(engine, best, new, better, per: int):
    """Batched States ``best`` ([S * per] members, or None) with the members of the starts
    ``better`` [S] (those whose chi2 just fell below their best) taken from ``new``: each
    start's flows at its lowest chi2 so far."""
    better = np.asarray(better, bool)
    if not better.any():
        return best
    rows = np.flatnonzero(np.repeat(better, per))
    return _put(engine, best, rows, _take(new, rows, better.size * per), better.size * per)


def _take(states, rows, size: int):
    """Batched States ``states`` ([size] members, or None) at the members ``rows``."""
    if states is None or rows.size == size:
        return states
    return take(states, rows)


def _put(engine, states, rows, new, size: int):
    """Batched States of ``size`` members: ``new`` at ``rows``, ``states`` elsewhere (None: a
    copy of ``new``'s first member). The members are written in place where both batches have
    one table size, so a simulated member's state is exactly ``new``'s; else stacked onto one
    size (:meth:`snowjax.engine.BatchEngine.adopt`)."""
    if rows.size == size:
        return new
    if states is None:
        return take(new, np.zeros(size, int))
    a, b = jax.tree_util.tree_leaves(states), jax.tree_util.tree_leaves(new)
    if jax.tree_util.tree_structure(states) == jax.tree_util.tree_structure(new) and all(
            x.shape[1:] == y.shape[1:] for x, y in zip(a, b, strict=True)):
        def put(x, y):
            x = np.array(x)  # a host copy: written in place without a compiled scatter
            x[rows] = np.asarray(y)
            return x

        return jax.tree_util.tree_map(put, states, new)
    at = {int(m): k for k, m in enumerate(rows)}

    def member(m):
        tree, k = (new, at[m]) if m in at else (states, m)
        return take(tree, k)

    return engine.adopt([member(m) for m in range(size)])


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
    return take(states, idx)
