"""The velocity-profile schema: round trips, the importer's errors, and the default profiles."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from inversion.profiles import (
    DATA_DIR,
    DEFAULT_PROFILES,
    ProfileError,
    VelocityProfile,
    load_default,
    load_profile,
    load_target,
    main,
    save_profile,
    to_csv_text,
)

ROOT = Path(__file__).resolve().parent.parent

HEADER = "height_m,velocity_m_s,velocity_std_m_s"
META = "# source: a test\n# method: typed by hand\n"


@pytest.fixture
def profile() -> VelocityProfile:
    y = 0.125 * np.arange(1, 9)
    return VelocityProfile(
        height=y,
        velocity=5.0 + 3.0 * y,
        velocity_std=0.1 * y + 0.3,
        name="front",
        avalanche="20173032",
        source="Ligneau, Sovilla & Gaume, Fig 9a",
        method="digitised from Fig 9a with a ruler",
        licence="CC BY 4.0",
        provenance="a long provenance text " * 12 + "with a colon: here.",
        window=(51.8, 52.3),
        dense_height_m=1.0,
        extra=(("operator", "someone"),),
    )


def _write(tmp_path: Path, text: str, name: str = "p.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# --- round trips ------------------------------------------------------------------------------


def test_csv_round_trip_is_exact(profile, tmp_path):
    path = save_profile(profile, tmp_path / "p.csv")
    back = load_profile(path)
    assert back == profile
    np.testing.assert_array_equal(back.velocity, profile.velocity)
    assert back.metadata() == profile.metadata()
    assert to_csv_text(back) == path.read_text()  # CSV -> profile -> CSV


def test_netcdf_round_trip_and_cf_attributes(profile, tmp_path):
    csv_back = load_profile(save_profile(profile, tmp_path / "p.csv"))
    back = load_profile(save_profile(csv_back, tmp_path / "p.nc"))
    assert back == profile
    ds = profile.to_dataset()
    assert ds["height"].attrs["units"] == "m"
    assert ds["velocity"].attrs["units"] == "m s-1"
    assert ds["velocity_std"].attrs["units"] == "m s-1"
    assert all("long_name" in ds[v].attrs for v in ("height", "velocity", "velocity_std"))
    assert ds.attrs["method"] == profile.method
    assert ds.attrs["t_start_s"] == 51.8 and ds.attrs["dense_height_m"] == 1.0
    assert "snowjax" in ds.attrs["history"]


def test_keyword_overrides_file_metadata(profile, tmp_path):
    path = save_profile(profile, tmp_path / "p.nc")
    back = load_profile(path, method="re-digitised", window=(50.0, 51.0))
    assert back.method == "re-digitised" and back.window == (50.0, 51.0)
    assert back.source == profile.source


# --- malformed input --------------------------------------------------------------------------

_ROWS_OK = "0.125,5,0.5\n0.25,6,0.5\n"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (META + HEADER + "\n-0.125,5,0.5\n0.25,6,0.5\n", r"line 4: negative height"),
        (META + HEADER + "\n0.25,5,0.5\n0.125,6,0.5\n", r"line 5: heights are unsorted"),
        (META + HEADER + "\n0.125,5,0.5\n0.125,6,0.5\n", r"line 5: duplicate height"),
        (META + "height_m,velocity_std_m_s\n0.125,0.5\n", r"missing column\(s\) velocity"),
        (META + "height_m,speed_kmh\n0.125,0.5\n", r"unrecognised column 'speed_kmh'"),
        (META + HEADER + "\n0.125,nan,0.5\n", r"line 4: velocity is nan \(NaN/inf\)"),
        (META + HEADER + "\n0.125,inf,0.5\n", r"NaN/inf"),
        (META + HEADER + "\n0.125,fast,0.5\n", r"line 4: non-numeric value 'fast'"),
        (META + HEADER + "\n0.125,5\n", r"line 4: 2 comma-separated field"),
        (META + HEADER + "\n0.125,5,-0.5\n", r"line 4: negative spread"),
        (META + HEADER + "\n", r"empty profile"),
        (META, r"empty profile"),
        ("# source: a test\n" + HEADER + "\n" + _ROWS_OK, r"missing required metadata 'method'"),
        (HEADER + "\n" + _ROWS_OK, r"'source', 'method' \(required keys: source, method\)"),
        (META + "height_m,velocity_m_s\n" + "0.125,5\n", r"no velocity_std column"),
        (META + "0.125,5,0.5\n", r"no header line"),
        (META + "# t_start_s: 51.8\n" + HEADER + "\n" + _ROWS_OK, r"both t_start_s and t_end_s"),
        (META + "# t_start_s: soon\n# t_end_s: 2\n" + HEADER + "\n", r"line 3: .* not a number"),
        (META + "# source: again\n" + HEADER + "\n" + _ROWS_OK, r"'source' given twice"),
        ("# schema: other/2\n" + META + HEADER + "\n" + _ROWS_OK, r"unknown schema 'other/2'"),
    ],
    ids=[
        "negative-height",
        "unsorted",
        "duplicate",
        "missing-column",
        "unknown-column",
        "nan",
        "inf",
        "non-numeric",
        "short-row",
        "negative-std",
        "no-rows",
        "no-header",
        "missing-method",
        "missing-both",
        "no-std",
        "headerless",
        "half-window",
        "bad-window",
        "duplicate-key",
        "bad-schema",
    ],
)
def test_malformed_csv_names_the_problem(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(ProfileError, match=message) as info:
        load_profile(path)
    assert str(path) in str(info.value)


def test_unknown_extension(profile, tmp_path):
    with pytest.raises(ProfileError, match=r"unknown extension '\.txt'; allowed: \.csv, \.nc"):
        load_profile(_write(tmp_path, META + HEADER + "\n" + _ROWS_OK, "p.txt"))
    with pytest.raises(ProfileError, match="unknown extension"):
        save_profile(profile, tmp_path / "p.json")


def test_a_target_is_a_default_profiles_name_or_a_files_path(profile, tmp_path):
    assert to_csv_text(load_target("tail")) == to_csv_text(load_default("tail"))
    path = save_profile(profile, tmp_path / "p.csv")
    assert to_csv_text(load_target(str(path))) == to_csv_text(load_profile(path))
    with pytest.raises(ProfileError, match=r"fornt: neither a default profile \(front, tail\) "
                                           r"nor an existing profile file"):
        load_target("fornt")


def test_netcdf_missing_variable(profile, tmp_path):
    path = tmp_path / "p.nc"
    profile.to_dataset().drop_vars("velocity_std").to_netcdf(path)
    with pytest.raises(ProfileError, match="missing variable 'velocity_std'"):
        load_profile(path)


def test_constructor_validates():
    with pytest.raises(ProfileError, match="row 1: heights are unsorted"):
        VelocityProfile([0.5, 0.25], [1, 2], [0, 0], source="s", method="m")
    with pytest.raises(ProfileError, match="missing required metadata 'source'"):
        VelocityProfile([0.25], [1], [0], source="", method="m")
    with pytest.raises(ProfileError, match="t_end > t_start"):
        VelocityProfile([0.25], [1], [0], source="s", method="m", window=(2.0, 1.0))


# --- importer for user-digitised files ---------------------------------------------------------


def test_plain_csv_with_keyword_metadata(tmp_path):
    path = _write(tmp_path, "z,u\n0.1,3.0\n0.3,4.5\n0.2,4.0\n")
    with pytest.raises(ProfileError, match="unsorted"):
        load_profile(path, method="m", source="s", default_std=0.4)
    prof = load_profile(
        path,
        method="digitised from Fig 9a with WebPlotDigitizer",
        source="Ligneau et al., Fig 9a",
        default_std=0.4,
        sort=True,
    )
    np.testing.assert_array_equal(prof.height, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(prof.velocity, [3.0, 4.0, 4.5])
    np.testing.assert_array_equal(prof.velocity_std, [0.4, 0.4, 0.4])
    assert "default_std" in prof.provenance and "assumed" in prof.provenance
    assert prof.name == "p"


def test_headerless_webplotdigitizer_export(tmp_path):
    path = _write(tmp_path, "9.0,0.125\n12.5,0.25\n")  # x = velocity, y = height
    prof = load_profile(
        path, columns=("velocity", "height"), default_std=1.0, method="m", source="s"
    )
    np.testing.assert_array_equal(prof.height, [0.125, 0.25])
    np.testing.assert_array_equal(prof.velocity, [9.0, 12.5])


def test_column_names_with_units_in_brackets(tmp_path):
    path = _write(tmp_path, META + "Height (m), Velocity (m/s), Std [m/s]\n0.125,5,0.5\n")
    assert load_profile(path).velocity_std[0] == 0.5


def test_command_line_import(tmp_path, capsys):
    src = _write(tmp_path, "x,y\n9.0,0.125\n12.5,0.25\n", "digitised.csv")
    out = tmp_path / "front.csv"
    argv = ["import", str(src), "--columns", "velocity,height", "--name", "front"]
    argv += ["--method", "digitised from Fig 9a", "--source", "Ligneau et al., Fig 9a"]
    argv += ["--window", "51.8", "52.3", "--dense-height", "0.25", "--default-std", "1.0"]
    assert main([*argv, "--out", str(out)]) == 0
    prof = load_profile(out)
    assert prof.name == "front" and prof.window == (51.8, 52.3) and prof.dense_height_m == 0.25
    assert "digitised.csv (sha256" in prof.provenance and "default_std" in prof.provenance
    assert main(["import", str(src), "--out", str(tmp_path / "bad.csv")]) == 2
    assert "unrecognised column 'x'" in capsys.readouterr().err


# --- the defaults -----------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["front", "tail"])
def test_defaults_are_labelled_reconstructed(which):
    prof = load_default(which)
    assert "reconstructed" in prof.method.lower() and "not measured" in prof.method
    assert "reconstructed" in prof.provenance.lower()
    assert prof.avalanche == "20173032" and prof.dense_height_m == 2.25
    np.testing.assert_array_equal(prof.height, 0.125 * np.arange(1, 19))


def test_default_front_is_fast_and_sheared():
    front = load_default("front")
    assert front.window == (51.8, 52.3)
    assert front.velocity[-1] - front.velocity[0] > 15.0
    assert front.velocity[-1] == 33.0
    assert np.all(np.diff(front.velocity) > 0)


def test_default_tail_is_a_slow_plug():
    tail = load_default("tail")
    assert tail.window == (78.7, 79.2)
    assert np.ptp(tail.velocity) < 0.5 and np.all(tail.velocity < 5.0)


def test_unknown_default():
    with pytest.raises(ProfileError, match="allowed: front, tail"):
        load_default("middle")


def test_generator_reproduces_committed_files(tmp_path):
    script = DATA_DIR / "make_reconstructed_profiles.py"
    subprocess.run(
        [sys.executable, str(script), "--out-dir", str(tmp_path)],
        check=True,
        capture_output=True,
        cwd=ROOT,
    )
    for path in DEFAULT_PROFILES.values():
        assert (tmp_path / path.name).read_bytes() == path.read_bytes(), path.name
