"""How long does backpropagation through the flow stay meaningful? jax.grad of the mean
downslope velocity after a horizon T, against central finite differences with a small step
(the same trajectory's derivative) and with larger steps (the slope of the objective smoothed
over the parameter scale that matters for a fit).

    python benchmarks/gradient_horizon.py [--length 0.96 --height 0.8] [--horizons 0.01,...]
        [--rule smooth|exact] [--width 0.05] [--dp-mode 2]

Set-up: a packed column (build_column, seed 0), smooth rule w = 0.05, fp64, (eta_a, eta_f,
mu_g) = (1, 1, 0.5), started at V_ini = 1 m/s and flowed for --spinup s; then T more seconds,
differentiated with respect to mu_g (scan with jax.checkpoint per step: memory ~ one state per
step of the horizon plus one step's intermediates). Prints one JSON line per horizon with the AD
gradient, finite differences at relative steps 1e-6 (tangent), 1e-2 and 1e-1 (smoothed), and
|AD - FD| / |FD|.
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--length", type=float, default=0.96)
    ap.add_argument("--height", type=float, default=0.8)
    ap.add_argument("--spinup", type=float, default=0.5)
    ap.add_argument("--horizons", default="0.01,0.03,0.1,0.3,1.0",
                    help="seconds; 0.0001,0.001,0.003 = 1, 10, 30 steps")
    ap.add_argument("--rule", default="smooth", choices=["smooth", "exact"])
    ap.add_argument("--width", type=float, default=0.05)
    ap.add_argument("--dp-mode", type=int, default=2)
    a = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from snowjax.params import Config
    from snowjax.run import RunSpec
    from snowjax.setup import Start, build_column
    from snowjax.step import simulator
    from snowjax.sweep import BatchEngine, member_params

    cfg = Config(length=a.length, height=a.height, dtype="float64", dp_mode=a.dp_mode)
    spec = RunSpec(config=cfg, rule=a.rule, width=a.width, start=Start(v_ini=1.0))
    col = build_column(cfg, 0)
    eng = BatchEngine(col, spec, devices=jax.devices()[:1])
    sim = simulator(col.system, cfg, eng.rule)
    system = col.system
    p0 = member_params(spec.params.astype(jnp.float64), 1.0, 1.0, 0.5, eng.sigma_ref, cfg.r_mean)
    n_spin = int(round(a.spinup / cfg.dt))
    st = jax.jit(lambda s: jax.lax.fori_loop(0, n_spin, lambda k, s: sim.step_fn(s, p0), s))(
        eng.start)
    m = jnp.where(system.mobile, system.mass, 0.0)

    def make(n_steps):
        def obs(mu_g):
            p = member_params(spec.params.astype(jnp.float64), 1.0, 1.0, mu_g, eng.sigma_ref,
                              cfg.r_mean)
            body = jax.checkpoint(lambda s, _: (sim.step_fn(s, p), None))
            s, _ = jax.lax.scan(body, st, None, length=n_steps)
            return jnp.sum(m * s.velocity[:, 0]) / jnp.sum(m)

        return jax.jit(obs), jax.jit(jax.grad(obs))

    for t in (float(x) for x in a.horizons.split(",")):
        n = int(round(t / cfg.dt))
        f, g = make(n)
        t0 = time.perf_counter()
        ad = float(g(0.5))
        wall = time.perf_counter() - t0
        fd = {}
        for rel in (1e-6, 1e-2, 1e-1):
            h = 0.5 * rel
            fd[str(rel)] = (float(f(0.5 + h)) - float(f(0.5 - h))) / (2 * h)
        line = {"horizon_s": t, "steps": n, "ad": ad, "fd": fd,
                "rel_err_vs_tangent_fd": abs(ad - fd["1e-06"]) / max(abs(fd["1e-06"]), 1e-30),
                "rel_err_vs_smoothed_fd_0.1": abs(ad - fd["0.1"]) / max(abs(fd["0.1"]), 1e-30),
                "grad_wall_s": round(wall, 1), "particles": int(col.n_mobile),
                "rule": a.rule, "width": a.width, "dp_mode": a.dp_mode}
        print(json.dumps(line), flush=True)
    del np


if __name__ == "__main__":
    main()
