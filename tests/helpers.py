"""Small systems shared by the tests."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from snowjax.forces import pair_interactions
from snowjax.params import Config, Params
from snowjax.rules import ExactRule
from snowjax.space import strip
from snowjax.state import ContactHistory
from snowjax.step import simulator
from snowjax.system import make_system

F64 = jnp.float64


def config64(**kw):
    base = dict(length=3.2, dtype="float64", dt=1e-5)
    base.update(kw)
    return Config(**base)


def two_disk_pair(r_i=0.04, r_j=0.04, mobile_j=True, cfg=None):
    cfg = cfg or config64()
    system = make_system([r_i, r_j], [True, mobile_j], cfg)
    return system, cfg


@functools.partial(jax.jit, static_argnums=(1, 7))
def _pair_step(system, cfg, params, position, velocity, omega, history, rule):
    pairs = jnp.array([[0], [1]])
    return pair_interactions(position, velocity, omega, history, pairs, system, params, cfg,
                             rule, strip(cfg.length).displacement)


def pair_step(system, cfg, params, position, velocity, omega, history, rule=ExactRule()):
    """One evaluation of the pair law for the single pair (0, 1) (compiled once per cfg)."""
    return _pair_step(system, cfg, params, jnp.asarray(position, F64),
                      jnp.asarray(velocity, F64), jnp.asarray(omega, F64), history, rule)


def zero_history(bond=0.0):
    h = ContactHistory.zeros(1, F64)
    return h._replace(bond=jnp.full((1,), bond, F64))


def free_params(**kw):
    """No gravity, no cohesion unless asked."""
    base = dict(gravity=0.0, bond_force=1e12, bond_strength=1e12)
    base.update(kw)
    return Params(**base).astype(F64)


def random_gas(n=60, length=1.6, height=1.2, seed=0, speed=1.0, r=(0.032, 0.048)):
    """Non-overlapping disks on a jittered lattice with random velocities."""
    rng = np.random.default_rng(seed)
    nx = int(length / 0.11)
    ny = int(np.ceil(n / nx))
    xs, ys = np.meshgrid((np.arange(nx) + 0.5) * length / nx, 0.3 + np.arange(ny) * 0.11)
    pos = np.stack([xs.ravel(), ys.ravel()], -1)[:n]
    pos += rng.uniform(-0.005, 0.005, pos.shape)
    pos[:, 0] %= length
    radii = rng.uniform(*r, n)
    vel = rng.normal(0, speed, (n, 2))
    return pos, radii, vel


def make_sim(radii, mobile, cfg, rule=ExactRule()):
    system = make_system(radii, mobile, cfg)
    return system, simulator(system, cfg, rule)


def run_steps(sim, state, params, n):
    f = jax.jit(lambda s: jax.lax.fori_loop(0, n, lambda k, s: sim.step_fn(s, params), s))
    return f(state)


def load_benchmark(name: str):
    """The module ``benchmarks/<name>.py`` (benchmarks are scripts, not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def two_device_json(script: str, timeout: int = 600, **env: str) -> dict:
    """Run ``script`` (Python source) in a subprocess with two host CPU devices, from the
    repository root, with ``env`` added to its environment; its last line of output, parsed
    as JSON."""
    import json
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu", **env)
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                         text=True, timeout=timeout, cwd=root)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])
