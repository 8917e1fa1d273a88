"""The reproduction's catalogue: its modes (full, quick) and jobs, with the paper's values.

``jobs(mode, seeds)`` lists every job of ``snowjax reproduce`` in run order: scenarios 1-7, the
Fig 7a ground-friction study, the Fig 7b decays and the Fig 10 transition, first with packing
seed 0, then repeated for seeds 1 .. seeds - 1. ``docs/REPRODUCE.md`` describes each study and
what was found.

Example::

    [j.key for j in jobs(QUICK)][:2]  # ['scenario_1', 'scenario_2']
    jobs(QUICK, seeds=2)[-1].key  # 'fig10_transition_seed1'
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

from .params import Config, Params, check_settings
from .scenarios import SCENARIOS
from .setup import Start
from .spec import RunSpec

__all__ = ["Mode", "FULL", "QUICK", "Job", "jobs", "with_reading", "with_fig7_grid",
           "with_fig7b_duration", "PAPER_BONDS", "SETUP_FLOW_HEIGHT"]

# What the paper's text says beyond PaperReport: bonds (qualitative) and heights [m].
PAPER_BONDS = {
    1: "none", 2: "many", 3: "many (permanent in the upper layer)", 4: "few",
    5: "intact slab above an unbonded 0.6 m layer", 6: "few (granules)", 7: "all bonded",
}
PAPER_LAYER_HEIGHT = {3: 1.0, 5: 0.6}  # m: "between 0 and 1 m", "a layer of about 60 cm"
PAPER_FLOW_HEIGHT = {3: 3.0}  # m: "the portion between 1 and 3 m"
# Set-up estimate: H = 2.5 m packed at 0.85 dilates to the "typical" 0.8 during the flow.
SETUP_FLOW_HEIGHT = 2.5 * 0.85 / 0.8

@dataclasses.dataclass(frozen=True)
class Mode:
    """Sizes and durations of one reproduction (times in s)."""

    name: str
    config: Config
    t_min: float
    t_max: float
    record_duration: float
    steady_window: float
    fig7_mu_g: tuple[float, ...]
    decay_v_ini: tuple[float, ...]
    decay_duration: float
    ramp_duration: float
    hold_duration: float
    profile_window: float
    record_interval: float = 0.1
    params: Params = Params()  # the Table 1 values besides F_a, sigma_b, mu_g (a reading's)


FULL = Mode(
    name="full", config=Config(), t_min=10.0, t_max=150.0, record_duration=10.0,
    steady_window=10.0, fig7_mu_g=(0.0, 0.05, 0.08, 0.1, 0.2, 0.3, 0.4, 0.5),
    decay_v_ini=(3.0, 5.0, 10.0, 20.0), decay_duration=40.0, ramp_duration=20.0,
    hold_duration=20.0, profile_window=1.0,
)

QUICK = Mode(
    name="quick", config=Config(length=0.96, height=2.5), t_min=2.5, t_max=2.5,
    record_duration=0.5, steady_window=0.5, fig7_mu_g=(0.05, 0.2, 0.5),
    decay_v_ini=(3.0, 5.0, 10.0, 20.0), decay_duration=2.5, ramp_duration=1.5,
    hold_duration=0.5, profile_window=0.5,
)


class Job(NamedTuple):
    key: str  # file stem in DIR
    study: str  # "scenario" | "fig7a" | "fig7b" | "fig10"
    spec: RunSpec
    paper: dict  # the paper's values: shape, slip/surface/mean_velocity, bond_fraction, ...
    depends: str | None = None  # key of the job whose final state starts this one
    extra: dict = {}  # study settings that define the job besides the spec (JSON-able)
    base: str | None = None  # the seed-0 job this one repeats with another packing seed

    @property
    def row(self) -> str:
        """The table row this job contributes to: its own key, or its seed-0 job's."""
        return self.base or self.key


def _spec(mode: Mode, name: str, eta_a, eta_f, mu_g, start: Start, fixed: float | None = None):
    times = dict(t_min=mode.t_min, t_max=mode.t_max, record_duration=mode.record_duration,
                 steady_window=mode.steady_window)
    if fixed is not None:  # a fixed duration, recording after it
        times.update(t_min=fixed, t_max=fixed)
    return RunSpec(eta_a=eta_a, eta_f=eta_f, ground_friction=mu_g, start=start,
                   config=mode.config, params=mode.params, record_interval=mode.record_interval,
                   name=name, **times)


def with_reading(mode: Mode, config: dict | None = None, params: dict | None = None) -> Mode:
    """``mode`` under another reading of the paper: its Config and Params fields replaced.

    Example::

        with_reading(FULL, config={"bond_formation": "after-breakage"},
                     params={"stiffness_ratio": 2.0})
    """
    config, params = dict(config or {}), dict(params or {})
    check_settings(config, params)
    return dataclasses.replace(mode, config=mode.config.replace(**config),
                               params=mode.params._replace(**params))


def with_fig7_grid(mode: Mode, mu_g) -> Mode:
    """``mode`` with Fig 7a's ground frictions replaced by ``mu_g`` (each in [0, 1], at most
    two decimals: a job's key names it as ``mug0.12``).

    Example::

        with_fig7_grid(FULL, (0.12, 0.14, 0.16, 0.18))
    """
    vals = tuple(float(m) for m in mu_g)
    if not vals:
        raise ValueError("the Fig 7a grid needs at least one mu_g")
    bad = [m for m in vals if not (0.0 <= m <= 1.0) or abs(round(m, 2) - m) > 1e-12]
    if bad:
        raise ValueError(f"Fig 7a mu_g values must lie in [0, 1] with at most two decimals "
                         f"(job keys name them as mug0.12), got {bad}")
    if len({f"{m:.2f}" for m in vals}) != len(vals):
        raise ValueError(f"Fig 7a mu_g values must be distinct, got {list(vals)}")
    return dataclasses.replace(mode, fig7_mu_g=tuple(sorted(vals)))


def with_fig7b_duration(mode: Mode, seconds: float) -> Mode:
    """``mode`` with Fig 7b's decays run for ``seconds`` [s] (> 0) before their recording.

    Example::

        with_fig7b_duration(FULL, 90.0)  # FULL's own: 40 s (docs/MODEL.md, choices)
    """
    seconds = float(seconds)
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"the Fig 7b decay duration must be a finite number of seconds > 0, "
                         f"got {seconds}")
    return dataclasses.replace(mode, decay_duration=seconds)


def jobs(mode: Mode, seeds: int = 1) -> list[Job]:
    """Every job of the reproduction in run order (scenario 1 before the transition).

    Args:
      mode: :data:`FULL` or :data:`QUICK`.
      seeds: packing seeds 0 .. seeds - 1; the jobs of seed s > 0 are seed 0's with key suffix
        ``_seed<s>`` (and a transition that starts from that seed's scenario 1).
    """
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be an integer >= 1, got {seeds!r}")
    base = _seed0_jobs(mode)
    return base + [_replica(j, s) for s in range(1, seeds) for j in base]


def _replica(job: Job, seed: int) -> Job:
    """``job`` with packing seed ``seed`` (its key and its dependency suffixed ``_seed<s>``)."""
    spec = dataclasses.replace(job.spec, seed=seed, name=f"{job.spec.name}, seed {seed}")
    return job._replace(key=f"{job.key}_seed{seed}", spec=spec, base=job.key,
                        depends=None if job.depends is None else f"{job.depends}_seed{seed}")


def _seed0_jobs(mode: Mode) -> list[Job]:
    out = []
    for n, sc in SCENARIOS.items():
        rep = sc.paper
        out.append(Job(
            f"scenario_{n}", "scenario",
            _spec(mode, f"scenario {n}", sc.eta_a, sc.eta_f, sc.ground_friction, sc.start),
            dict(shape=rep.shape, slip_velocity=rep.slip_velocity,
                 surface_velocity=rep.surface_velocity, bond_fraction=PAPER_BONDS[n],
                 flow_height=PAPER_FLOW_HEIGHT.get(n),
                 layer_height=PAPER_LAYER_HEIGHT.get(n), note=rep.note)))
    eta_a, eta_f = 10.0, 0.1
    for v_ini in (0.0, 1.0):
        for mu in mode.fig7_mu_g:
            if v_ini == 0.0:
                paper = (dict(mean_velocity=20.0, note="moves below mu_g ~ 0.09, then ~20 m/s")
                         if mu < 0.09 else dict(mean_velocity=0.0, shape="stopped",
                                                note="does not start for mu_g >= 0.09"))
            else:
                if mu > 0.4:
                    paper = dict(mean_velocity=0.0, shape="stopped", note="stops above mu_g 0.4")
                elif mu < 0.01:
                    paper = dict(mean_velocity=20.0, note="as without V_ini below mu_g 0.01")
                else:
                    paper = dict(note="slow plug window 0.01 <= mu_g <= 0.4 (values not in text)")
            out.append(Job(
                f"fig7a_v{v_ini:g}_mug{mu:.2f}", "fig7a",
                _spec(mode, f"fig7a V_ini={v_ini:g} mu_g={mu:.2f}", eta_a, eta_f, mu,
                      Start(v_ini=v_ini)), paper))
    for v_ini in mode.decay_v_ini:
        out.append(Job(
            f"fig7b_v{v_ini:g}", "fig7b",
            _spec(mode, f"fig7b V_ini={v_ini:g} mu_g=0.35", eta_a, eta_f, 0.35, Start(v_ini=v_ini),
                  fixed=mode.decay_duration),
            dict(mean_velocity=2.0, shape="plug", note="decays to ~2 m/s (Fig 7b)")))
    s7 = SCENARIOS[7]
    ramp = mode.ramp_duration
    out.append(Job(
        "fig10_transition", "fig10",
        _spec(mode, "fig10 transition (scenario 1 -> 7)", s7.eta_a, s7.eta_f,
              s7.ground_friction, Start(), fixed=ramp + mode.hold_duration),
        dict(shape="plug", slip_velocity=2.0, surface_velocity=2.0, mean_velocity=2.0,
             bond_fraction=PAPER_BONDS[7],
             note="ends at scenario 7's parameters: plug ~2 m/s (paper compares Fig 10b with "
                  "the field data; its DEM curves are not given in the text)"),
        depends="scenario_1",
        extra=dict(ramp_duration=ramp, hold_duration=mode.hold_duration,
                   profile_window=mode.profile_window, ramped=["bond_strength", "bond_force",
                                                           "ground_friction"])))
    return out
