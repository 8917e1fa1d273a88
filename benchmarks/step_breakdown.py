"""Where a step's time goes: each piece of the step compiled and timed on its own.

    python benchmarks/step_breakdown.py [--repeats 50]

Full-size scenario 1 column (packed, 0.2 s of flow first), fp32. Pieces: the forces of the
contact table (gathers, pair law, owner and reverse shares) and the neighbour criterion, each
inside a 100-step loop; a table build, a history remap and a whole rebuild (each one call,
including one dispatch of ~10 us); and a whole step inside a 100-step loop. Medians. Last line:
one JSON object.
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

    from snowjax.step import _table_forces
    from snowjax.table import remap_table_history

    def loop(body, n=100):
        return jax.jit(lambda s: jax.lax.fori_loop(0, n, lambda k, s: body(s), s))

    def forces_body(s):
        f, t, res = _table_forces(s, s.neighbors.nbr, sim.builder.n_rows, system, p, cfg, rule,
                                  sp.wrap, s.step)
        v = s.velocity.at[: f.shape[0]].add(1e-12 * f)
        return s._replace(velocity=v, history=res.history)

    def crit_body(s):
        c = sim.builder.criterion(s.displacement, s.band)
        return s._replace(displacement=s.displacement * (1.0 + 1e-9 * c))

    build = jax.jit(lambda s: sim.builder.rebuild(s.position, s.neighbors))
    remap = jax.jit(lambda s, t: remap_table_history(s.neighbors, s.history, t))
    rebuild = jax.jit(sim.rebuild_fn)
    steps = loop(lambda s: sim.step_fn(s, p))
    table = build(st)
    n_pairs = int(jnp.sum(st.pairs[0] < st.position.shape[0]))
    out = {
        "row_capacity": st.neighbors.row_capacity,
        "reverse_capacity": st.neighbors.reverse_capacity,
        "pair_slots": int(st.neighbors.nbr.size),
        "listed_pairs": n_pairs,
        "touching_pairs": int(jnp.sum(st.pair_history.shear != 0)),
        "us_table_forces_in_loop": median_us(loop(forces_body), (st,), max(3, a.repeats // 10),
                                             per=100),
        "us_criterion_in_loop": median_us(loop(crit_body), (st,), max(3, a.repeats // 10),
                                          per=100),
        "us_build": median_us(build, (st,), max(5, a.repeats // 5)),
        "us_remap": median_us(remap, (st, table), max(5, a.repeats // 5)),
        "us_rebuild": median_us(rebuild, (st,), max(5, a.repeats // 5)),
        "us_step_in_loop": median_us(steps, (st,), max(3, a.repeats // 10), per=100),
    }
    for k, v in out.items():
        print(f"{k}: {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
