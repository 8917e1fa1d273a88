"""Session 38: which way the packing term's single members run fastest on 2 CPU devices.

The quick tail's best point (3.49, 0.0581, 0.368) runs on packings 0-3 from their shipped
flows, three ways, twice each (the first pass compiles or loads the programs):

- "padded": session 37's way: each packing a batch of one on both devices, so the rollout
  pads it with a second member on the other device;
- "threads": one thread per device, each running its packings as batches of one;
- "one device": each packing a batch of one on device 0, one after another (session 38's
  ``inversion.packings.packing_profiles``).

After a first pass that loads the programs, ``--rounds`` rounds (default 3) run the three
ways interleaved, each round in another order, and the medians are printed: this machine's
speed drifts over minutes. A batch of the fit's 8 members runs both ways too (``--batch``):
2 devices against 1.

Usage: python docs/perf/2026-12-25s38_packing_devices.py SPINUP AVERAGE [--rounds N] [--batch]
(the numbers in 2026-12-25s38_packing_devices.log: 3 1 --rounds 3, and 3 1 --batch).
"""

import dataclasses
import os
import sys
import threading
import time

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"

import jax  # noqa: E402
import numpy as np  # noqa: E402

from inversion.coordinates import to_unconstrained  # noqa: E402
from inversion.fit import Evaluator  # noqa: E402
from inversion.profiles import load_default  # noqa: E402
from inversion.quick_start import quick_initial  # noqa: E402
from snowjax.cli import fit_settings  # noqa: E402
from snowjax.setup import column_from_state  # noqa: E402

base, spec = fit_settings(True, "tail")
spec = dataclasses.replace(spec, spinup=float(sys.argv[1]), average=float(sys.argv[2]))
starts = {p: quick_initial("tail", p) for p in (0, *spec.packings)}
u = to_unconstrained(np.array([3.49, 0.0581, 0.368]))
profile = load_default("tail")


def member(p, devices):
    ws = starts[p]
    e = Evaluator(profile, dataclasses.replace(base, seed=p), spec,
                  column=column_from_state(base.config, ws, p), devices=devices)
    return float(e(u[None], e.warm_states(ws, 1), spec.spinup)[0][0])


def padded():
    return [member(p, None) for p in starts]


def one_device():
    return [member(p, jax.devices()[:1]) for p in starts]


def threads():
    out = {}

    def work(ps, d):
        with jax.default_device(d):
            for p in ps:
                out[p] = member(p, [d])

    ps = list(starts)
    ts = [threading.Thread(target=work, args=(ps[k::2], d))
          for k, d in enumerate(jax.devices())]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    return [out[p] for p in ps]


if "--batch" in sys.argv:
    rng = np.random.default_rng(0)
    us = u[None] + 0.1 * rng.standard_normal((8, 3))
    col = column_from_state(base.config, starts[0], 0)
    for name, dev in (("2 devices", None), ("1 device", jax.devices()[:1])):
        ev = Evaluator(profile, base, spec, column=col, devices=dev)
        for rep in range(2):
            t = time.perf_counter()
            loss = ev(us, ev.warm_states(starts[0], 8), spec.spinup)[0]
            print(f"batch of 8, {name}, pass {rep}: {time.perf_counter() - t:.1f} s",
                  np.round(loss, 3), flush=True)
else:  # a first pass loads the programs; then ROUNDS rounds, the three ways interleaved
    ways = (("padded", padded), ("threads", threads), ("one device", one_device))
    for _, f in ways:
        f()
    rounds = int(sys.argv[sys.argv.index("--rounds") + 1]) if "--rounds" in sys.argv else 3
    walls = {name: [] for name, _ in ways}
    for r in range(rounds):
        for name, f in ways[r % 3:] + ways[:r % 3]:
            t = time.perf_counter()
            loss = f()
            walls[name].append(time.perf_counter() - t)
            print(f"round {r}, {name}: {walls[name][-1]:.1f} s, chi2 by packing",
                  np.round(loss, 4), flush=True)
    print("median wall: " + ", ".join(f"{k} {np.median(v):.1f} s" for k, v in walls.items()))
