"""Where a step's time goes: each piece of the step compiled and timed on its own.

    python benchmarks/step_breakdown.py [--repeats 50]

Full-size scenario 1 column (packed, 0.2 s of flow first), fp32. Pieces: the pair law over all
pair slots, the scatter-add of forces and torques, the neighbour criterion, a forced neighbour
rebuild with history remap, and a whole step inside a 100-step loop. Each number is the median
per call (includes one dispatch, ~10-15 us, except the in-loop step). Last line: one JSON object.
"""

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


def median_us(f, args, repeats, per=1):
    jax.block_until_ready(f(*args))
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        runs.append((time.perf_counter() - t0) / per * 1e6)
    return round(statistics.median(runs), 1)


def main():
    from snowjax.forces import pair_interactions
    from snowjax.neighbors import displacement_criterion
    from snowjax.params import Config
    from snowjax.rollout import Runner
    from snowjax.rules import make_rule
    from snowjax.run import RunSpec, make_params
    from snowjax.scenarios import get_scenario
    from snowjax.setup import build_column, initial_velocity
    from snowjax.space import strip
    from snowjax.step import simulator

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=50)
    a = ap.parse_args()
    sc = get_scenario(1)
    cfg = Config()
    spec = RunSpec(eta_a=sc.eta_a, eta_f=sc.eta_f, ground_friction=sc.ground_friction,
                   start=sc.start, config=cfg)
    col = build_column(cfg, 0)
    system = col.system
    p, _ = make_params(spec, float(jnp.sum(jnp.where(system.mobile, system.mass, 0.0))))
    p = p.astype(jnp.float32)
    rule = make_rule("exact")
    sim = simulator(system, cfg, rule)
    st = sim.init_fn(col.position, initial_velocity(col.position, np.asarray(system.mobile),
                                                    sc.start, cfg))
    runner = Runner(sim, p, st, chunk_steps=1000)
    runner.run_chunk()
    runner.run_chunk()
    st = runner.state
    sp = strip(cfg.length)

    forces = jax.jit(lambda s: pair_interactions(
        s.position, s.velocity, s.angular_velocity, s.history, s.neighbors.idx, system, p, cfg,
        rule, sp.displacement).force)
    F = forces(st)

    @jax.jit
    def scatter(s, F):
        i, j = s.neighbors.idx
        n = s.position.shape[0]
        idx = jnp.concatenate([i, j])
        return jnp.zeros((n + 1, 2), F.dtype).at[idx].add(jnp.concatenate([F, -F]))

    crit = jax.jit(lambda s: displacement_criterion(s.displacement, s.band, system.mobile,
                                                    sim.builder.n_bands))
    rebuild = jax.jit(sim.rebuild_fn)
    steps = jax.jit(lambda s: jax.lax.fori_loop(0, 100, lambda k, s: sim.step_fn(s, p), s))
    out = {
        "pair_slots": int(st.neighbors.idx.shape[1]),
        "us_pair_law": median_us(forces, (st,), a.repeats),
        "us_scatter": median_us(scatter, (st, F), a.repeats),
        "us_criterion": median_us(crit, (st,), a.repeats),
        "us_rebuild": median_us(rebuild, (st,), max(5, a.repeats // 5)),
        "us_step_in_loop": median_us(steps, (st,), max(3, a.repeats // 10), per=100),
    }
    for k, v in out.items():
        print(f"{k}: {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
