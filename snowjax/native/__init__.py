"""Native CPU kernels for the table step and its rebuild: one XLA FFI custom call each.

``step.cc`` is the pair law and the leapfrog update of :mod:`snowjax.step` written as one C++
loop over the table's owned slots, so a step is one kernel instead of about a hundred small
XLA ones. ``rebuild.cc`` is :func:`snowjax.table.native_rebuild`: the table build and the
history map of a rebuild in one call. Both are compiled on first use with the system's C++
compiler (``$CXX``, else ``g++``) into ``$SNOWJAX_CACHE`` (default ``~/.cache/snowjax``),
keyed by the sources, the compiler and the CPU, and registered with ``jax.ffi``.
:func:`available` says whether that worked, and :func:`build_error` why not.
``Config.step_kernel`` chooses the kernel; derivatives always come from the XLA step
(``snowjax.step``). Measurements: docs/PERFORMANCE.md.

Example::

    from snowjax import native
    native.available()  # True where a C++ compiler is installed
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["PARAM_FIELDS", "REBUILD_TARGET", "TARGET", "THREADS_ENV", "available",
           "build_error", "kernel_exp", "library_path", "threads"]

TARGET = "snowjax_step"
"""The FFI target name of the step kernel."""

REBUILD_TARGET = "snowjax_rebuild"
"""The FFI target name of the table rebuild."""

PARAM_FIELDS = ("youngs_modulus", "bond_youngs_modulus", "stiffness_ratio", "friction",
                "ground_friction", "damping_normal", "damping_shear", "bond_force",
                "bond_strength", "shear_strength_ratio", "gravity_x", "gravity_y", "width")
"""Order of the kernel's parameter vector (``enum P`` in step.cc)."""

THREADS_ENV = "SNOWJAX_KERNEL_THREADS"
"""Environment variable that sets :func:`threads`."""

_SOURCES = tuple(Path(__file__).with_name(f) for f in ("step.cc", "rebuild.cc"))
# no FMA contraction (XLA's CPU step has none); no trapping math and OpenMP SIMD so that the
# branch-free loops vectorise; values as in IEEE arithmetic otherwise (no -ffast-math)
_FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math",
          "-fopenmp-simd", "-std=c++17", "-pthread", "-shared", "-fPIC")
_state: dict = {}


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CXX", "g++"))


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags")):
                return line
    except OSError:
        pass
    return platform.processor()


def library_path() -> Path:
    """Where the compiled kernels for these sources, compiler and CPU lives."""
    import jax

    cxx = _compiler() or "none"
    key = hashlib.sha256(b"\0".join([
        *(f.read_bytes() for f in _SOURCES), cxx.encode(), " ".join(_FLAGS).encode(),
        _cpu().encode(), jax.__version__.encode()])).hexdigest()[:16]
    root = Path(os.environ.get("SNOWJAX_CACHE", Path.home() / ".cache" / "snowjax"))
    return root / "native" / key / "libsnowjax_step.so"


def _build(lib: Path) -> None:
    import jax.ffi

    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set $CXX or install g++)")
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=lib.parent, suffix=".so", delete=False) as tmp:
        out = Path(tmp.name)
    cmd = [cxx, *_FLAGS, "-w", "-I", jax.ffi.include_dir(), *map(str, _SOURCES), "-o", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        out.unlink(missing_ok=True)
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    os.replace(out, lib)  # atomic: concurrent builders (pytest -n 2) never see half a file


def available() -> bool:
    """Whether the native kernels are compiled and registered (builds it on first call)."""
    if "ok" not in _state:
        import jax

        try:
            lib = library_path()
            if not lib.exists():
                _build(lib)
            handle = ctypes.cdll.LoadLibrary(str(lib))
            jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(handle.SnowjaxStep),
                                        platform="cpu")
            jax.ffi.register_ffi_target(REBUILD_TARGET,
                                        jax.ffi.pycapsule(handle.SnowjaxRebuild), platform="cpu")
            _state.update(ok=True, error=None, handle=handle)
        except Exception as exc:  # noqa: BLE001 - any failure means: use the XLA step
            _state.update(ok=False, error=f"{type(exc).__name__}: {exc}")
    return _state["ok"]


def kernel_exp(x) -> np.ndarray:
    """The step kernel's own exp (used by the smooth rule's logistics), elementwise.

    Args:
      x: float32 or float64 values; the result has their dtype.

    Example::

        native.kernel_exp(np.float32([0.0, 1.0]))  # array([1., 2.7182817], dtype=float32)
    """
    x = np.ascontiguousarray(x)
    if x.dtype not in (np.float32, np.float64):
        raise ValueError(f"kernel_exp: float32 or float64 values only, got {x.dtype}")
    if not available():
        raise RuntimeError(f"the native kernel is not available: {build_error()}")
    out = np.empty_like(x)
    handle = _state["handle"]
    fn = handle.SnowjaxExpF32 if x.dtype == np.float32 else handle.SnowjaxExpF64
    fn(x.ctypes.data_as(ctypes.c_void_p), out.ctypes.data_as(ctypes.c_void_p),
       ctypes.c_int64(x.size))
    return out


def threads() -> int:
    """Threads of the step kernel: a batch's members spread over them, or, with fewer members
    than threads, each member's two row blocks.

    ``$SNOWJAX_KERNEL_THREADS`` when set, else the cores this process may use divided by the
    host CPU devices (so ``--cpu-devices 2`` on 2 cores gives each device's kernel one
    thread). Results do not depend on it, bit for bit.

    Example::

        native.threads()  # 2 on a 2-core machine with one host device
    """
    import jax

    raw = os.environ.get(THREADS_ENV)
    if raw is not None:
        try:
            value = int(raw)
        except ValueError:
            value = 0
        if value < 1:
            raise ValueError(f"${THREADS_ENV} must be a positive integer, got {raw!r}")
        return value
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, len(jax.devices("cpu"))))


def build_error() -> str | None:
    """Why :func:`available` is False (None when it is True or was not asked yet)."""
    return _state.get("error")
