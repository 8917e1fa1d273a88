"""Bad input gets a clear error that names the value and what is allowed."""

import dataclasses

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


def test_time_step_above_stability_limit():
    cfg = Config()
    limit = critical_time_step(cfg)
    assert 1e-4 < limit < 1e-3  # the default dt = 1e-4 s is stable
    check_time_step(cfg)
    with pytest.raises(ParameterError, match="above the stability limit"):
        check_time_step(dataclasses.replace(cfg, dt=2 * limit))
    # a stiffer material lowers the limit
    assert critical_time_step(cfg, Params(youngs_modulus=1e8, bond_youngs_modulus=1e8)) < limit


def test_negative_radius():
    with pytest.raises(ParameterError, match="positive finite length"):
        make_system([0.04, -0.01], [True, True], Config())


def test_unknown_scenario():
    with pytest.raises(ParameterError, match="1 to 7"):
        get_scenario(8)
