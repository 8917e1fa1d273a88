"""Sweep batches as tasks on a Dask distributed cluster.

Each task runs one fixed batch through :func:`snowjax.rollout.rollout` on a worker. The engine
(simulator and compiled chunks) is cached in the worker process per (shared spec, packing), so
later batches reuse the compilation; the driver merges the results into the sweep's file.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["remote_batches"]

_WORKER_ENGINES: dict = {}


def _tree_to(fn, tree):
    return jax.tree_util.tree_map(lambda x: fn(x) if hasattr(x, "shape") else x, tree)


def _dask_batch(sw, column, members: list):
    """Run one batch on a Dask worker; returns (members, results without states)."""
    import dataclasses

    from .engine import BatchEngine
    from .io import spec_to_json
    from .sweep import run_members

    if jnp.dtype(sw.base.config.dtype) == jnp.float64:
        jax.config.update("jax_enable_x64", True)
    # the packing travels as NumPy arrays and becomes JAX arrays only now, after x64 is on (a
    # float64 array unpickled into a worker without x64 would be truncated to float32)
    column = _tree_to(jnp.asarray, column)
    key = (spec_to_json(sw.base), np.asarray(column.position).tobytes())
    engine = _WORKER_ENGINES.get(key)
    if engine is None:
        _WORKER_ENGINES.clear()
        engine = _WORKER_ENGINES[key] = BatchEngine(column, sw.base)
    results = run_members(engine, sw, members, refill=False)
    # the driver keeps no states for remote batches
    return members, [dataclasses.replace(r, state=None, final_state=None) for r in results]


def _connect(scheduler):
    from distributed import Client

    if isinstance(scheduler, Client):
        return scheduler, False
    try:
        return Client(scheduler, timeout="30s"), True
    except OSError as e:
        raise ValueError(f"sweep: cannot reach the Dask scheduler at {scheduler!r} ({e}); "
                         "give a running scheduler's address, e.g. tcp://127.0.0.1:8786") from e


def remote_batches(sw, column, batches: list, scheduler):
    """Yield (members, results) as the batches finish on the Dask cluster at ``scheduler`` (an
    address such as ``tcp://host:8786`` or a ``distributed.Client``)."""
    from distributed import as_completed

    client, own = _connect(scheduler)
    futures = []
    try:
        col = client.scatter(_tree_to(np.asarray, column), broadcast=True)
        futures = [client.submit(_dask_batch, sw, col, members, pure=False)
                   for members in batches]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        for fut in futures:
            fut.cancel()
        if own:
            client.close()
