"""Strict JAX settings for the whole test suite, and a bound on what one test process keeps.

x64 is enabled so that tests which check gradients or conservation can ask for float64; the
simulator itself takes its dtype from the static configuration, so fp32 paths stay fp32.

Every XLA CPU executable holds about three memory maps of JIT code while JAX caches it. The
suite compiles a few thousand of them, and one process running all of it passed Linux's default
limit of 65530 maps (``vm.max_map_count``): the next compile then segfaulted (CI exit 139,
twice). Clearing JAX's caches after each test module releases them.

The on-disk cache of packings (``snowjax.cache``) points at a fresh folder per test process:
the suite never reads a developer's cache, and repeated packings within a process are read
back.

The native kernel runs a batch's members on one thread per test process
(``SNOWJAX_KERNEL_THREADS=1`` unless set): ``pytest -n 2`` already keeps both cores busy, and a
member's result does not depend on the count (tests/test_native.py checks 1, 2 and 5).
"""

import atexit
import gc
import os
import shutil
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
os.environ["SNOWJAX_CACHE_DIR"] = tempfile.mkdtemp(prefix="snowjax-test-cache-")
atexit.register(shutil.rmtree, os.environ["SNOWJAX_CACHE_DIR"], True)
os.environ.setdefault("SNOWJAX_KERNEL_THREADS", "1")


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_executables():
    yield
    jax.clear_caches()
    gc.collect()


def pytest_runtest_logfinish(nodeid, location):
    """With ``SNOWJAX_MAPS_LOG=FILE``, append this process's memory-map count after each test
    (the measurement behind the cache clearing above; one line per test and worker)."""
    import os

    path = os.environ.get("SNOWJAX_MAPS_LOG")
    if not path or not os.path.exists("/proc/self/maps"):
        return
    with open("/proc/self/maps") as f:
        maps = sum(1 for _ in f)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(path, "a") as f:
        f.write(f"{worker} {maps} {nodeid}\n")
