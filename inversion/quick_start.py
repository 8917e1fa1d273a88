"""The steady flows that ``snowjax fit --quick`` starts from, one per default profile.

A 0.96 m long, 2.5 m deep column (the full depth, so the flow reaches the field profiles'
speeds; a third of the full length, so a fit takes minutes), run to steady state with the
fit's smooth rule: for the front at the full-size front fit's (eta_a, eta_f, mu_g)
(``data/fit_quick_start.nc``), for the tail at scenario 7's, the paper's plug
(``data/fit_quick_tail_start.nc``). Remake them with::

    python -m inversion.quick_start [--target front|tail] [--seed 0|1|2|3] [--overwrite]
    python -m inversion.quick_start --target tail --seed 4 --out tail_seed4.nc  # another packing

Packings 1-3 of each are shipped too (``*_seed1.nc`` ...): the quick fit's packing term.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .profiles import DATA_DIR

QUICK_COLUMN = dict(length=0.96, height=2.5)
"""The quick fit's column [m]: full depth, a third of the full length."""

QUICK_STARTS = {"front": DATA_DIR / "fit_quick_start.nc",
                "tail": DATA_DIR / "fit_quick_tail_start.nc"}
"""The shipped steady states by default profile (final particle state of
:func:`quick_start_spec`)."""

QUICK_PACKINGS = (1, 2, 3)
"""The other packings shipped for each target (``data/fit_quick_start_seed1.nc``, ...,
``data/fit_quick_tail_start_seed3.nc``): the same runs on packing seeds 1-3, the starts of the
quick fit's packing term (:mod:`inversion.packings`)."""

QUICK_START_PARAMETERS = {"front": (0.150, 2.86, 0.338), "tail": (10.0, 0.1, 0.35)}
"""(eta_a, eta_f, mu_g) of each steady state: the full-size front fit (docs/RESULTS.md) and
scenario 7 (the paper's match of the tail; ``tests/test_quick_start.py`` checks the copy)."""

_V_INI = {"front": 1.0, "tail": 10.0}  # m/s: scenario 1's and scenario 7's initial velocity


def quick_start_path(target: str = "front", seed: int = 0) -> Path:
    """The shipped file of ``target``'s steady state on packing ``seed`` (0 or one of
    :data:`QUICK_PACKINGS`)."""
    path = QUICK_STARTS[check_target(target)]
    if seed == 0:
        return path
    if seed not in QUICK_PACKINGS:
        raise ValueError(f"packing {seed}: the shipped quick starts are packings 0 and "
                         f"{', '.join(map(str, QUICK_PACKINGS))}")
    return path.with_name(f"{path.stem}_seed{seed}.nc")


def check_target(target: str) -> str:
    """``target`` if it names a shipped state (``"front"`` or ``"tail"``); else ValueError."""
    if target not in QUICK_STARTS:
        raise ValueError(f"the quick fit's target must be one of {sorted(QUICK_STARTS)}, "
                         f"got {target!r}")
    return target


def target_for(profile: str) -> str:
    """The shipped state a profile's quick fit starts from by default: ``"tail"`` for the
    default ``tail`` profile, ``"front"`` for every other (``snowjax fit --quick-from``)."""
    return "tail" if profile == "tail" else "front"


def quick_start_spec(target: str = "front", seed: int = 0):
    """The :class:`snowjax.spec.RunSpec` whose final state is ``QUICK_STARTS[target]``.

    Args:
      target: ``"front"`` or ``"tail"``.
      seed: packing seed; the shipped states are seed 0's, the quick fit's packing (another
        seed's state starts ``snowjax fit --quick --seed N --warm-from FILE``).

    Example::

        spec = quick_start_spec("tail")  # scenario 7 on the quick column
    """
    from snowjax.params import Config
    from snowjax.setup import Start
    from snowjax.spec import RunSpec

    eta_a, eta_f, mu_g = QUICK_START_PARAMETERS[check_target(target)]
    name = "fit quick start" if target == "front" else f"fit quick start ({target})"
    name += f" (seed {seed})" if seed else ""
    return RunSpec(config=Config(**QUICK_COLUMN), rule="smooth", width=0.05, eta_a=eta_a,
                   eta_f=eta_f, ground_friction=mu_g, start=Start(v_ini=_V_INI[target]),
                   t_min=20.0, t_max=150.0, record_duration=5.0, steady_window=10.0, seed=seed,
                   name=name)


def make_quick_start(out: str | Path | None = None, overwrite: bool = False,
                     progress: bool = True, target: str = "front", seed: int = 0):
    """Run :func:`quick_start_spec` to steady state and write it, final state included.

    Args:
      out: the result file; default the shipped one (:func:`quick_start_path`; seeds 0-3
        only). A shipped file of another packing is refused.
      overwrite: run again over a finished file. progress: a progress line.
      target: ``"front"`` or ``"tail"``. seed: packing seed.

    Returns the Dataset written. Resumes an interrupted run.

    Example::

        make_quick_start("tail_seed1.nc", target="tail", seed=1)  # about 20 s on 2 cores
    """
    from snowjax.io import add_final_state
    from snowjax.rollout import Record
    from snowjax.run import run_to_file

    check_target(target)
    if out is None and seed not in (0, *QUICK_PACKINGS):
        raise ValueError(f"seed {seed}: give an output file (the shipped states are packings "
                         f"0, {', '.join(map(str, QUICK_PACKINGS))})")
    out = quick_start_path(target, seed) if out is None else Path(out)
    shipped = {quick_start_path(t, n).resolve(): n for t in QUICK_STARTS
               for n in (0, *QUICK_PACKINGS)}
    if shipped.get(out.resolve(), seed) != seed:
        raise ValueError(f"seed {seed}: give another output file than {out} (it holds "
                         f"packing {shipped[out.resolve()]}'s shipped state)")
    _, ds = run_to_file(quick_start_spec(target, seed), out, progress=progress,
                        overwrite=overwrite, record=Record(state=True),
                        finish=lambda res, ds: add_final_state(ds, res.final_state,
                                                               res.final_mobile))
    return ds


def quick_initial(target: str = "front", seed: int = 0):
    """A shipped steady state as a :class:`snowjax.engine.WarmStart` (the quick fit's start).

    Args:
      target: ``"front"`` or ``"tail"``. seed: its packing, 0 or one of
        :data:`QUICK_PACKINGS`.

    Raises FileNotFoundError naming the command that makes it when the file is missing.

    Example::

        ws = quick_initial("tail")  # ws.time: s, ws.position: [N, 2] m
    """
    from snowjax.io import read_result, warm_start_from_dataset

    path = quick_start_path(target, seed)
    if not path.is_file():
        more = f" --seed {seed}" if seed else ""
        raise FileNotFoundError(f"{path} is missing; make it with "
                                f"`python -m inversion.quick_start --target {target}{more}` "
                                "(minutes)")
    return warm_start_from_dataset(read_result(path, attrs=()), str(path))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", choices=sorted(QUICK_STARTS), default="front")
    ap.add_argument("--out", type=Path, default=None,
                    help="default: data/fit_quick_start.nc (front), "
                         "data/fit_quick_tail_start.nc (tail)")
    ap.add_argument("--seed", type=int, default=0, help="packing seed (default file: the "
                    "shipped one for 0-3; others need --out)")
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    try:
        out = quick_start_path(a.target, a.seed) if a.out is None else a.out
        ds = make_quick_start(out, overwrite=a.overwrite, target=a.target, seed=a.seed)
    except ValueError as e:
        ap.error(str(e))
    print(f"{out}: status {ds.attrs['status']}, steady at t = {ds.attrs['steady_time_s']:.3g} s"
          f", flow height {ds.attrs.get('flow_height_m', float('nan')):.3g} m")


if __name__ == "__main__":
    main()
