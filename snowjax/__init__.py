"""snowjax: a differentiable 2D discrete-element simulator of dense snow avalanches.

Public API (see the README for the command line)::

    from snowjax import RunSpec, run, result_to_dataset, write_dataset
    res = run(RunSpec(eta_a=0.1, eta_f=10, ground_friction=0.5))
    write_dataset(result_to_dataset(res), "s1.nc")

Lower level: ``simulator(system, config, rule) -> (init_fn, step_fn, ...)`` with a pure
``step_fn(state, params)``; ``Params`` (differentiable) and ``Config`` (static).
"""

__version__ = "0.1.0"

import importlib

# Lazy re-exports (PEP 562): ``import snowjax`` (and so ``snowjax.cli``) must not import jax_md,
# whose import starts JAX's backend; the command line sets the host device count
# (``--cpu-devices``, XLA_FLAGS) first, which only takes effect before the backend starts.
_EXPORTS = {
    "read_dataset": "io", "result_to_dataset": "io", "write_dataset": "io",
    "Config": "params", "LinearRamp": "params", "ParameterError": "params", "Params": "params",
    "cohesion_from_eta": "params", "eta_from_cohesion": "params", "reference_stress": "params",
    "Runner": "rollout", "SimulationError": "rollout", "steady_state": "steady",
    "Protocol": "rollout", "Record": "rollout", "Member": "rollout",
    "BatchEngine": "engine", "engine_for": "engine", "run_to_file": "run",
    "ExactRule": "rules", "SmoothRule": "rules", "make_rule": "rules",
    "RunResult": "rollout", "RunSpec": "spec", "run": "run",
    "SCENARIOS": "scenarios", "get_scenario": "scenarios",
    "Start": "setup", "build_column": "setup",
    "ContactHistory": "state", "ErrorCode": "state", "State": "state", "System": "state",
    "simulator": "step",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'snowjax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
