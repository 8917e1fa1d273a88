"""The on-disk cache: packed columns (a packing is a pure function of its arguments and of
the code that makes it, and costs 25-60 s at full size) and, for the command line, JAX's
compiled programs.

Where: ``$SNOWJAX_CACHE_DIR``; else ``$XDG_CACHE_HOME/snowjax``; else ``~/.cache/snowjax``.
``SNOWJAX_CACHE_DIR=off`` turns it off. An entry's key holds the arguments, the source of the
modules that compute it, the JAX version and backend, so a change to any of them misses.

Example::

    key = entry_key("packing", {"seed": 0}, modules=(snowjax.packing,))
    arrays = load(key)  # None on a miss; then compute and store(key, arrays)
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

__all__ = ["cache_dir", "entry_key", "load", "store", "enable_compilation_cache"]

COMPILATION_CACHE_BYTES = 2 * 1024**3
"""Bound of JAX's compilation cache (least recently used programs go first)."""

CACHE_MIN_COMPILE_S = 0.1
"""Programs that compile faster than this are recompiled each time rather than kept."""


def cache_dir() -> Path | None:
    """The cache's folder, or None when ``SNOWJAX_CACHE_DIR`` is ``off`` (or empty)."""
    env = os.environ.get("SNOWJAX_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "snowjax"


def entry_key(kind: str, arguments: dict, modules=()) -> str:
    """``kind-<sha256>`` of the JSON of ``arguments``, the source of ``modules``, and the JAX
    version and default backend."""
    import jax

    h = hashlib.sha256()
    h.update(json.dumps(arguments, sort_keys=True, default=str).encode())
    for m in modules:
        h.update(inspect.getsource(m).encode())
    h.update(f"{jax.__version__} {jax.default_backend()}".encode())
    return f"{kind}-{h.hexdigest()[:32]}"


def load(key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored under ``key``, or None (no cache, no entry, or an unreadable one)."""
    root = cache_dir()
    path = None if root is None else root / f"{key}.npz"
    if path is None or not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:  # a truncated or foreign file: a miss
        warnings.warn(f"snowjax cache: ignoring unreadable {path} ({exc}); recomputing",
                      stacklevel=2)
        return None


def store(key: str, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` under ``key`` atomically (a reader never sees half a file); a cache
    that cannot be written is reported once per call and skipped."""
    root = cache_dir()
    if root is None:
        return
    try:
        root.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=root, prefix=f".{key}.", suffix=".npz")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, root / f"{key}.npz")
    except OSError as exc:
        warnings.warn(f"snowjax cache: cannot write to {root} ({exc}); not cached",
                      stacklevel=2)


def enable_compilation_cache() -> Path | None:
    """Keep JAX's compiled programs (those that took >= 0.1 s to compile) in ``<cache>/jax``,
    so that the next command reuses them; ``JAX_COMPILATION_CACHE_DIR``, when set, wins. Returns
    the folder in use, or None when the cache is off.

    Example::

        enable_compilation_cache()  # before the first jit call of a script
    """
    import jax

    # the start-up's table builds and the fit's snapshot programs compile in 0.1-0.5 s each:
    # JAX's default (1 s) would recompile them in every command
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    root = cache_dir()
    if root is None:
        return None
    jax.config.update("jax_compilation_cache_dir", str(root / "jax"))
    jax.config.update("jax_compilation_cache_max_size", COMPILATION_CACHE_BYTES)
    return root / "jax"
