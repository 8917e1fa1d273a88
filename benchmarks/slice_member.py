"""One member of a fit, run alone from a warm state until it fails: when, and which pair.

    python benchmarks/slice_member.py FIT.nc --warm-from WARM.nc [--mode 2] [--offset -3.34]
        [--seconds 35] [--rule exact] [--set dt=5e-5 ...]

The member is the fit's best iterate u* (its best start's iterate of ``best_iteration``) moved
``--offset`` u along Fisher eigen-direction ``--mode`` (the file's ``fisher_eigenvectors``), as
the fit's direction slices place their members. It runs with the fit's base run (the file's
``snowjax_spec``: rule, width, column) from the final state of WARM.nc, in chunks of 1000 steps
(:meth:`snowjax.engine.BatchEngine.run_chunk`, which reallocates a table that overflows), for
at most ``--seconds`` of flow. If a chunk sets an error bit, the chunk is replayed step by
step to the failing step, and the pairs that explain the error are printed: for ``BOND_LOST``
the bonded pairs missing from the rebuilt table (bond state, gap, stored loads), for
``OVERLAP`` the pairs with the largest overlap ratio, with their normal approach speed in the
step before. ``--rule`` and ``--set KEY=VALUE`` (a Config field, as ``snowjax reproduce
--set``) change the member's run, to tell a time-step effect from the model's own. Ends with
one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np


def _pairs(table, n):
    """(slot, row, neighbour) of every listed slot of one member's contact table (host)."""
    nbr = np.asarray(table.nbr)
    k, i = np.nonzero(nbr < n)
    return k, i, nbr[k, i]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fit")
    ap.add_argument("--warm-from", required=True)
    ap.add_argument("--mode", type=int, default=2)
    ap.add_argument("--offset", type=float, default=0.0)
    ap.add_argument("--seconds", type=float, default=35.0)
    ap.add_argument("--rule", choices=("exact", "smooth"), default=None,
                    help="the bond rule (default: the fit's)")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                    help="a Config field for the member's run (repeatable), e.g. dt=5e-5")
    a = ap.parse_args(argv)
    if not a.seconds > 0:
        ap.error(f"--seconds must be > 0, got {a.seconds}")
    from snowjax.readings import parse_settings

    try:
        cfg_changes, par_changes = parse_settings(a.settings)
    except ValueError as e:
        ap.error(str(e))
    if par_changes:
        ap.error(f"--set takes Config fields here, not params.*: {sorted(par_changes)}")
    import jax

    if cfg_changes.get("dtype") == "float64":
        jax.config.update("jax_enable_x64", True)  # before any JAX array

    import xarray as xr

    from inversion.coordinates import to_physical
    from snowjax.engine import engine_for
    from snowjax.io import read_result, spec_from_json, warm_start_from_dataset
    from snowjax.state import ErrorCode, describe_error

    with xr.open_dataset(a.fit) as ds:
        spec = spec_from_json(ds.attrs["snowjax_spec"])
        fit_spec = json.loads(ds.attrs["snowjax_fit"])
        v = ds["fisher_eigenvectors"].values
        if not 0 <= a.mode < v.shape[1]:
            ap.error(f"--mode must be in 0..{v.shape[1] - 1}, got {a.mode}")
        u = (ds["u"].values[int(ds.attrs["best_iteration"]), int(ds.attrs["best_start"])]
             + a.offset * v[:, a.mode])
    theta = to_physical(u[None], tuple(fit_spec["mu_bounds"]))[0]
    try:
        spec = dataclasses.replace(spec, rule=a.rule or spec.rule,
                                   config=spec.config.replace(**cfg_changes))
    except (TypeError, ValueError) as e:
        ap.error(f"--set: {e}")
    if cfg_changes:
        print(f"config changed: {cfg_changes}", flush=True)
    print(f"member: eta_a {theta[0]:.4g}, eta_f {theta[1]:.4g}, mu_g {theta[2]:.4g} "
          f"({spec.rule} rule, width {spec.width:g})", flush=True)
    eng = engine_for(spec)
    ws = warm_start_from_dataset(read_result(a.warm_from, attrs=()), a.warm_from)
    st = eng.adopt([eng.warm_state(ws)])
    p = eng.params(theta[0:1], theta[1:2], theta[2:3])
    chunk, n_chunks = 1000, int(np.ceil(a.seconds / (1000 * eng.config.dt)))
    t0, record = time.perf_counter(), {"eta": [float(x) for x in theta], "error": 0}
    for _ in range(n_chunks):
        prev = st
        st, _ = eng.run_chunk(st, p, chunk)
        if int(np.asarray(st.error)[0]):
            break
    err = int(np.asarray(st.error)[0])
    record.update(flow_s=round(float(np.asarray(st.time)[0] - ws.time), 4),
                  wall_s=round(time.perf_counter() - t0, 1))
    if not err:
        print(f"no error in {record['flow_s']} s of flow")
        print(json.dumps(record))
        return
    s = prev
    while True:  # to the failing step (run_chunk reallocates a table that overflows)
        new, _ = eng.run_chunk(s, p, 1)
        if int(np.asarray(new.error)[0]):
            break
        s = new
    new, _ = eng._chunk_fn(1, 1, guard=False)(s, p)  # the failing step's own state
    one = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), s)
    fail = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), new)
    n = eng.system.radius.shape[0]
    rad, mobile = np.asarray(eng.system.radius), np.asarray(eng.system.mobile)
    length = eng.config.length

    def separation(pos, i, j):  # pos[i] - pos[j], periodic in x
        d = pos[i] - pos[j]
        d[..., 0] -= length * np.round(d[..., 0] / length)
        return d

    def gap(pos, i, j):
        d = separation(pos, i, j)
        return np.hypot(d[..., 0], d[..., 1]) - rad[i] - rad[j]

    record.update(error=int(np.asarray(new.error)[0]), time_s=float(fail.time),
                  dt=float(eng.config.dt), rule=spec.rule)
    print(f"error {record['error']} ({describe_error(record['error'])}) at t = "
          f"{record['time_s']:.4f} s, {record['time_s'] - ws.time:.4f} s after the warm start")
    found = []
    h = one.history
    if record["error"] & ErrorCode.BOND_LOST:  # the bonded pairs the cell search misses
        dev = jax.tree_util.tree_map(lambda x: x[0], s)
        rebuilt = jax.tree_util.tree_map(np.asarray, eng.sim.builder.rebuild(
            dev.position, dev.neighbors))
        listed = {(min(i, j), max(i, j)) for k, i, j in zip(*_pairs(rebuilt, n), strict=True)}
        for k, i, j in zip(*_pairs(one.neighbors, n), strict=True):
            if h.bond[k, i] > 0 and (min(i, j), max(i, j)) not in listed:
                found.append(dict(pair=[int(i), int(j)], bond=float(h.bond[k, i]),
                                  gap_m=float(gap(one.position, i, j)),
                                  bond_normal_N=float(h.bond_normal[k, i]),
                                  bond_moment_Nm=float(h.bond_moment[k, i])))
    if record["error"] & ErrorCode.OVERLAP:
        k, i, j = _pairs(fail.neighbors, n)
        ratio = -gap(fail.position, i, j) / np.minimum(rad[i], rad[j])
        for m in np.argsort(ratio)[::-1][:3]:
            ii, jj = int(i[m]), int(j[m])
            d = separation(one.position, ii, jj)
            # the speed at which the pair closed in the step before (> 0: approaching)
            v_close = -float(np.dot(one.velocity[ii] - one.velocity[jj], d) / np.hypot(*d))
            found.append(dict(pair=[ii, jj], overlap_ratio=float(ratio[m]),
                              bond=float(fail.history.bond[k[m], i[m]]),
                              bond_normal_N=float(fail.history.bond_normal[k[m], i[m]]),
                              closing_m_s=v_close,
                              mobile=[bool(mobile[ii]), bool(mobile[jj])]))
    for f in found:
        print("  " + ", ".join(f"{key} {val}" for key, val in f.items()))
    record["pairs"] = found
    print(json.dumps(record))


if __name__ == "__main__":
    main()
