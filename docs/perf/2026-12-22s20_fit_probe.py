"""Probe: where a full-size fit iteration's time goes, piece by piece (issue 13, session 20).

Runs the fit's own engine (smooth rule, w = 0.05, full-size column) from a steady warm start,
and times, in one process: the batched chunk of 1000 steps (with its rebuild count), one
member's rebuild alone, the snapshots, and the coarse-graining of an average's frames.

    python docs/perf/2026-12-22s20_fit_probe.py out/reproduce_s1/scenario_1.nc --batch 4 \
        --chunks 5 [--devices 2] [--rule exact] [--skin 0.036]

Session 29 added the members' parameters (centres of a 30 % lognormal spread in eta, +- 0.03
in mu_g; the defaults are session 20's front-like values) and ``--frames 0`` (stepping only),
e.g. the tail fit's flow::

    python docs/perf/2026-12-22s20_fit_probe.py out/reproduce_s1/scenario_7.nc --batch 8 \
        --devices 2 --chunks 4 --eta-a 10 --eta-f 0.1 --mu-g 0.35 --frames 0
"""

import argparse
import dataclasses
import os
import sys
import time

ap = argparse.ArgumentParser()
ap.add_argument("warm")
ap.add_argument("--batch", type=int, default=4)
ap.add_argument("--chunks", type=int, default=5)
ap.add_argument("--devices", type=int, default=1)
ap.add_argument("--rule", default="smooth")
ap.add_argument("--skin", type=float, default=None, help="Config.skin [m] (default: the fit's)")
ap.add_argument("--frames", type=int, default=50, help="0: stepping only")
ap.add_argument("--eta-a", type=float, default=0.1)
ap.add_argument("--eta-f", type=float, default=10.0)
ap.add_argument("--mu-g", type=float, default=0.5)
ap.add_argument("--trace", default=None, help="trace one more chunk into this folder and "
                "print the compiled programs' time by operation")
args = ap.parse_args()
if args.devices > 1:
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"

import jax  # noqa: E402
import numpy as np  # noqa: E402

from snowjax.cli import fit_settings  # noqa: E402
from snowjax.engine import BatchEngine  # noqa: E402
from snowjax.io import read_result, warm_start_from_dataset  # noqa: E402
from snowjax.native import threads  # noqa: E402
from snowjax.recording import coarse_grain_frames  # noqa: E402
from snowjax.setup import build_column  # noqa: E402

base, spec = fit_settings(False)
if args.rule != base.rule:
    base = dataclasses.replace(base, rule=args.rule)
if args.skin is not None:
    base = dataclasses.replace(base, config=dataclasses.replace(base.config, skin=args.skin))
ws = warm_start_from_dataset(read_result(args.warm, attrs=()), args.warm)
column = build_column(base.config, base.seed)
eng = BatchEngine(column, base)
b = args.batch
one = eng.warm_state(ws)
states = eng.adopt([one] * b)
rng = np.random.default_rng(0)
params = eng.params(args.eta_a * np.exp(0.3 * rng.standard_normal(b)),
                    args.eta_f * np.exp(0.3 * rng.standard_normal(b)),
                    np.clip(args.mu_g + 0.03 * rng.standard_normal(b), args.mu_g - 0.2,
                            args.mu_g + 0.2))
print(f"devices {len(eng.devices)}, batch {b}, kernel threads {threads()}, rule {base.rule}, "
      f"disks {one.position.shape[0]}", flush=True)

chunk = 1000
rows = []
for c in range(args.chunks + 1):
    r0 = np.asarray(states.rebuilds).copy()
    t = time.perf_counter()
    states, obs = eng.run_chunk(states, params, chunk)
    jax.block_until_ready(states.position)
    w = time.perf_counter() - t
    dr = np.asarray(states.rebuilds) - r0
    err = np.asarray(states.error)
    print(f"chunk {c}: {w:.2f} s, {1e6 * w / (chunk * b):.1f} us/member-step, rebuilds "
          f"{dr.tolist()}, errors {err.tolist()}, v_mean {np.round(obs[:, 1], 2).tolist()}",
          flush=True)
    if c:
        rows.append((w, dr.mean()))
w = np.median([r[0] for r in rows])
print(f"chunk median {w:.2f} s = {1e6 * w / (chunk * b):.1f} us per member-step; "
      f"rebuilds per member per 1000 steps {np.mean([r[1] for r in rows]):.1f}", flush=True)

if args.trace:
    import collections
    import glob

    with jax.profiler.trace(args.trace):
        states, obs = eng.run_chunk(states, params, chunk)
        jax.block_until_ready(states.position)
    path = sorted(glob.glob(f"{args.trace}/**/*.xplane.pb", recursive=True))[-1]
    data = jax.profiler.ProfileData.from_file(path)
    total = collections.Counter()
    count = collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            for ev in line.events:
                key = (plane.name[:30], line.name[:30], ev.name[:60])
                total[key] += ev.duration_ns
                count[key] += 1
    for key, ns in total.most_common(40):
        print(f"{ns / 1e6:10.1f} ms {count[key]:8d}x  {' | '.join(key)}")

# one member's rebuild alone
m0 = jax.tree_util.tree_map(lambda x: x[0], states)
rb = jax.jit(eng.sim.rebuild_fn)
jax.block_until_ready(rb(m0).position)
ts = []
for _ in range(20):
    t = time.perf_counter()
    jax.block_until_ready(rb(m0).position)
    ts.append(time.perf_counter() - t)
print(f"one member's rebuild alone: median {1e3 * np.median(ts):.2f} ms", flush=True)

if not args.frames:
    sys.exit(0)
# snapshots and the coarse-graining of one member's average
t = time.perf_counter()
frames = []
for _ in range(args.frames):
    s = eng.snapshots(states, params)
    frames.append(jax.tree_util.tree_map(lambda x: x[0], s))
jax.block_until_ready(frames[-1].positions)
print(f"{args.frames} batched snapshots: {time.perf_counter() - t:.2f} s", flush=True)
for rep in range(3):
    t = time.perf_counter()
    prof = coarse_grain_frames(frames, eng.config)
    print(f"coarse_grain_frames of {args.frames} frames, one member (call {rep}): "
          f"{time.perf_counter() - t:.2f} s", flush=True)
sys.exit(0)
