"""The on-disk cache of packed columns: a hit equals a fresh packing, and a miss, a corrupt
entry or a disabled cache still gives the right column."""

import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

import snowjax.setup as setup
from snowjax import cache, packing
from snowjax.params import Config
from snowjax.setup import build_column

CFG = Config(length=0.8, height=0.6, dtype="float64")


def _same(a, b):
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(np.asarray(a.system.radius), np.asarray(b.system.radius))
    assert (a.n_mobile, a.packing_volume_fraction, a.packing_max_overlap) == (
        b.n_mobile, b.packing_volume_fraction, b.packing_max_overlap)


@pytest.fixture
def isolated(tmp_path, monkeypatch):
    monkeypatch.setenv("SNOWJAX_CACHE_DIR", str(tmp_path))
    return tmp_path


def test_a_second_build_reads_the_packing_back_and_equals_a_fresh_one(isolated, monkeypatch):
    fresh = build_column(CFG, seed=3)
    assert len(list(isolated.glob("packing-*.npz"))) == 1

    def no_packing(*a, **k):
        raise AssertionError("packed again despite the cache")

    monkeypatch.setattr(setup, "pack_column", no_packing)
    _same(build_column(CFG, seed=3), fresh)
    with pytest.raises(AssertionError, match="packed again"):  # another seed is another entry
        build_column(CFG, seed=4)


def test_a_corrupt_entry_is_recomputed_with_a_warning(isolated):
    fresh = build_column(CFG, seed=3)
    (entry,) = isolated.glob("packing-*.npz")
    entry.write_bytes(b"not an npz file")
    with pytest.warns(UserWarning, match="unreadable"):
        again = build_column(CFG, seed=3)
    _same(again, fresh)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _same(build_column(CFG, seed=3), fresh)  # rewritten: read back without a warning


def test_off_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("SNOWJAX_CACHE_DIR", "off")
    assert cache.cache_dir() is None
    assert cache.load("packing-x") is None
    cache.store("packing-x", {"a": np.zeros(2)})
    assert not list(tmp_path.iterdir())


def test_the_key_follows_the_arguments_and_the_code():
    k = cache.entry_key("packing", {"seed": 0}, modules=(packing,))
    assert k == cache.entry_key("packing", {"seed": 0}, modules=(packing,))
    assert k != cache.entry_key("packing", {"seed": 1}, modules=(packing,))
    assert k != cache.entry_key("packing", {"seed": 0}, modules=(packing, cache))
    assert k.startswith("packing-")


def test_the_command_line_keeps_compiled_programs_in_the_cache(tmp_path, monkeypatch):
    """Every snowjax command points JAX's compilation cache at <cache>/jax, unless the user's
    JAX_COMPILATION_CACHE_DIR says otherwise or the cache is off. (Nothing is compiled here:
    JAX reads the setting at its first compile.)"""
    import jax

    old = jax.config.jax_compilation_cache_dir
    old_min = jax.config.jax_persistent_cache_min_compile_time_secs
    min_s = cache.CACHE_MIN_COMPILE_S
    assert min_s < 1.0  # below JAX's default: the start-up's sub-second programs are kept
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("SNOWJAX_CACHE_DIR", str(tmp_path))
    try:
        assert cache.enable_compilation_cache() == tmp_path / "jax"
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "jax")
        assert jax.config.jax_persistent_cache_min_compile_time_secs == min_s
        jax.config.update("jax_compilation_cache_dir", old)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", old_min)
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))
        assert cache.enable_compilation_cache() == tmp_path / "mine"
        assert jax.config.jax_compilation_cache_dir == old  # left to JAX, which reads it
        assert jax.config.jax_persistent_cache_min_compile_time_secs == min_s  # kept there too
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", old_min)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    monkeypatch.setenv("SNOWJAX_CACHE_DIR", "off")
    assert cache.enable_compilation_cache() is None


def test_a_command_compiles_through_the_cache_without_a_warning(tmp_path):
    """JAX reads the cache at every compile and needs ``filelock`` for the size bound: a
    missing package shows as a warning per compile (seen 2026-12-21), so warnings fail here."""
    import os
    import subprocess
    import sys

    code = ("import warnings; warnings.simplefilter('error'); import jax\n"
            "from snowjax.cache import enable_compilation_cache\n"
            "print(enable_compilation_cache())\n"
            "print(float(jax.jit(lambda x: x * 2.0 + 1.0)(3.0)))\n")
    env = {**os.environ, "SNOWJAX_CACHE_DIR": str(tmp_path)}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    out = subprocess.run([sys.executable, "-W", "error", "-c", code], env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(tmp_path / "jax"), "7.0"]


def test_a_cached_packing_does_not_import_jax_md(isolated):
    """jax_md's package import is slow (docs/PERFORMANCE.md, session 28): a column whose
    packing is in the cache is built without it, a missed one with it."""
    code = textwrap.dedent("""
        import sys
        from snowjax.params import Config
        from snowjax.setup import build_column
        build_column(Config(length=0.8, height=0.6, dtype="float64"), seed=5)
        print("jax_md" in sys.modules)
    """)
    env = dict(os.environ, SNOWJAX_CACHE_DIR=str(isolated), JAX_PLATFORMS="cpu")

    def imported():
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
        assert out.returncode == 0, out.stderr[-2000:]
        return out.stdout.split()[-1]

    assert imported() == "True"  # a miss: packed with jax_md's FIRE and neighbour list
    assert imported() == "False"  # a hit: read back
