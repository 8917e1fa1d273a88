"""The steady flow that ``snowjax fit --quick`` starts from: ``data/fit_quick_start.nc``.

A 0.96 m long, 2.5 m deep column (the full depth, so the flow reaches the field profiles'
speeds; a third of the full length, so a fit takes minutes), run to steady state at the
full-size front fit's (eta_a, eta_f, mu_g) with the fit's smooth rule. Remake it with::

    python -m inversion.quick_start [--out data/fit_quick_start.nc] [--overwrite]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .profiles import DATA_DIR

QUICK_COLUMN = dict(length=0.96, height=2.5)
"""The quick fit's column [m]: full depth, a third of the full length."""

QUICK_START = DATA_DIR / "fit_quick_start.nc"
"""The shipped steady state (final particle state of :func:`quick_start_spec`)."""

QUICK_START_PARAMETERS = (0.150, 2.86, 0.338)
"""(eta_a, eta_f, mu_g) of the steady state: the full-size front fit (docs/RESULTS.md)."""


def quick_start_spec():
    """The :class:`snowjax.spec.RunSpec` whose final state is :data:`QUICK_START`."""
    from snowjax.params import Config
    from snowjax.setup import Start
    from snowjax.spec import RunSpec

    eta_a, eta_f, mu_g = QUICK_START_PARAMETERS
    return RunSpec(config=Config(**QUICK_COLUMN), rule="smooth", width=0.05, eta_a=eta_a,
                   eta_f=eta_f, ground_friction=mu_g, start=Start(v_ini=1.0), t_min=20.0,
                   t_max=150.0, record_duration=5.0, steady_window=10.0, seed=0,
                   name="fit quick start")


def make_quick_start(out: str | Path = QUICK_START, overwrite: bool = False,
                     progress: bool = True):
    """Run :func:`quick_start_spec` to steady state and write it, final state included, to
    ``out``; returns the Dataset written. Resumes an interrupted run."""
    from snowjax.io import add_final_state
    from snowjax.rollout import Record
    from snowjax.run import run_to_file

    _, ds = run_to_file(quick_start_spec(), out, progress=progress, overwrite=overwrite,
                        record=Record(state=True),
                        finish=lambda res, ds: add_final_state(ds, res.final_state,
                                                               res.final_mobile))
    return ds


def quick_initial():
    """The shipped steady state as a :class:`snowjax.engine.WarmStart` (the quick fit's start).

    Raises FileNotFoundError naming the command that makes it when the file is missing."""
    from snowjax.io import read_result, warm_start_from_dataset

    if not QUICK_START.is_file():
        raise FileNotFoundError(f"{QUICK_START} is missing; make it with "
                                "`python -m inversion.quick_start` (minutes)")
    return warm_start_from_dataset(read_result(QUICK_START, attrs=()), str(QUICK_START))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=QUICK_START)
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    ds = make_quick_start(a.out, overwrite=a.overwrite)
    print(f"{a.out}: status {ds.attrs['status']}, steady at t = {ds.attrs['steady_time_s']:.3g} s"
          f", flow height {ds.attrs.get('flow_height_m', float('nan')):.3g} m")


if __name__ == "__main__":
    main()
