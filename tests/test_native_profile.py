"""benchmarks/native_profile.py reads perf's report and refuses bad options (its runs are
full-size: docs/PERFORMANCE.md, session 27)."""

import pytest

from .helpers import load_benchmark

REPORT = """\
# Samples: 8K of event 'cpu-clock'
#
# Overhead  Symbol
# ........  ......
#
    62.88%  [.] (anonymous namespace)::PairRows<float, false, false>
    10.87%  [.] (anonymous namespace)::Rebuild<float>
     7.45%  [.] (anonymous namespace)::Criterion<float>                                 -      -
     1.14%  [.] xla::ffi::Handler<(xla::ffi::ExecutionStage)3, xla::ffi::Error (*)(xla::ffi::\
AnyBuffer, xla::ffi::AnyBuffer)>::Call  -      -
     0.52%  [k] exc_page_fault
"""


@pytest.fixture(scope="module")
def profile():
    return load_benchmark("native_profile")


def test_shares_are_read_from_the_report_in_its_order(profile):
    got = profile.shares(REPORT, top=3)
    assert list(got) == ["(anonymous namespace)::PairRows<float, false, false>",
                         "(anonymous namespace)::Rebuild<float>",
                         "(anonymous namespace)::Criterion<float>"]
    assert got["(anonymous namespace)::Criterion<float>"] == 7.45
    every = profile.shares(REPORT, top=10)
    assert every["exc_page_fault"] == 0.52
    long_name = next(k for k in every if k.startswith("xla::ffi::Handler"))  # cut, padding off
    assert len(long_name) == 80 and long_name.endswith("...") and every[long_name] == 1.14


def test_bad_seconds_are_refused(profile, capsys):
    with pytest.raises(SystemExit) as e:
        profile.main(["--seconds", "0"])
    assert e.value.code == 2
    assert "--seconds must be > 0" in capsys.readouterr().err
