"""Files written before an option existed still match today's settings: run, fit and sweep
files (and their resume) compare settings as objects, so a field missing from an older file's
JSON takes its default, while a real difference is still refused."""

import dataclasses
import json

from inversion.fit import FitSpec
from snowjax.io import same_spec, spec_to_json
from snowjax.run import RunSpec
from snowjax.sweep import SweepSpec


def _older(text: str, config=(), top=()) -> str:
    """``text`` (a spec JSON) as written by a version without these config and top fields."""
    d = json.loads(text)
    for k in config:
        del d["config"][k]
    for k in top:
        del d[k]
    return json.dumps(d)


def test_a_run_spec_from_before_an_option_is_the_same_spec():
    spec = RunSpec(eta_a=2.0, eta_f=0.5, seed=3)
    old = _older(spec_to_json(spec), config=("time_step", "bonded_dashpot"), top=("sigma_ref",))
    assert old != spec_to_json(spec) and same_spec(old, spec)
    assert not same_spec(old, dataclasses.replace(spec, seed=4))
    assert not same_spec(old, dataclasses.replace(spec, sigma_ref=1000.0))
    assert not same_spec(None, spec) and not same_spec("not json", spec)


def test_fit_settings_from_before_the_ad_options_are_the_same_settings():
    spec = FitSpec(pairs=3, starts=((1.0, 1.0, 0.5),))
    d = json.loads(spec.to_json())
    for k in ("gradient", "ad_window", "ad_windows", "ad_snapshots"):
        del d[k]
    old = json.dumps(d)
    assert old != spec.to_json() and spec.same_as(old)
    assert not dataclasses.replace(spec, pairs=2).same_as(old)
    assert not dataclasses.replace(spec, gradient="ad").same_as(old)
    assert not spec.same_as(None) and not spec.same_as("{]")


def test_a_sweep_from_before_an_option_is_the_same_sweep():
    sw = SweepSpec((0.1, 1.0), (1.0,), (0.5,), base=RunSpec(rule="smooth"))
    d = json.loads(sw.key())
    del d["base"]["config"]["time_step"]
    del d["base"]["sigma_ref"]
    old = json.dumps(d)
    assert old != sw.key() and sw.same_as(old)
    other = SweepSpec((0.1, 2.0), (1.0,), (0.5,), base=RunSpec(rule="smooth"))
    assert not other.same_as(old)
    assert not SweepSpec((0.1, 1.0), (1.0,), (0.5,), base=RunSpec(rule="exact")).same_as(old)


def test_the_step_kernel_is_not_part_of_a_runs_identity():
    spec = RunSpec(eta_a=2.0, eta_f=0.5, seed=3)
    native = dataclasses.replace(spec, config=spec.config.replace(step_kernel="native"))
    assert same_spec(spec_to_json(native), spec) and same_spec(spec_to_json(spec), native)
    other = dataclasses.replace(native, config=native.config.replace(bond_moment_factor=0.5))
    assert not same_spec(spec_to_json(other), spec)
