"""benchmarks/slice_member.py refuses bad options with what is allowed (its runs are
full-size: docs/RESULTS.md, session 26)."""

from pathlib import Path

import pytest

from .helpers import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def member():
    return load_benchmark("slice_member")


@pytest.mark.parametrize("args, message", [
    (["--seconds", "0"], "--seconds must be > 0"),
    (["--mode", "3"], "--mode must be in 0..2"),
    (["--set", "dt"], "--set takes KEY=VALUE"),
    (["--set", "params.kappa=1"], "Config fields here, not params.*"),
    (["--set", "no_such_field=1"], "--set: "),
    (["--rule", "soft"], "invalid choice: 'soft'"),
])
def test_bad_options_are_refused(member, capsys, args, message):
    with pytest.raises(SystemExit) as e:
        member.main([str(ROOT / "docs" / "fits" / "front_full.nc"), "--warm-from", "x.nc",
                     *args])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
