"""Session 40: AD against central differences at relative steps 1e-4 .. 1e-9 (scenario S, mu_g, after
each n of N1,N2,.. steps; the column and spin-up of benchmarks/gradient_horizon.py).

    python docs/perf/2026-12-25s40_fd_steps.py 7 smooth_w0.2,smooth_w0.05,exact 320,640,1280,2560
"""
import sys, json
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
scen = int(sys.argv[1]); rules = sys.argv[2].split(","); ns = [int(x) for x in sys.argv[3].split(",")]
sc = get_scenario(scen)
cfg = Config(length=0.96, height=0.8, dtype="float64")
col = build_column(cfg, 0); system = col.system
mass = jnp.where(system.mobile, system.mass, 0.0)
theta0 = jnp.asarray([sc.eta_a, sc.eta_f, sc.ground_friction], jnp.float64)
direction = jnp.zeros(3).at[2].set(1.0)
for name in rules:
    rule, width = ("exact", 0.05) if name == "exact" else ("smooth", float(name[len("smooth_w"):]))
    spec = RunSpec(config=cfg, rule=rule, width=width, start=sc.start)
    eng = BatchEngine(col, spec, devices=jax.devices()[:1])
    sim = simulator(system, cfg, eng.rule)
    params = lambda th: member_params(spec.params.astype(jnp.float64), th[0], th[1], th[2], eng.sigma_ref, cfg.r_mean)
    p0 = params(theta0)
    start = jax.jit(lambda s: jax.lax.fori_loop(0, 5000, lambda _, s: sim.step_fn(s, p0), s))(eng.start)
    def velocity(th, n):
        p = params(th)
        s = jax.lax.fori_loop(0, n, lambda _, s: sim.step_fn(s, p), start)
        return jnp.sum(mass * s.velocity[:, 0]) / jnp.sum(mass)
    value = jax.jit(velocity)
    tangent = jax.jit(lambda t, n: jax.jvp(lambda x: velocity(x, n), (t,), (direction,))[1])
    for n in ns:
        ad = float(tangent(theta0, n))
        fds = {}
        for rel in (1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9):
            h = rel * float(theta0[2])
            fds[rel] = (float(value(theta0 + h * direction, n)) - float(value(theta0 - h * direction, n))) / (2 * h)
        print(name, n, "AD %.6g" % ad, " ".join("h%.0e: %.6g" % (k, v) for k, v in fds.items()), flush=True)
