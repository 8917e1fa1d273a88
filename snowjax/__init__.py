"""snowjax: a differentiable 2D discrete-element simulator of dense snow avalanches.

Public API (see the README for the command line)::

    from snowjax import RunSpec, run, result_to_dataset, write_dataset
    res = run(RunSpec(eta_a=0.1, eta_f=10, ground_friction=0.5))
    write_dataset(result_to_dataset(res), "s1.nc")

Lower level: ``simulator(system, config, rule) -> (init_fn, step_fn, ...)`` with a pure
``step_fn(state, params)``; ``Params`` (differentiable) and ``Config`` (static).
"""

__version__ = "0.1.0"

from .io import read_dataset, result_to_dataset, write_dataset  # noqa: E402
from .params import (  # noqa: E402
    Config,
    LinearRamp,
    ParameterError,
    Params,
    cohesion_from_eta,
    eta_from_cohesion,
    reference_stress,
)
from .rollout import Runner, SimulationError, steady_state  # noqa: E402
from .rules import ExactRule, SmoothRule, make_rule  # noqa: E402
from .run import RunResult, RunSpec, run  # noqa: E402
from .scenarios import SCENARIOS, get_scenario  # noqa: E402
from .setup import Start, build_column  # noqa: E402
from .state import ContactHistory, ErrorCode, State, System  # noqa: E402
from .step import simulator  # noqa: E402

__all__ = [
    "__version__", "Config", "Params", "LinearRamp", "ParameterError", "cohesion_from_eta",
    "eta_from_cohesion", "reference_stress", "Runner", "SimulationError", "steady_state",
    "ExactRule", "SmoothRule", "make_rule", "RunResult", "RunSpec", "run", "SCENARIOS",
    "get_scenario", "Start", "build_column", "ContactHistory", "ErrorCode", "State", "System",
    "simulator", "read_dataset", "result_to_dataset", "write_dataset",
]
