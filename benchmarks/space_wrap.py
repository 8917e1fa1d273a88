"""Periodic wrap of 6000 pair displacements: jax-md's ``jnp.mod`` form against ``round``.

    python benchmarks/space_wrap.py [--pairs 6000] [--repeats 5]

Each variant runs 1000 times inside one compiled ``fori_loop`` (no dispatch overhead); the
median over ``--repeats`` is printed per call. The last line is one JSON object.
"""

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp

from snowjax.space import strip


def time_variant(wrap, x, repeats):
    f = jax.jit(lambda c: jax.lax.fori_loop(0, 1000, lambda k, c: wrap(c) * 0.999 + 1e-3, c))
    f(x).block_until_ready()
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(x).block_until_ready()
        runs.append((time.perf_counter() - t0) / 1000 * 1e6)
    return statistics.median(runs)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=6000)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    length = 3.2
    x = jnp.linspace(-3.0, 3.0, a.pairs, dtype=jnp.float32)
    zeros = jnp.zeros_like(x)
    variants = {}
    for name, flag in (("jax_md_mod", True), ("round", False)):
        disp = strip(length, use_jax_md_wrap=flag).displacement
        variants[name] = time_variant(
            lambda c, disp=disp: disp(jnp.stack([c, zeros], -1), jnp.zeros((a.pairs, 2)))[:, 0],
            x, a.repeats)
        print(f"{name}: {variants[name]:.2f} us per {a.pairs} displacements")
    print(json.dumps({"pairs": a.pairs, "us_jax_md_mod": round(variants["jax_md_mod"], 2),
                      "us_round": round(variants["round"], 2),
                      "ratio": round(variants["jax_md_mod"] / variants["round"], 1)}))


if __name__ == "__main__":
    main()
