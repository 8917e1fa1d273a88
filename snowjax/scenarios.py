"""The paper's seven scenarios (Table 2) as named presets, and what the paper reports for them.

Start options follow the paper's text. Where the text is inconsistent it is noted: the Fig 4
caption gives V_ini = 1 m/s and mu_g = 0.5 for the (eta_a, eta_f) map that contains scenarios
1-4, while the text says scenario 4 is "initialized like scenarios 1, 2 and 3: no initial bonding
and no initial velocity". snowjax uses V_ini = 1 m/s for scenarios 1-4 (the caption): on a 25 deg
slope, close to the 26.6 deg friction angle, a column at rest need not start at all.
"""

from __future__ import annotations

from typing import NamedTuple

from .params import ParameterError
from .setup import Start

__all__ = ["Scenario", "SCENARIOS", "get_scenario", "PaperReport"]


class PaperReport(NamedTuple):
    """Numbers the paper reports for a scenario (None where it reports none)."""

    shape: str
    slip_velocity: float | None  # m/s, at the base
    surface_velocity: float | None  # m/s
    note: str


class Scenario(NamedTuple):
    number: int
    eta_a: float
    eta_f: float
    ground_friction: float
    start: Start
    description: str
    paper: PaperReport


SCENARIOS = {
    1: Scenario(1, 0.1, 10.0, 0.5, Start(v_ini=1.0), "cold loose snow (cohesionless)",
                PaperReport("Bagnold", 7.0, 33.0, "slip ~7 m/s, surface ~33 m/s; no bonds")),
    2: Scenario(2, 10.0, 10.0, 0.5, Start(v_ini=1.0), "slush",
                PaperReport("Bagnold", 5.0, 25.0, "Bagnold, slower: 5 to 25 m/s; many bonds")),
    3: Scenario(3, 2.2, 0.9, 0.5, Start(v_ini=1.0), "warm cohesive snow",
                PaperReport("two-layer", 1.6, 4.9,
                            "1.6-4.4 m/s below 1 m, 4.4-4.9 m/s above")),
    4: Scenario(4, 0.1, 0.1, 0.5, Start(v_ini=1.0), "cold loose snow, strong bonds",
                PaperReport("Bagnold", 6.0, 32.0, "Bagnold 6 to 32 m/s, few bonds")),
    5: Scenario(5, 0.1, 0.1, 0.5, Start(v_ini=5.0, bonded=True), "cold slab (initially bonded)",
                PaperReport("slab", 6.0, 12.5,
                            "0.6 m sheared layer 6-12.5 m/s under an intact slab at 12.5 m/s")),
    6: Scenario(6, 0.1, 0.1, 0.5, Start(v_ini=0.0, sheared=True, v_shear=10.0, bonded=True),
                "fractured cold slab (bonded, sheared start V = 10 y/H)",
                PaperReport("Bagnold", 6.0, 19.0, "Bagnold 6 to 19 m/s")),
    7: Scenario(7, 10.0, 0.1, 0.35, Start(v_ini=10.0), "warm plug",
                PaperReport("plug", 2.0, 2.0, "plug, about 2 m/s, constant over depth")),
}


def get_scenario(number: int) -> Scenario:
    try:
        return SCENARIOS[int(number)]
    except (KeyError, ValueError, TypeError):
        raise ParameterError(
            f"unknown scenario {number!r}; the paper's scenarios are 1 to 7"
        ) from None
