"""How many steps does automatic differentiation through the flow agree with finite differences?

    python benchmarks/gradient_horizon.py [--scenario 1] [--parameter mu_g]
        [--rules exact,smooth_w0.2,smooth_w0.05] [--max-steps 5120] [--length 0.96 --height 0.8]
        [--fd-steps 1e-5,1e-6,1e-7,1e-8,1e-9]

A packed column (seed 0, fp64) at the scenario's (eta_a, eta_f, mu_g) and start, flowed for
``--spinup`` s with each rule; then the mean downslope velocity after n more steps, for n on a
doubling grid from 10 to ``--max-steps``. At each n: the forward-mode derivative (``jax.jvp``,
the same number ``jax.grad`` gives, memory flat in n) against central finite differences of the
same simulation, one per relative step of ``--fd-steps``. A point agrees when, for two
neighbouring steps, both differences equal the derivative within 10 % (or within their
round-off, 64 eps |u| / h, where the derivative itself is ~0): a converged difference that the
derivative matches. A kink of the flow within one step (a contact or a bond event between
theta - h and theta + h) spoils that step's difference, not a smaller one's; with a single
step (``--fd-steps 1e-6``, the measure of 2026-12-18) a point agrees when that difference does.
The horizon is the largest n up to which every grid point agrees. One JSON line per (rule, n),
then the summary line::

    {"horizon_steps": {"exact": N, "smooth_w0.05": N, ...}, "parameter": "mu_g", "system": "...",
     "fd_steps": [...], ...}

Results and their reading: docs/RESULTS.md, "Gradient horizon".
"""

from __future__ import annotations

import argparse
import json
import time

PARAMETERS = ("eta_a", "eta_f", "mu_g")


def rule_of(name: str) -> tuple[str, float]:
    """("exact", 0) or ("smooth", w) from "exact" / "smooth_w0.05"."""
    if name == "exact":
        return "exact", 0.0
    if name.startswith("smooth_w"):
        return "smooth", float(name[len("smooth_w"):])
    raise SystemExit(f"unknown rule {name!r}; use exact or smooth_w<width>, e.g. smooth_w0.05")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=int, default=1)
    ap.add_argument("--parameter", default="mu_g", choices=PARAMETERS)
    ap.add_argument("--rules", default="exact,smooth_w0.2,smooth_w0.1,smooth_w0.05")
    ap.add_argument("--max-steps", type=int, default=5120)
    ap.add_argument("--length", type=float, default=0.96)
    ap.add_argument("--height", type=float, default=0.8)
    ap.add_argument("--spinup", type=float, default=0.5, help="s of flow before the horizons")
    ap.add_argument("--tolerance", type=float, default=0.1)
    ap.add_argument("--fd-steps", default="1e-5,1e-6,1e-7,1e-8,1e-9",
                    help="relative steps of the central differences, largest first")
    a = ap.parse_args(argv)
    try:
        steps = sorted((float(x) for x in a.fd_steps.split(",")), reverse=True)
    except ValueError:
        raise SystemExit(f"--fd-steps: comma-separated relative steps, e.g. 1e-6,1e-7; got "
                         f"{a.fd_steps!r}") from None
    if not steps or min(steps) <= 0 or max(steps) >= 1:
        raise SystemExit(f"--fd-steps: relative steps in (0, 1), got {a.fd_steps!r}")
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from snowjax.engine import BatchEngine, member_params
    from snowjax.params import Config
    from snowjax.run import RunSpec
    from snowjax.scenarios import get_scenario
    from snowjax.setup import build_column
    from snowjax.step import simulator

    sc = get_scenario(a.scenario)
    cfg = Config(length=a.length, height=a.height, dtype="float64")
    col = build_column(cfg, 0)
    system = col.system
    mass = jnp.where(system.mobile, system.mass, 0.0)
    theta0 = jnp.asarray([sc.eta_a, sc.eta_f, sc.ground_friction], jnp.float64)
    k = PARAMETERS.index(a.parameter)
    direction = jnp.zeros(3, jnp.float64).at[k].set(1.0)
    hs = [rel * float(theta0[k]) for rel in steps]
    label = (f"packed column {a.length} x {a.height} m, {col.n_mobile} disks, fp64, scenario "
             f"{a.scenario} (eta_a, eta_f, mu_g) = ({sc.eta_a}, {sc.eta_f}, "
             f"{sc.ground_friction}), {a.spinup} s of flow first")
    grid = []
    n = 10
    while n <= a.max_steps:
        grid.append(n)
        n *= 2
    horizons = {}
    for name in a.rules.split(","):
        rule, width = rule_of(name)
        spec = RunSpec(config=cfg, rule=rule, width=width or 0.05, start=sc.start)
        eng = BatchEngine(col, spec, devices=jax.devices()[:1])
        sim = simulator(system, cfg, eng.rule)

        def params(theta, spec=spec, eng=eng):
            return member_params(spec.params.astype(jnp.float64), theta[0], theta[1], theta[2],
                                 eng.sigma_ref, cfg.r_mean)

        spin = int(round(a.spinup / cfg.dt))
        p0 = params(theta0)
        start = jax.jit(lambda s, sim=sim, p0=p0, spin=spin: jax.lax.fori_loop(
            0, spin, lambda _, s: sim.step_fn(s, p0), s))(eng.start)

        def velocity(theta, n, sim=sim, start=start, params=params):
            p = params(theta)
            s = jax.lax.fori_loop(0, n, lambda _, s: sim.step_fn(s, p), start)
            return jnp.sum(mass * s.velocity[:, 0]) / jnp.sum(mass), s.error

        value = jax.jit(velocity)  # n traced: a while loop, one compile
        tangent = jax.jit(lambda t, n, velocity=velocity: jax.jvp(
            lambda x: velocity(x, n)[0], (t,), (direction,))[1])
        tangent(theta0, 1), value(theta0, 1)  # compile once
        horizon, broken = 0, False
        for n in grid:
            t0 = time.perf_counter()
            ad = float(tangent(theta0, n))
            wall = time.perf_counter() - t0
            fds, agree, floors, clean = [], [], [], True
            for h in hs:
                (vp, ep), (vm, em) = (value(theta0 + h * direction, n),
                                      value(theta0 - h * direction, n))
                fd = (float(vp) - float(vm)) / (2 * h)
                # below this the difference is round-off of the two velocities, not disagreement
                floor = 64 * np.finfo(np.float64).eps * max(abs(float(vp)), abs(float(vm))) / h
                fds.append(fd)
                floors.append(floor)
                agree.append(abs(ad - fd) <= max(a.tolerance * abs(fd), floor))
                clean = clean and int(ep) == 0 and int(em) == 0
            pairs = [i for i in range(len(hs) - 1) if agree[i] and agree[i + 1]]
            ok = clean and (agree[0] if len(hs) == 1 else bool(pairs))
            best = pairs[0] if pairs else int(np.argmin([abs(ad - f) for f in fds]))
            fd, floor = fds[best], floors[best]
            err = abs(ad - fd) / max(abs(fd), 1e-300)
            broken = broken or not ok
            if not broken:
                horizon = n
            print(json.dumps({"rule": name, "steps": n, "ad": ad, "fd": fd, "rel_err": err,
                              "fd_step": steps[best], "agrees": ok,
                              "fd_by_step": dict(zip(map(str, steps), fds, strict=True)),
                              "velocity": float(vp), "round_off": floor,
                              "jvp_wall_s": round(wall, 2), "parameter": a.parameter}),
                  flush=True)
        horizons[name] = horizon
    print(json.dumps({"horizon_steps": horizons, "parameter": a.parameter, "system": label,
                      "max_steps": a.max_steps, "tolerance": a.tolerance, "fd_steps": steps}))


if __name__ == "__main__":
    main()
