"""Batched parameter sweeps over (eta_a, eta_f, mu_g): one compiled program per batch.

A sweep is the grid ``eta_a x eta_f x mu_g`` on one packing and one start option
(``RunSpec`` fields other than the three swept numbers are shared). Members are run in batches of
``batch_size``: the batch is a leading axis on every leaf of :class:`snowjax.state.State` and of
:class:`snowjax.params.Params`, stepped with ``jit(vmap(step_fn))`` inside one ``lax.scan``.

Neighbour rebuilds. Under ``vmap`` a per-member ``lax.cond`` becomes a select that evaluates the
rebuild for every member at every step. The batch step therefore uses
``simulator(..., auto_rebuild=False)`` and decides *outside* ``vmap``, once per step: if any
member's criterion (:func:`snowjax.step.needs_rebuild`) asks for it, the batch takes the rebuild
branch, and only the members that asked take the rebuilt list (a per-member select); otherwise
no rebuild is computed. Each member is rebuilt exactly when it would be when run alone.

Devices. With more than one local JAX device (on CPU:
``XLA_FLAGS=--xla_force_host_platform_device_count=2``) the batch axis is split over a 1-D mesh
with ``jax.shard_map``: each device steps its own sub-batch and takes its own rebuild decision.

Failures are per member. A step that sets an error bit (NaN, runaway overlap, stale list, lost
bond) is not applied: the member stays frozen at its last good state with the bit set, and its
``status`` says what happened; the other members go on. A neighbour-list overflow in any member
reallocates one larger list for the whole batch (all members must share its PyTree structure: it
is allocated once, from the member with the most pairs, and the others are rebuilt from it) and
the chunk is redone from its start, as :class:`snowjax.rollout.Runner` does for one run.

Procedure per batch (as :func:`snowjax.run.run`): chunks of ``record_interval`` until every live
member's kinetic energy is steady (:func:`snowjax.rollout.steady_state`) or ``t_max``, then
``record_duration`` of snapshots coarse-grained per member with
:func:`snowjax.run.coarse_grain_frames` on the common height grid ``k 2 r_bar``.

Output (:func:`sweep_to_dataset`): dimensions ``eta_a, eta_f, mu_g, height``; the profile variables
of :mod:`snowjax.io` on all four; per member ``status`` ("pending", "complete", "not-steady",
"failed: ..."), ``error_code``, ``steady_time``, ``flow_height``, ``final_kinetic_energy``,
``final_mean_velocity``, ``final_bond_count``, ``steps``. The file is rewritten atomically after
every batch, so an interrupted sweep resumes (:func:`run_sweep` with the same ``out``) without
redoing finished members.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import time as _time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from . import __version__
from .neighbors import remap_history
from .params import Params, cohesion_from_eta, reference_stress, validate_params
from .rollout import steady_state
from .rules import make_rule
from .run import RunSpec, coarse_grain_frames, snapshot
from .setup import Column, bond_all_contacts, build_column, initial_velocity
from .stability import check_time_step
from .state import ErrorCode, describe_error
from .step import kinetic_energy, needs_rebuild, simulator

__all__ = ["SweepSpec", "BatchEngine", "run_sweep", "sweep_to_dataset", "member_params"]

DONE = ("complete", "not-steady")


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A grid of (eta_a, eta_f, mu_g) on the set-up, rule and times of ``base``."""

    eta_a: tuple
    eta_f: tuple
    mu_g: tuple
    base: RunSpec = RunSpec()
    batch_size: int = 8

    def __post_init__(self):
        for name in ("eta_a", "eta_f", "mu_g"):
            vals = tuple(float(v) for v in getattr(self, name))
            if not vals:
                raise ValueError(f"sweep: {name} needs at least one value")
            if len(set(vals)) != len(vals):
                raise ValueError(f"sweep: {name} values must be distinct, got {vals}")
            object.__setattr__(self, name, vals)
        b = self.base
        if b.steady_window < 2 * b.record_interval:
            raise ValueError(f"sweep: steady_window ({b.steady_window} s) must span at least two "
                             f"record intervals ({b.record_interval} s)")
        if int(self.batch_size) < 1:
            raise ValueError(f"sweep: batch_size must be >= 1, got {self.batch_size}")
        for a in self.eta_a:  # validate each member through RunSpec's own checks
            for f in self.eta_f:
                for g in self.mu_g:
                    dataclasses.replace(self.base, eta_a=a, eta_f=f, ground_friction=g)

    @property
    def shape(self) -> tuple[int, int, int]:
        return len(self.eta_a), len(self.eta_f), len(self.mu_g)

    def members(self) -> list[tuple[int, int, int]]:
        return [tuple(int(i) for i in ix) for ix in np.ndindex(*self.shape)]

    def key(self) -> str:
        """Identity of the sweep in a file: grids + shared spec (resume checks it)."""
        from .io import spec_to_json

        return json.dumps({"eta_a": self.eta_a, "eta_f": self.eta_f, "mu_g": self.mu_g,
                           "base": json.loads(spec_to_json(self.base))}, sort_keys=True)


def member_params(base: Params, eta_a, eta_f, mu_g, sigma_ref: float, r_mean: float) -> Params:
    """Params of members: F_a, sigma_b from (eta_a, eta_f) (paper Eqs 3-4) and mu_g.

    Works on scalars or on arrays [B] (a batch); differentiable."""
    f_a, sigma_b = cohesion_from_eta(eta_a, eta_f, sigma_ref, r_mean)
    shape = jnp.shape(f_a)
    p = base._replace(bond_force=f_a, bond_strength=sigma_b, ground_friction=mu_g)
    return Params(*(jnp.broadcast_to(jnp.asarray(v), shape) for v in p))


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _select(flag, a, b):
    """Per-member select between two batched PyTrees (flag [B])."""

    def sel(x, y):
        f = flag.reshape(flag.shape + (1,) * (x.ndim - 1))
        return jnp.where(f, x, y)

    return jax.tree_util.tree_map(sel, a, b)


class BatchEngine:
    """Compiled batched chunks on one packing.

    ``engine.init(batch)`` -> batched State [B] from the common start; ``engine.run_chunk(states,
    params, n)`` -> (states, observables [B, 5]), reallocating on overflow. ``B`` must be a
    multiple of the device count when several devices are used.
    """

    def __init__(self, column: Column, spec: RunSpec, devices=None):
        cfg = spec.config
        self.spec, self.column, self.config = spec, column, cfg
        self.system = column.system
        self.rule = make_rule(spec.rule, spec.width)
        self.sim = simulator(self.system, cfg, self.rule, auto_rebuild=False)
        self.devices = list(devices) if devices is not None else jax.devices()
        self.dtype = jnp.dtype(cfg.dtype)
        self.extra_capacity = 0
        self.reallocations = 0
        self._chunks: dict = {}
        self._snap = jax.jit(jax.vmap(lambda s, p: snapshot(s, self.system, p, cfg, self.rule)))
        mass = float(jnp.sum(jnp.where(self.system.mobile, self.system.mass, 0.0)))
        self.sigma_ref = reference_stress(mass, cfg, spec.params)
        vel = initial_velocity(column.position, np.asarray(self.system.mobile), spec.start, cfg)
        st = self.sim.init_fn(column.position, vel)
        if spec.start.bonded:
            st = bond_all_contacts(st, self.system, cfg.length)
        self.start = st

    # -- parameters ---------------------------------------------------------------------------
    def params(self, eta_a, eta_f, mu_g) -> Params:
        p = member_params(self.spec.params, jnp.asarray(eta_a, self.dtype),
                          jnp.asarray(eta_f, self.dtype), jnp.asarray(mu_g, self.dtype),
                          self.sigma_ref, self.config.r_mean)
        for k in range(int(jnp.size(p.bond_force))):
            one = Params(*(float(np.ravel(v)[k]) for v in p))
            validate_params(one)
            check_time_step(self.config, one)
        return p.astype(self.dtype)

    # -- states -------------------------------------------------------------------------------
    def init(self, batch: int):
        return _stack([self.start] * batch)

    def _mesh(self, batch: int):
        n = len(self.devices)
        if n > 1 and batch % n == 0:
            return jax.sharding.Mesh(np.array(self.devices), ("batch",))
        return None

    def _chunk_fn(self, n_steps: int, batch: int):
        key = (n_steps, batch)
        if key in self._chunks:
            return self._chunks[key]
        sim, system = self.sim, self.system
        step = jax.vmap(sim.step_fn)
        need_fn = jax.vmap(lambda s: needs_rebuild(s, sim))
        rebuild = jax.vmap(sim.rebuild_fn)

        def observe(s):
            m = jnp.where(system.mobile, system.mass, 0.0)
            n = s.position.shape[0]
            valid = s.neighbors.idx[0] < n
            return jnp.stack([
                kinetic_energy(s, system),
                jnp.sum(m * s.velocity[:, 0]) / jnp.sum(m),
                jnp.max(jnp.where(system.mobile, s.velocity[:, 0], -jnp.inf)),
                jnp.sum(jnp.where(valid, s.history.bond, 0.0)),
                jnp.sum(valid & (s.history.shear != 0)).astype(s.position.dtype),
            ])

        def chunk(states, params):
            def body(s, _):
                need = need_fn(s) & (s.error == 0)
                s = jax.lax.cond(jnp.any(need), lambda s: _select(need, rebuild(s), s),
                                 lambda s: s, s)
                new = step(s, params)
                ok = new.error == 0
                s = _select(ok, new, s)._replace(error=new.error)
                return s, None

            states, _ = jax.lax.scan(body, states, None, length=n_steps)
            return states, jax.vmap(observe)(states)

        mesh = self._mesh(batch)
        if mesh is not None:
            spec = jax.sharding.PartitionSpec("batch")
            chunk = jax.shard_map(chunk, mesh=mesh, in_specs=(spec, spec),
                                  out_specs=(spec, spec), check_vma=False)
        fn = jax.jit(chunk)
        self._chunks[key] = fn
        return fn

    def reallocate(self, states):
        """One larger list for the batch, from the member with the most pairs (host)."""
        self.extra_capacity += 1
        self.reallocations += 1
        builder = self.sim.builder
        pos = np.asarray(states.position)
        best, best_cap = None, -1
        for m in range(pos.shape[0]):
            nb = builder.allocate(jnp.asarray(pos[m]), extra_capacity=self.extra_capacity)
            if nb.idx.shape[1] > best_cap:
                best, best_cap = nb, nb.idx.shape[1]
        n = pos.shape[1]

        def one(s):
            nbrs = builder.rebuild(s.position, best)
            hist, _ = remap_history(s.neighbors.idx, s.history, nbrs.idx, n)
            return s._replace(neighbors=nbrs, history=hist,
                              displacement=jnp.zeros_like(s.displacement),
                              band=builder.bands(s.position),
                              error=(s.error & ~ErrorCode.NEIGHBOR_OVERFLOW).astype(jnp.int32))

        return jax.jit(jax.vmap(one))(states)

    def run_chunk(self, states, params, n_steps: int, max_reallocations: int = 8):
        batch = int(states.position.shape[0])
        good = states
        while True:
            new, obs = self._chunk_fn(n_steps, batch)(good, params)
            err = np.asarray(new.error)
            fresh = (err & ErrorCode.NEIGHBOR_OVERFLOW) & ~(np.asarray(good.error)
                                                             & ErrorCode.NEIGHBOR_OVERFLOW)
            if np.any(fresh) and self.reallocations < max_reallocations:
                good = self.reallocate(good)
                continue
            return new, np.asarray(obs, dtype=float)

    def snapshots(self, states, params):
        return self._snap(states, params)


def _member_status(code: int, steady: bool) -> str:
    if code:
        return f"failed: {describe_error(code)}"
    return "complete" if steady else "not-steady"


def run_batch(engine: BatchEngine, params: Params, n_live: int, progress=None) -> list[dict]:
    """Run one batch (members [B], of which the first ``n_live`` are real) to steady state and
    record it. Returns one dict of results per real member."""
    spec, cfg = engine.spec, engine.config
    batch = int(params.bond_force.shape[0])
    states = engine.init(batch)
    chunk = max(1, int(round(spec.record_interval / cfg.dt)))
    t, times, series = 0.0, [], []
    steady = [None] * batch
    while t < spec.t_max - 1e-9:
        states, obs = engine.run_chunk(states, params, chunk)
        t = float(np.asarray(states.time).max())
        times.append(t)
        series.append(obs)
        if progress is not None:
            progress(t)
        if t + 1e-9 >= spec.t_min:
            err = np.asarray(states.error)
            ke = np.array(series)[:, :, 0]
            steady = [steady_state(times, ke[:, m], window=spec.steady_window,
                                   tolerance=spec.steady_tolerance) for m in range(batch)]
            if all(steady[m].steady or err[m] for m in range(n_live)):
                break
    n_frames = max(1, int(round(spec.record_duration / spec.record_interval)))
    frames = []
    for _ in range(n_frames):
        states, obs = engine.run_chunk(states, params, chunk)
        series.append(obs)
        frames.append(engine.snapshots(states, params))
        if progress is not None:
            progress(float(np.asarray(states.time).max()))
    err = np.asarray(states.error)
    out = []
    for m in range(n_live):
        res = {"error_code": int(err[m]), "steps": int(np.asarray(states.step)[m]),
               "final": series[-1][m]}
        st = steady[m]
        res["steady_time"] = float(st.time) if st is not None else float("nan")
        res["status"] = _member_status(int(err[m]), st is not None and st.steady)
        if not err[m]:
            member_frames = [jax.tree_util.tree_map(lambda x, m=m: x[m], f) for f in frames]
            res["profiles"] = coarse_grain_frames(member_frames, cfg)
        out.append(res)
    return out


# -- Dataset --------------------------------------------------------------------------------

SCALARS = {
    "error_code": ("1", "State.error bits of the member (0: no error)", np.int32, -1),
    "steps": ("1", "time steps run", np.int32, -1),
    "steady_time": ("s", "time the kinetic energy was declared steady", float, np.nan),
    "flow_height": ("m", "flow height from the coarse-grained profiles", float, np.nan),
    "final_kinetic_energy": ("J m-1", "kinetic energy after the last chunk", float, np.nan),
    "final_mean_velocity": ("m s-1", "mean downslope velocity after the last chunk", float,
                            np.nan),
    "final_bond_count": ("1", "sum of bond states after the last chunk", float, np.nan),
}


def height_grid(spec: RunSpec) -> np.ndarray:
    """Common height grid k 2 r_bar of a sweep, up to twice the packing height [m]."""
    from .coarse_grain import default_grid

    return default_grid(2.0 * spec.config.height + spec.config.r_max, spec.config.r_mean)[0]


def empty_dataset(sw: SweepSpec, sigma_ref: float) -> xr.Dataset:
    from .io import PROFILE_VARS, spec_to_json

    shape = sw.shape
    y = height_grid(sw.base)
    dims = ("eta_a", "eta_f", "mu_g")
    coords = {
        "eta_a": ("eta_a", np.array(sw.eta_a), {"units": "1", "long_name": "aggregation number"}),
        "eta_f": ("eta_f", np.array(sw.eta_f), {"units": "1",
                                                "long_name": "fragmentation number"}),
        "mu_g": ("mu_g", np.array(sw.mu_g), {"units": "1", "long_name": "ground friction"}),
        "height": ("height", y, {"units": "m", "positive": "up",
                                 "long_name": "height above the ground-disk centres"}),
    }
    data = {name: (dims + ("height",), np.full(shape + (y.size,), np.nan),
                   {"units": u, "long_name": ln}) for name, (u, ln) in PROFILE_VARS.items()}
    for name, (u, ln, dt, fill) in SCALARS.items():
        data[name] = (dims, np.full(shape, fill, dtype=dt), {"units": u, "long_name": ln})
    data["status"] = (dims, np.full(shape, "pending", dtype=object),
                      {"long_name": "member status: pending | complete | not-steady | failed: ..."})
    b = sw.base
    attrs = {
        "title": "snowjax sweep", "Conventions": "CF-1.10", "snowjax_version": __version__,
        "history": f"{_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}: "
                   f"snowjax sweep (snowjax {__version__})",
        "snowjax_sweep": sw.key(), "snowjax_spec": spec_to_json(b), "rule": b.rule,
        "width": float(b.width), "sigma_ref_Pa": float(sigma_ref), "seed": int(b.seed),
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _fill(ds: xr.Dataset, ix, res: dict) -> None:
    from .io import PROFILE_VARS

    ds["status"].values[ix] = res["status"]
    ds["error_code"].values[ix] = res["error_code"]
    ds["steps"].values[ix] = res["steps"]
    ds["steady_time"].values[ix] = res["steady_time"]
    ke, vmean, _, bonds, _ = res["final"]
    ds["final_kinetic_energy"].values[ix] = ke
    ds["final_mean_velocity"].values[ix] = vmean
    ds["final_bond_count"].values[ix] = bonds
    prof = res.get("profiles")
    if prof is not None:
        ny = min(ds.sizes["height"], len(prof.height))
        for name in PROFILE_VARS:
            if hasattr(prof, name):
                ds[name].values[ix + (slice(0, ny),)] = np.asarray(getattr(prof, name))[:ny]
        ds["flow_height"].values[ix] = prof.flow_height


def sweep_to_dataset(ds: xr.Dataset) -> xr.Dataset:
    """The Dataset with ``status`` as fixed-width strings (netCDF-safe)."""
    out = ds.copy()
    out["status"] = out["status"].astype(str)
    return out


def _read_existing(path: Path, sw: SweepSpec):
    from .io import read_dataset

    ds = read_dataset(path)
    if ds.attrs.get("snowjax_sweep") != sw.key():
        raise ValueError(f"{path} holds a different sweep (grids or shared spec differ); "
                         "use another --out or delete it")
    ds["status"] = ds["status"].astype(object)
    return ds


def run_sweep(sw: SweepSpec, out=None, column: Column | None = None, devices=None,
              progress: bool = False, max_batches: int | None = None) -> xr.Dataset:
    """Run every pending member of ``sw``; with ``out`` the file is rewritten after each batch
    and an existing file of the same sweep is resumed. ``max_batches`` stops early (tests)."""
    from .io import write_dataset

    base = sw.base
    if column is None:
        column = build_column(base.config, base.seed)
    engine = BatchEngine(column, base, devices=devices)
    out = Path(out) if out is not None else None
    ds = _read_existing(out, sw) if out is not None and out.exists() else None
    if ds is None:
        ds = empty_dataset(sw, engine.sigma_ref)
    todo = [ix for ix in sw.members() if str(ds["status"].values[ix]) not in DONE
            and not str(ds["status"].values[ix]).startswith("failed")]
    ndev = len(engine.devices)
    batch = int(sw.batch_size)
    if ndev > 1:
        batch = int(math.ceil(batch / ndev) * ndev)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(sw.members()), initial=len(sw.members()) - len(todo),
                   unit="member", desc="sweep")
    done_batches = 0
    wall0 = _time.perf_counter()
    try:
        for k in range(0, len(todo), batch):
            if max_batches is not None and done_batches >= max_batches:
                break
            members = todo[k:k + batch]
            live = len(members)
            padded = members + [members[-1]] * (batch - live)
            g = np.array([[sw.eta_a[a], sw.eta_f[f], sw.mu_g[m]] for a, f, m in padded])
            params = engine.params(g[:, 0], g[:, 1], g[:, 2])

            def tick(t, bar=bar, label=f"batch {k // batch + 1}"):
                if bar is not None:
                    bar.set_postfix_str(f"{label}: t={t:.2f} s")

            results = run_batch(engine, params, live, progress=tick)
            for ix, res in zip(members, results, strict=True):
                _fill(ds, ix, res)
            ds.attrs["wall_time_s"] = float(ds.attrs.get("wall_time_s", 0.0)) + (
                _time.perf_counter() - wall0)
            wall0 = _time.perf_counter()
            ds.attrs["neighbor_reallocations"] = int(engine.reallocations)
            if out is not None:
                write_dataset(sweep_to_dataset(ds), out)
            done_batches += 1
            if bar is not None:
                bar.update(live)
    finally:
        if bar is not None:
            bar.close()
    return sweep_to_dataset(ds)
