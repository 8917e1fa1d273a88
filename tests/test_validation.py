"""Bad input gets a clear error that names the value and what is allowed."""

import dataclasses
import math

import numpy as np
import pytest

from snowjax.params import Config, ParameterError, Params, cohesion_from_eta, validate_params
from snowjax.run import RunSpec
from snowjax.scenarios import get_scenario
from snowjax.stability import check_time_step, critical_time_step
from snowjax.system import make_system


@pytest.mark.parametrize(
    "kw, needle",
    [
        (dict(r_min=-0.01), "r_min"),
        (dict(r_min=0.05, r_max=0.04), "r_max"),
        (dict(length=-1.0), "length"),
        (dict(length=3.0), "multiple"),
        (dict(volume_fraction=0.95), "volume_fraction"),
        (dict(dt=0.0), "dt"),
        (dict(dp_mode=7), "dp_mode"),
        (dict(dtype="float16"), "dtype"),
        (dict(ground_damping_mass="heavy"), "ground_damping_mass"),
        (dict(n_particles=0), "n_particles"),
        (dict(row_headroom=-1), "row_headroom"),
        (dict(row_headroom=1.5), "row_headroom"),
    ],
)
def test_bad_config(kw, needle):
    with pytest.raises(ParameterError, match=needle):
        Config(**kw)


@pytest.mark.parametrize(
    "kw, needle",
    [
        (dict(youngs_modulus=-1.0), "youngs_modulus"),
        (dict(ground_friction=1.5), "ground_friction"),
        (dict(ground_friction=-0.1), "ground_friction"),
        (dict(bond_strength=0.0), "bond_strength"),
        (dict(damping_normal=1.0), "damping_normal"),
        (dict(stiffness_ratio=0.0), "stiffness_ratio"),
    ],
)
def test_bad_params(kw, needle):
    with pytest.raises(ParameterError, match=needle):
        validate_params(Params(**kw))


@pytest.mark.parametrize("eta", [0.0, -1.0, float("inf"), float("nan")])
def test_eta_outside_range(eta):
    with pytest.raises(ParameterError, match=r"eta_a must be in \(0, inf\)"):
        RunSpec(eta_a=eta)
    with pytest.raises(ParameterError, match="eta_f"):
        cohesion_from_eta(1.0, eta, 4700.0, 0.04)


def test_mu_g_outside_range():
    with pytest.raises(ParameterError, match=r"mu_g must be in \[0, 1\]"):
        RunSpec(ground_friction=1.2)


def _limit(m, k_normal, k_shear, beta, coordination):
    """dt_c = 2 / omega (sqrt(1 + beta^2) - beta), omega = sqrt(coordination) x the faster of
    the pair's normal mode (reduced mass m/2) and its tangential mode (the contact point of a
    free disk has the effective mass m/3: reduced m/6)."""
    omega = math.sqrt(coordination) * max(math.sqrt(k_normal / (m / 2)),
                                          math.sqrt(k_shear / (m / 6)))
    return 2.0 / omega * (math.sqrt(1.0 + beta**2) - beta)


def test_time_step_above_stability_limit():
    cfg = Config()
    limit = critical_time_step(cfg)
    # the defaults written out: the lightest disk (r_min = 0.032 m, rho = 500), contact and bond
    # springs in parallel (E + E_b for equal radii), k_s = k_n / kappa (kappa = 0.5), six
    # neighbours, beta = 0.5
    m = 500.0 * math.pi * 0.032**2
    assert limit == pytest.approx(_limit(m, 2e6, 4e6, 0.5, 6), rel=1e-12)
    assert limit == pytest.approx(1.3064e-4, rel=1e-4)  # the default dt = 1e-4 s is stable
    check_time_step(cfg)
    with pytest.raises(ParameterError, match="above the stability limit"):
        check_time_step(dataclasses.replace(cfg, dt=1.01 * limit))
    # each ingredient: damping, stiffness, mass, coordination
    p0 = Params(damping_normal=0.0, damping_shear=0.0)
    assert critical_time_step(cfg) / critical_time_step(cfg, p0) == pytest.approx(
        math.sqrt(1.25) - 0.5, rel=1e-12)
    stiff = Params(youngs_modulus=1e8, bond_youngs_modulus=1e8)
    assert critical_time_step(cfg, stiff) == pytest.approx(limit / 10, rel=1e-12)
    assert critical_time_step(cfg.replace(r_min=0.016)) == pytest.approx(limit / 2, rel=1e-12)
    assert critical_time_step(cfg, max_coordination=1) == pytest.approx(limit * math.sqrt(6),
                                                                        rel=1e-12)


def _growth(cfg, radii, mobile, pos, vel, params, steps, rest, bonded=False):
    """Run ``steps`` steps; the largest |x_0 - rest| of disk 0 along the mode (x for a
    horizontal pair, y for a vertical one) over the rest of the run and over its last quarter,
    each divided by that over the first 5 steps (NaN if the run blew up), and the final
    state."""
    import jax
    import jax.numpy as jnp

    from snowjax.rules import ExactRule
    from snowjax.step import simulator

    system = make_system(radii, mobile, cfg)
    sim = simulator(system, cfg, ExactRule())
    st = sim.init_fn(pos, vel)
    if bonded:  # the pair starts bonded, unloaded
        bond = jnp.where(st.neighbors.nbr < len(radii), 1.0, 0.0).astype(st.history.bond.dtype)
        st = st._replace(history=st.history._replace(bond=bond))
    axis = 0 if abs(pos[1][0] - pos[0][0]) > abs(pos[1][1] - pos[0][1]) else 1

    def body(s, _):
        s = sim.step_fn(s, params)
        return s, s.position[0, axis]

    st, x = jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps))(st)
    dev = np.abs(np.asarray(x) - rest)
    first = np.max(dev[:5])
    return float(np.max(dev[5:]) / first), float(np.max(dev[-(steps // 4):]) / first), st


@pytest.mark.parametrize("factor", [0.9, 1.1])
def test_the_stability_limit_separates_stable_from_unstable_runs(factor):
    """The leapfrog step with the dashpot on v(t - dt/2) is stable for dt < 2 / omega (sqrt(1 +
    beta^2) - beta) (for h = omega dt the amplification matrix has trace 2 - 2 beta h - h^2 and
    determinant 1 - 2 beta h; at 1.1 times the limit one eigenvalue is -2.43 undamped, -1.46
    at beta = 0.5). Two one-mode systems, nudged at 1 um/s, run at 0.9 and 1.1 times it:

    * undamped: two bonded r_min disks (contact E 1e-6 Pa, bond E_b 1 MPa, kappa 100 so that
      the normal mode is the fastest), whose limit is ``critical_time_step`` with one
      neighbour: head-on, the oscillation keeps its size at 0.9 and blows up at 1.1;
    * damped (beta 0.5): a disk resting on a ground disk of its size under gravity, damped with
      its own mass (ground_damping_mass "ball": damping ratio exactly beta), k = E: a vertical
      oscillation about the overlap m g / k decays at 0.9 and grows at 1.1.
    """
    import jax.numpy as jnp

    r, v0 = 0.032, 1e-6
    m = 500.0 * math.pi * r**2
    p = Params(youngs_modulus=1e-6, bond_youngs_modulus=1e6, stiffness_ratio=100.0,
               damping_normal=0.0, damping_shear=0.0, gravity=0.0, bond_force=1e12,
               bond_strength=1e12).astype(jnp.float64)
    cfg = Config(dtype="float64")
    dt_c = critical_time_step(cfg, p, max_coordination=1)
    assert dt_c == pytest.approx(2.0 / math.sqrt(1e6 / (m / 2)), rel=1e-6)  # the bond's mode
    growth, _, st = _growth(cfg.replace(dt=factor * dt_c), [r, r], [True, True],
                            np.array([[1.0, 1.0], [1.0 + 2 * r, 1.0]]),
                            np.array([[v0, 0.0], [-v0, 0.0]]), p, 200, 1.0, bonded=True)
    if factor < 1:
        assert int(st.error) == 0 and float(jnp.sum(st.history.bond)) > 0
        assert growth < 1.5, growth  # bounded (undamped: it does not decay either)
    else:
        assert not growth < 1e3, growth  # (NaN: blown up)

    rg, beta, g = 0.04, 0.5, 9.81
    m = 500.0 * math.pi * rg**2
    omega = math.sqrt(1e6 / m)
    dt_d = 2.0 / omega * (math.sqrt(1 + beta**2) - beta)
    q = Params(damping_normal=beta, damping_shear=beta, gravity=g, slope=0.0, bond_force=1e12,
               bond_strength=1e12).astype(jnp.float64)
    rest = 2 * rg - m * g / 1e6  # the overlap m g / k carries the weight
    growth, late, st = _growth(Config(dtype="float64", dt=factor * dt_d,
                                      ground_damping_mass="ball"),
                               [rg, rg], [True, False], np.array([[1.0, rest], [1.0, 0.0]]),
                               np.array([[0.0, v0], [0.0, 0.0]]), q, 80, rest)
    if factor < 1:
        assert int(st.error) == 0 and growth < 1.0 and late < 1e-6, (growth, late)  # decays
    else:
        assert not growth < 1e3, growth


def test_negative_radius():
    with pytest.raises(ParameterError, match="positive finite length"):
        make_system([0.04, -0.01], [True, True], Config())


def test_unknown_scenario():
    with pytest.raises(ParameterError, match="1 to 7"):
        get_scenario(8)


def test_float64_without_jax_x64_is_refused_and_the_cli_turns_x64_on(tmp_path):
    """Without JAX's 64-bit mode a float64 Config silently ran in float32; now the simulator
    refuses it, and ``snowjax run --dtype float64`` switches the mode on and runs. Both in
    fresh processes (this suite runs with x64 on)."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_ENABLE_X64": "0"}
    code = ("from snowjax.params import Config, ParameterError\n"
            "from snowjax.setup import build_column\n"
            "from snowjax.step import simulator\n"
            "from snowjax.rules import ExactRule\n"
            "cfg = Config(length=0.96, height=0.4, dtype='float64')\n"
            "try:\n"
            "    simulator(build_column(cfg, 0).system, cfg, ExactRule())\n"
            "except ParameterError as e:\n"
            "    print('refused:', e)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300)
    assert "refused: Config.dtype 'float64' needs JAX's 64-bit mode" in out.stdout, out.stderr
    path = tmp_path / "f64.nc"
    cli = ("import sys, jax\nfrom snowjax.cli import app\ntry:\n    app()\n"
           "except SystemExit as e:\n    print('exit', e.code, 'x64', jax.config.jax_enable_x64)\n")
    res = subprocess.run([sys.executable, "-c", cli, "run", "--quick", "--dtype", "float64",
                          "--t-max", "0.05", "--no-progress", "--out", str(path)], env=env,
                         capture_output=True, text=True, timeout=600)
    # the run got past the simulator's refusal, so it computed in float64
    assert "exit 0 x64 True" in res.stdout, res.stdout + res.stderr
    assert path.exists()
