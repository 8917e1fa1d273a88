"""The ``snowjax`` command line (typer: typed options, help text and shell completion for free).

    snowjax run --scenario 1 --out s1.nc          # a paper scenario at full size
    snowjax run --eta-a 1 --eta-f 1 --mu-g 0.4 --out custom.nc --quick
    snowjax run --from s1.nc --out again.nc       # rerun from a result file alone
    snowjax plot s1.nc --out s1.png
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="snowjax: differentiable 2D DEM of dense snow avalanches.")



@app.callback()
def _every_command():
    """snowjax: differentiable 2D DEM of dense snow avalanches."""
    from .cache import enable_compilation_cache

    enable_compilation_cache()  # the next command starts without recompiling (snowjax.cache)


QUICK_CONFIG = dict(length=0.96, height=0.8)
QUICK_TIMES = dict(t_min=1.0, t_max=3.0, record_duration=1.0, steady_window=1.0)


def quick_spec(spec):
    """A small, short version of a run (~130 disks, a few seconds of flow) for tests and CI."""
    cfg = spec.config.replace(**QUICK_CONFIG)
    return dataclasses.replace(spec, config=cfg, **QUICK_TIMES)


def host_devices(n: int) -> None:
    """Ask XLA for ``n`` host CPU devices (must precede the first use of the JAX backend)."""
    import os

    if n > 0:
        flag = f"--xla_force_host_platform_device_count={n}"
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()


def with_settings(spec, items, own=(("dtype", "--dtype float32|float64"),)):
    """``spec`` under the reading of ``--set`` items KEY=VALUE (Config or params.KEY fields);
    ValueError for an unknown field, one that each run sets itself, or one that the command
    has its own option for (``own``: (field, option) pairs)."""
    from .params import check_settings
    from .readings import parse_settings

    cfg, par = parse_settings(items or [])
    for key, option in own:
        if key in cfg:
            raise ValueError(f"--set {key}=...: give it with {option}")
    check_settings(cfg, par)
    return dataclasses.replace(spec, config=spec.config.replace(**cfg),
                               params=spec.params._replace(**par))


def _fail(msg: str) -> None:
    typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


@app.command()
def run(
    out: Path = typer.Option(..., "--out", help="output netCDF file"),
    scenario: int = typer.Option(None, "--scenario", help="paper scenario 1..7 (Table 2)"),
    eta_a: float = typer.Option(None, "--eta-a", help="aggregation number eta_a, in (0, inf)"),
    eta_f: float = typer.Option(None, "--eta-f", help="fragmentation number eta_f, in (0, inf)"),
    mu_g: float = typer.Option(None, "--mu-g", help="ground friction, in [0, 1]"),
    v_ini: float = typer.Option(None, "--v-ini", help="uniform initial velocity [m/s]"),
    seed: int = typer.Option(0, "--seed", help="packing seed"),
    rule: str = typer.Option("exact", "--rule", help="bond rule: exact | smooth"),
    width: float = typer.Option(0.05, "--width", help="smooth-rule relative width"),
    dtype: str = typer.Option("float32", "--dtype", help="float32 | float64"),
    dt: float = typer.Option(None, "--dt", help="time step [s] (default 1e-4)"),
    time_step: str = typer.Option("fixed", "--time-step", help="fixed (--dt) | pfc-auto (PFC's "
                                  "automatic rule, 1.72e-4 s with the defaults)"),
    t_max: float = typer.Option(None, "--t-max", help="longest transient before recording [s]"),
    quick: bool = typer.Option(False, "--quick", help="small system, short run (CI-sized)"),
    from_file: Path = typer.Option(None, "--from", help="rerun the spec stored in a result file"),
    overwrite: bool = typer.Option(False, "--overwrite", help="run again even if OUT holds a "
                                   "finished run (an interrupted one is resumed without it)"),
    checkpoint_every: float = typer.Option(300.0, "--checkpoint-every", help="wall seconds "
                                           "between checkpoints (OUT.checkpoint)"),
    settings: list[str] = typer.Option(None, "--set", help="a reading: KEY=VALUE for a Config "
                                       "field (bond_moment_factor=0.5, bonded_dashpot=linear+"
                                       "bond) or params.KEY=VALUE (params.stiffness_ratio=2); "
                                       "repeatable; dt, time_step and dtype have their own "
                                       "options"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
):
    """Run one flow to steady state, record 10 s and write the profiles as netCDF.

    SIGTERM and Ctrl-C write OUT with status "interrupted"; the same command resumes it (from
    the last checkpoint after a kill)."""
    from .checkpoint import CheckpointError
    from .io import read_result, spec_from_dataset
    from .params import ParameterError
    from .rollout import SimulationError
    from .run import Done, RunSpec, run_to_file
    from .scenarios import get_scenario
    from .setup import Start

    if not checkpoint_every > 0:
        _fail(f"--checkpoint-every must be > 0 s, got {checkpoint_every}")
    if dtype == "float64":  # before any JAX array exists
        import jax

        jax.config.update("jax_enable_x64", True)
    try:
        if from_file is not None:
            spec = spec_from_dataset(read_result(from_file, attrs=("snowjax_spec",)))
        elif scenario is not None:
            sc = get_scenario(scenario)
            spec = RunSpec(eta_a=sc.eta_a, eta_f=sc.eta_f, ground_friction=sc.ground_friction,
                           start=sc.start, name=f"scenario {sc.number}")
        else:
            spec = RunSpec()
        if quick:  # first, so that explicit options below override the quick defaults
            spec = quick_spec(spec)
            spec = dataclasses.replace(spec, name=spec.name + " (quick)")
        changes = {}
        if eta_a is not None:
            changes["eta_a"] = eta_a
        if eta_f is not None:
            changes["eta_f"] = eta_f
        if mu_g is not None:
            changes["ground_friction"] = mu_g
        if v_ini is not None:
            changes["start"] = spec.start._replace(v_ini=v_ini)
        if t_max is not None:
            changes["t_max"] = t_max
            changes["t_min"] = min(spec.t_min, t_max)
        cfg_changes = {"dtype": dtype, "time_step": time_step}
        if dt is not None:
            if time_step != "fixed":
                _fail("--dt needs --time-step fixed (pfc-auto chooses the step itself)")
            cfg_changes["dt"] = dt
        changes["config"] = spec.config.replace(**cfg_changes)
        if from_file is None:
            changes.update(seed=seed, rule=rule, width=width)
        if scenario is None and from_file is None and (eta_a or eta_f or mu_g is not None):
            changes["name"] = "custom"
        spec = with_settings(dataclasses.replace(spec, **changes), settings,
                             own=(("dtype", "--dtype float32|float64"), ("dt", "--dt"),
                                  ("time_step", "--time-step")))
        _ = Start  # re-exported for --from specs
        result, ds = run_to_file(spec, out, progress=progress, overwrite=overwrite,
                                 checkpoint_every=checkpoint_every)
    except Done as e:
        typer.echo(str(e))
        return
    except (ParameterError, ValueError, CheckpointError) as e:
        _fail(str(e))
    except SimulationError as e:
        _fail(f"simulation failed: {e}")
    msg = (f"{spec.name}: {result.status}; {result.steps} steps in {result.wall_time:.1f} s "
           f"wall ({result.wall_time / max(result.steps, 1) * 1e6:.0f} us/step incl. set-up); "
           f"wrote {out}")
    if "velocity" in ds:
        import numpy as np

        v = ds["velocity"].values
        h = ds["height"].values
        ok = np.isfinite(v)
        if ok.any():
            top = ds.attrs.get("flow_height_m", np.nan)
            msg += (f"\n  velocity: {v[ok][0]:.2f} m/s at {h[ok][0]:.2f} m (lowest point), "
                    f"max {v[ok].max():.2f} m/s; flow height {top:.2f} m")
    typer.echo(msg)
    if result.status == "interrupted":
        typer.echo(f"interrupted at t = {result.times[-1] if result.times.size else 0:.4g} s; "
                   "run the same command again to resume")
        raise typer.Exit(130)


@app.command()
def plot(
    result: Path = typer.Argument(..., help="a result netCDF file from `snowjax run`, "
                                  "`snowjax sweep` or `snowjax fit`"),
    out: Path = typer.Option(None, "--out", help="PNG path (default: next to the result)"),
    compare: Path = typer.Option(None, "--compare", help="sweeps: a second sweep file (e.g. the "
                                 "exact rule at some members) drawn dashed"),
):
    """Figures of a result: profiles next to the paper's values (run), the Fig 4-like grid and
    regime map (sweep), or the fitted profile over the data (fit)."""
    from .io import FileError, read_result
    from .plot import plot_result
    from .scenarios import SCENARIOS

    try:
        ds = read_result(result)
        other = read_result(compare, attrs=("snowjax_sweep",)) if compare is not None else None
    except FileError as e:
        _fail(str(e))
    out = out or result.with_suffix(".png")
    if "eta_a" in ds.dims:
        from .regimes import plot_sweep

        typer.echo(f"wrote {plot_sweep(ds, out, compare=other)}")
        return
    if "snowjax_fit" in ds.attrs:
        from .plot import plot_fit

        typer.echo(f"wrote {plot_fit(ds, out)}")
        return
    paper = None
    title = ds.attrs.get("title", "")
    for sc in SCENARIOS.values():
        if f"scenario {sc.number}" in title:
            paper = sc.paper
    plot_result(ds, out, paper=paper)
    typer.echo(f"wrote {out}")


def main():  # pragma: no cover
    sys.exit(app())


@app.command()
def reproduce(
    out: Path = typer.Option(..., "--out", help="output directory (created; resumable)"),
    quick: bool = typer.Option(False, "--quick", help="small column, short runs (CI-sized)"),
    only: str = typer.Option(None, "--only", help="comma-separated job keys or studies "
                             "(scenario, fig7a, fig7b, fig10), e.g. 'scenario_1,fig10'"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
    batch_size: int = typer.Option(8, "--batch-size", help="members per compiled batch for the "
                                   "Fig 7 jobs (1: one by one)"),
    devices: int = typer.Option(0, "--cpu-devices", help="host CPU devices to split the "
                                "batches over (0: JAX's default)"),
    seeds: int = typer.Option(1, "--seeds", help="packing seeds 0..N-1 per job; table.csv "
                              "gives means and <column>_spread (std over seeds)"),
    settings: list[str] = typer.Option(None, "--set", help="a reading: KEY=VALUE for a Config "
                                       "field (bond_formation=after-breakage, time_step=pfc-auto"
                                       ", bond_moment_factor=0.5, bonded_dashpot=linear+bond, "
                                       "dt=5e-5) or params.KEY=VALUE (params.stiffness_ratio=2); "
                                       "repeatable; use a directory per reading"),
    fig7_mu_g: str = typer.Option(None, "--fig7-mu-g", help="Fig 7a's ground frictions instead "
                                  "of the paper's grid, e.g. 0.12,0.14,0.16 (two decimals at "
                                  "most; use a directory per grid)"),
    fig7b_duration: float = typer.Option(None, "--fig7b-duration", help="seconds of Fig 7b's "
                                         "decays before their recording (default 40, a "
                                         "reading of the paper; use a directory per duration)"),
):
    """Reproduce the paper: scenarios 1-7, Fig 7 and Fig 10; netCDF, figures, table.csv/md."""
    if batch_size < 1:
        _fail(f"--batch-size must be >= 1, got {batch_size}")
    if seeds < 1:
        _fail(f"--seeds must be >= 1, got {seeds}")
    if devices < 0:
        _fail(f"--cpu-devices must be >= 0, got {devices}")
    host_devices(devices)
    from .catalogue import FULL, QUICK, with_fig7_grid, with_fig7b_duration, with_reading
    from .readings import parse_settings
    from .reproduce import reproduce as run_all

    keys = [k.strip() for k in only.split(",") if k.strip()] if only else None
    grid = _floats(fig7_mu_g, "fig7-mu-g") if fig7_mu_g is not None else None
    try:
        cfg, par = parse_settings(settings or [])
        mode = with_reading(QUICK if quick else FULL, cfg, par)
        if grid is not None:
            mode = with_fig7_grid(mode, grid)
        if fig7b_duration is not None:
            mode = with_fig7b_duration(mode, fig7b_duration)
        summary = run_all(out, mode=mode, only=keys, progress=progress, log=typer.echo,
                          batch_size=batch_size, seeds=seeds)
    except ValueError as e:
        _fail(str(e))
    if summary.interrupted:
        raise typer.Exit(130)


def _floats(text: str, name: str) -> tuple:
    try:
        vals = tuple(float(v) for v in text.replace(" ", "").split(",") if v)
    except ValueError:
        _fail(f"--{name} must be a comma-separated list of numbers, got {text!r}")
    if not vals:
        _fail(f"--{name} needs at least one value")
    return vals


@app.command()
def sweep(
    out: Path = typer.Option(..., "--out", help="output netCDF file (resumed if it exists)"),
    eta_a: str = typer.Option(None, "--eta-a", help="aggregation numbers, e.g. 0.1,1,10"),
    eta_f: str = typer.Option(None, "--eta-f", help="fragmentation numbers, e.g. 0.1,1,10"),
    mu_g: str = typer.Option("0.5", "--mu-g", help="ground frictions, e.g. 0.3,0.5"),
    points: str = typer.Option(None, "--points", help="a list of members instead of a grid: "
                               "'eta_a,eta_f,mu_g;eta_a,eta_f,mu_g;...' (the other cells of "
                               "their grid stay 'not-requested')"),
    rule: str = typer.Option("smooth", "--rule", help="bond rule: exact | smooth"),
    width: float = typer.Option(0.05, "--width", help="smooth-rule relative width"),
    v_ini: float = typer.Option(1.0, "--v-ini", help="uniform initial velocity [m/s]"),
    seed: int = typer.Option(0, "--seed", help="packing seed (one packing for all members)"),
    batch_size: int = typer.Option(8, "--batch-size", help="members per compiled batch"),
    dtype: str = typer.Option("float32", "--dtype", help="float32 | float64"),
    t_max: float = typer.Option(None, "--t-max", help="longest transient [s]"),
    record_interval: float = typer.Option(None, "--record-interval", help="snapshot step [s]"),
    record_duration: float = typer.Option(None, "--record-duration", help="recording [s]"),
    t_min: float = typer.Option(None, "--t-min", help="shortest transient [s]"),
    steady_window: float = typer.Option(None, "--steady-window",
                                        help="kinetic-energy steadiness window [s]"),
    length: float = typer.Option(None, "--length", help="periodic cell length [m]"),
    height: float = typer.Option(None, "--height", help="packed column height [m]"),
    quick: bool = typer.Option(False, "--quick", help="small system, short runs (CI-sized)"),
    scheduler: str = typer.Option(None, "--scheduler", help="Dask scheduler address (e.g. "
                                  "tcp://127.0.0.1:8786) to run the batches on; default: in "
                                  "this process"),
    warm_start: bool = typer.Option(False, "--warm-start", help="start later members from the "
                                    "nearest finished member's final state (changes the start "
                                    "condition; in-process only)"),
    devices: int = typer.Option(0, "--cpu-devices", help="split the batch over this many host "
                                "CPU devices (0: as configured by XLA_FLAGS)"),
    max_batches: int = typer.Option(None, "--max-batches", hidden=True,
                                    help="stop after this many batches (tests)"),
    fixed_batches: bool = typer.Option(False, "--fixed-batches", help="run fixed batches, "
                                       "each until its slowest member is done, instead of "
                                       "refilling a slot as soon as its member finishes"),
    settings: list[str] = typer.Option(None, "--set", help="a reading, shared by every member: "
                                       "KEY=VALUE for a Config field (bond_moment_factor=0.5) "
                                       "or params.KEY=VALUE (params.stiffness_ratio=2); "
                                       "repeatable; applied after the other options"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
):
    """Sweep eta_a x eta_f x mu_g on one packing, batched; writes one Dataset with dimensions
    (eta_a, eta_f, mu_g, height) and a per-member status, rewritten as members finish."""

    host_devices(devices)
    from .params import ParameterError
    from .setup import Start
    from .spec import RunSpec
    from .sweep import SweepSpec, run_sweep

    try:
        spec = RunSpec(start=Start(v_ini=v_ini), seed=seed, rule=rule, width=width,
                       name="sweep")
        spec = dataclasses.replace(spec, config=spec.config.replace(dtype=dtype))
        if quick:
            spec = quick_spec(spec)
        geometry = {k: v for k, v in (("length", length), ("height", height)) if v is not None}
        if geometry:
            spec = dataclasses.replace(spec, config=spec.config.replace(**geometry))
        changes = {}
        if t_max is not None:
            changes.update(t_max=t_max, t_min=min(spec.t_min, t_max))
        if record_interval is not None:
            changes.update(record_interval=record_interval)
        if record_duration is not None:
            changes.update(record_duration=record_duration)
        if t_min is not None:
            changes.update(t_min=t_min)
        if steady_window is not None:
            changes.update(steady_window=steady_window)
        spec = with_settings(dataclasses.replace(spec, **changes), settings)
        if spec.steady_window < 2 * spec.record_interval:
            spec = dataclasses.replace(spec, steady_window=2 * spec.record_interval)
        from .rules import make_rule

        make_rule(rule, width)
        if points is not None:
            if eta_a is not None or eta_f is not None:
                _fail("give either --points or --eta-a/--eta-f grids, not both")
            pts = [_floats(p, "points") for p in points.split(";") if p.strip()]
            sw = SweepSpec.from_points(pts, base=spec, batch_size=batch_size)
        elif eta_a is None or eta_f is None:
            _fail("give the grid with --eta-a and --eta-f (comma-separated), or --points")
        else:
            sw = SweepSpec(_floats(eta_a, "eta-a"), _floats(eta_f, "eta-f"),
                           _floats(mu_g, "mu-g"), base=spec, batch_size=batch_size)
        if dtype == "float64":
            import jax

            jax.config.update("jax_enable_x64", True)
        ds = run_sweep(sw, out=out, progress=progress, max_batches=max_batches,
                       scheduler=scheduler, warm_start=warm_start,
                       queue=not fixed_batches)
    except (ParameterError, ValueError) as e:
        _fail(str(e))
    status = [s for s in ds["status"].values.ravel() if s != "not-requested"]
    done = sum(1 for s in status if s not in ("pending", "interrupted"))
    typer.echo(f"sweep: {done}/{len(status)} members done "
               f"({sum(1 for s in status if s.startswith('failed'))} failed); wrote {out}")
    if "interrupted" in status:
        typer.echo("interrupted: run the same command again to resume")
        raise typer.Exit(130)


def small_fit_settings():
    """(RunSpec, FitSpec) of the CI-sized protocol for tests and benchmarks: a 0.96 m x 0.8 m
    column, 2 s from the cold start + 0.5 s averages (a non-steady flow; not a physical fit)."""
    from inversion.fit import FitSpec

    from .setup import Start
    from .spec import RunSpec

    base = RunSpec(rule="smooth", width=0.05, start=Start(v_ini=1.0), name="fit")
    base = dataclasses.replace(base, config=base.config.replace(length=0.96, height=0.8))
    # the short flows' misfit is noisy (nearby parameters give other realisations): a wide
    # smoothing (0.6 in ln eta / logit mu_g) and curvature step, three pairs per start
    return base, FitSpec(starts=((1.0, 1.0, 0.5), (0.3, 3.0, 0.35)), spinup=2.0, relax=0.3,
                         average=0.5, max_iter=6, patience=3, curvature_pairs=6, smoothing=0.6,
                         curvature_step=0.8, pairs=3, learning_rate=0.3)


def fit_settings(quick: bool, target: str = "front"):
    """(RunSpec, FitSpec) of ``snowjax fit``: full size with warm starts, every iteration
    started again from the initial state (``restart``), or the quick protocol: the same on a
    0.96 m x 2.5 m column (:data:`inversion.quick_start.QUICK_COLUMN`), started from the
    steady flow shipped for ``target`` (:func:`inversion.quick_start.quick_initial`).

    Args:
      quick: the quick column and protocol.
      target: ``"front"`` (a 1 s spin-up: each iterate 0.5 s, its members 0.5 s more, then a
        1 s average, from the fast sheared flow) or ``"tail"`` (a 20 s spin-up: each iterate
        14 s, its members 6 s more, then an 8 s average, from scenario 7's plug, which takes
        seconds to settle at new parameters; docs/INVERSION.md, "The quick tail"); only read
        when ``quick``.

    The claims' packing term (``FitSpec.packings``) runs on packings 1-3 from their shipped
    flows in quick mode (:func:`inversion.quick_start.quick_initial`), on 1-2 from their cold
    starts at full size.

    Example::

        base, spec = fit_settings(quick=True, target="tail")
    """
    from inversion.fit import FitSpec
    from inversion.quick_start import (
        QUICK_COLUMN,
        QUICK_PACKINGS,
        QUICK_START_PARAMETERS,
        check_target,
    )

    from .setup import Start
    from .spec import RunSpec

    base = RunSpec(rule="smooth", width=0.05, start=Start(v_ini=1.0), name="fit")
    if not quick:  # the packing term on two more packings, each from its cold start
        return base, FitSpec(warm_start=True, restart=True, spinup=60.0, relax=2.0,
                             average=5.0, max_iter=15, packings=(1, 2))
    base = dataclasses.replace(base, config=base.config.replace(**QUICK_COLUMN))
    if check_target(target) == "tail":  # scenario 7, and a second point in the plug band
        return base, FitSpec(warm_start=True, restart=True,
                             starts=(QUICK_START_PARAMETERS["tail"], (3.0, 0.05, 0.4)),
                             spinup=20.0, relax=6.0, average=8.0, max_iter=6, patience=3,
                             curvature_pairs=4, smoothing=0.15, pairs=2, learning_rate=0.15,
                             packings=QUICK_PACKINGS)
    return base, FitSpec(warm_start=True, restart=True,
                         starts=((0.3, 1.5, 0.3), (0.1, 5.0, 0.4)),
                         spinup=1.0, relax=0.5, average=1.0, max_iter=4, patience=3,
                         curvature_pairs=4, smoothing=0.3, pairs=2, learning_rate=0.3,
                         packings=QUICK_PACKINGS)


def _warm_state(path, option: str):
    """The final particle state in the result file ``path`` (``option`` names it in the error
    when the file is missing) as a :class:`snowjax.engine.WarmStart`."""
    from .io import read_result, warm_start_from_dataset

    if not Path(path).is_file():
        _fail(f"{option}: no such file {path}")
    return warm_start_from_dataset(read_result(path, attrs=()), str(path))


def _fit_packings(packings, packing_from, quick: bool, warm_from, target: str, seed: int,
                  default=()):
    """(seeds, {seed: WarmStart}) of ``snowjax fit --packings/--packing-from``: ``default``
    (the protocol's, :func:`fit_settings`) unless given, none with ``--warm-from`` unless
    given; exits with a message on a bad combination."""
    from inversion.packings import check_packings
    from inversion.quick_start import QUICK_PACKINGS, quick_initial, quick_start_path

    packing_from = list(packing_from or [])
    if packings is None:
        if packing_from:
            _fail("--packing-from needs --packings (the seed of each file, in order)")
        if warm_from is not None:
            typer.echo(f"fit: the claims hold for packing {seed} only (--warm-from: give "
                       "--packings and --packing-from for the packing term)")
            return (), {}
        seeds = tuple(n for n in default if n != seed)
    elif packings.strip().lower() == "none":
        if packing_from:
            _fail("--packing-from needs --packings other than 'none'")
        return (), {}
    else:
        values = _floats(packings, "packings")
        if not all(v >= 0 and v == int(v) for v in values):
            _fail(f"--packings must be packing seeds (integers >= 0) or 'none', got "
                  f"{packings!r}")
        seeds = check_packings(tuple(int(v) for v in values), seed)
    if packing_from:
        if len(packing_from) != len(seeds):
            _fail(f"--packing-from: {len(packing_from)} file(s) for the {len(seeds)} packings "
                  f"{seeds}: give one per packing, in order")
        states = {n: _warm_state(p, "--packing-from")
                  for n, p in zip(seeds, packing_from, strict=True)}
    elif quick and warm_from is None:
        missing = [n for n in seeds if n not in QUICK_PACKINGS]
        if missing:
            _fail(f"--packings {missing}: the shipped quick starts are packings "
                  f"{QUICK_PACKINGS}; give --packing-from for others")
        states = {n: quick_initial(target, n) for n in seeds}
        typer.echo(f"fit: packing term on packings {', '.join(map(str, seeds))}, from "
                   + ", ".join(str(quick_start_path(target, n).name) for n in seeds))
    elif warm_from is not None:
        _fail("--packings with --warm-from needs --packing-from: each packing's start (a cold "
              "start would not be the warm flow's)")
    else:
        states = {}
        typer.echo(f"fit: packing term on packings {', '.join(map(str, seeds))}, each from "
                   "its cold start")
    return seeds, states


@app.command()
def fit(
    profile: str = typer.Argument(..., help="profile file (CSV or netCDF, see data/README.md), "
                                  "or 'front' / 'tail' for the default VdlS #20173032 profiles"),
    out: Path = typer.Option(..., "--out", help="output netCDF file (resumed if it exists)"),
    quick: bool = typer.Option(False, "--quick", help="a 0.96 m long, full-depth column "
                               "started from the steady flow in data/fit_quick_start.nc "
                               "(the tail: scenario 7's plug in "
                               "data/fit_quick_tail_start.nc) (minutes)"),
    quick_from: str = typer.Option(None, "--quick-from", help="with --quick: the shipped "
                                   "steady flow (unless --warm-from) and the protocol: front "
                                   "(a fast sheared flow) | tail (a slow plug); default: tail "
                                   "for the 'tail' profile, front for every other"),
    png: Path = typer.Option(None, "--png", help="figure of the fit (default: OUT with .png)"),
    starts: str = typer.Option(None, "--starts", help="starts 'eta_a,eta_f,mu_g;...' (run "
                               "together as one batch)"),
    max_iter: int = typer.Option(None, "--max-iter", help="most optimiser iterations"),
    pairs: int = typer.Option(None, "--pairs", help="antithetic pairs per start and iteration"),
    smoothing: float = typer.Option(None, "--smoothing", help="Gaussian smoothing in ln eta / "
                                    "logit mu_g units"),
    seed: int = typer.Option(0, "--seed", help="packing seed"),
    noise_seed: int = typer.Option(None, "--noise-seed", help="seed of the smoothing draws "
                                   "(default 0); another seed is another run of the same fit"),
    height_mode: str = typer.Option("absolute", "--height-mode", help="absolute | normalised"),
    devices: int = typer.Option(2, "--cpu-devices", help="split each batch over this many host "
                                "CPU devices (0: as configured by XLA_FLAGS)"),
    warm_from: Path = typer.Option(None, "--warm-from", help="start every member from the final "
                                   "state in this result file (e.g. a `snowjax reproduce` "
                                   "scenario of the same column and seed) instead of the cold "
                                   "start"),
    spinup: float = typer.Option(None, "--spinup", help="seconds from the initial state to "
                                 "each iteration's average (--restart), or to the first one "
                                 "(--no-restart) (default: 60 s full, 1 s quick, 20 s "
                                 "quick tail)"),
    relax: float = typer.Option(None, "--relax", help="seconds each member runs at its new "
                                "parameters before its average (default: 2 s full, 0.5 s "
                                "quick, 6 s quick tail)"),
    average: float = typer.Option(None, "--average", help="seconds of each member's profile "
                                  "average (default: 5 s full, 1 s quick, 8 s quick "
                                  "tail)"),
    restart: bool = typer.Option(None, "--restart/--no-restart", help="start every iteration "
                                 "again from the initial state (each start's iterate spun up "
                                 "spinup - relax s, then its members relax), instead of each "
                                 "member continuing its slot's flow: the misfit is then a "
                                 "function of the parameters, not of the fit's path "
                                 "(path-dependent plugs; docs/INVERSION.md). Default: "
                                 "--restart"),
    redo_curvature: bool = typer.Option(False, "--redo-curvature", help="OUT is finished: run "
                                        "its curvature batch again, every member from the "
                                        "initial state with the full spin-up, and rewrite the "
                                        "best values and uncertainties (iterates kept)"),
    gradient: str = typer.Option("smooth", "--gradient", help="gradient estimator: smooth "
                                 "(antithetic pairs of the smoothed misfit) | ad (forward-mode "
                                 "tangents over windows of each member's flow; docs/INVERSION.md)"),
    ad_window: float = typer.Option(None, "--ad-window", help="AD window tau [s] (default "
                                    "0.032 s)"),
    ad_windows: int = typer.Option(None, "--ad-windows", help="AD windows per member (>= 2)"),
    scan: str = typer.Option(None, "--scan", help="score these points first and start from "
                             "the best ones (as many as there are starts): 'corners' (eta_a, "
                             "eta_f in {0.3, 3}, mu_g in {0.35, 0.55}) or "
                             "'eta_a,eta_f,mu_g;...'"),
    scan_keep: int = typer.Option(None, "--scan-keep", help="how many of the scan's best "
                                  "points start the fit (default: the protocol's number of "
                                  "starts, 3 full, 2 quick)"),
    packings: str = typer.Option(None, "--packings", help="other packing seeds 'N,M,...' "
                                 "whose flows at the best point widen the claims (the packing "
                                 "term, docs/INVERSION.md), or 'none'. Default: 1,2,3 with "
                                 "--quick (the shipped starts), 1,2 at full size (cold "
                                 "starts), none with --warm-from (give --packing-from)"),
    packing_from: list[Path] = typer.Option(None, "--packing-from", help="with --packings: "
                                            "the start of each of its packings, in order "
                                            "(a result file's final state, as --warm-from); "
                                            "repeat the option"),
    direction_slices: bool = typer.Option(True, "--direction-slices/--no-direction-slices",
                                          help="check each claimed direction's width on a "
                                          "slice of the misfit (docs/INVERSION.md)"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
):
    """Fit (eta_a, eta_f, mu_g) to a velocity profile; writes the iterates, the best values with
    *_std uncertainties and the profile's provenance to OUT, and a PNG of the fit."""

    host_devices(devices)
    from inversion.fit import fit as run_fit
    from inversion.profiles import ProfileError, load_target

    from .params import ParameterError
    from .plot import plot_fit

    try:
        prof = load_target(profile)
        if quick_from is not None and not quick:
            _fail("--quick-from needs --quick")
        if quick_from not in (None, "front", "tail"):
            _fail(f"--quick-from must be front or tail, got {quick_from!r}")
        if quick and warm_from is None and seed != 0:
            _fail(f"--quick --seed {seed} needs --warm-from: the shipped steady flows are "
                  "packing 0's; make packing "
                  f"{seed}'s with `python -m inversion.quick_start --target TARGET --seed "
                  f"{seed} --out FILE` and pass --warm-from FILE")
        from inversion.quick_start import target_for

        target = quick_from or target_for(profile)
        base, spec = fit_settings(quick, target)
        base = dataclasses.replace(base, seed=seed)
        changes = {"height_mode": height_mode, "gradient": gradient,
                   "direction_slices": direction_slices}
        if scan is None and scan_keep is not None:
            _fail("--scan-keep needs --scan")
        if scan is not None:
            from inversion.scan import scan_design

            if starts is not None:
                _fail("--starts and --scan both choose the starts: give one (--scan-keep N "
                      "sets how many of the scan's points start the fit)")
            points = scan_design(scan)
            keep = len(spec.starts) if scan_keep is None else scan_keep
            if not 1 <= keep <= len(points):
                _fail(f"--scan-keep must be in 1..{len(points)} (the scan's points), got {keep}")
            # the starts' values are the scan's to choose; until it has, its first points
            changes.update(scan=points, starts=points[:keep])
        if starts is not None:
            changes["starts"] = tuple(_floats(s, "starts") for s in starts.split(";") if s.strip())
        for name, v in (("max_iter", max_iter), ("pairs", pairs), ("smoothing", smoothing),
                        ("restart", restart), ("spinup", spinup), ("relax", relax),
                        ("average", average),
                        ("ad_window", ad_window), ("ad_windows", ad_windows),
                        ("seed", noise_seed)):
            if v is not None:
                changes[name] = v
        spec = dataclasses.replace(spec, **changes)
        if height_mode not in ("absolute", "normalised"):
            _fail(f"--height-mode must be 'absolute' or 'normalised', got {height_mode!r}")
        typer.echo(f"fit: profile {prof.name or profile} ({prof.method}); {len(spec.starts)} "
                   f"starts x {2 * spec.pairs} members per iteration, {spec.gradient} gradient"
                   + (f"; the starts: the best of {len(spec.scan)} scan points" if spec.scan
                      else "")
                   + (" [quick: a 0.96 m long column]" if quick else ""))
        initial, source = None, ""
        again = "; every iteration starts again from it (--restart)" if spec.restart else ""
        if warm_from is None and quick:
            from inversion.quick_start import QUICK_STARTS, quick_initial

            path = QUICK_STARTS[target]
            initial, source = quick_initial(target), str(path.relative_to(path.parents[1]))
            typer.echo(f"fit: every member starts from the steady flow in {source} "
                       f"(t = {initial.time:g} s), then {spec.spinup:g} s of spin-up"
                       + again)
        if warm_from is not None:
            initial = _warm_state(warm_from, "--warm-from")
            source = str(warm_from)
            typer.echo(f"fit: every member starts from the final state of {warm_from} "
                       f"(t = {initial.time:g} s), then {spec.spinup:g} s of spin-up"
                       + again)
        seeds, packing_initial = _fit_packings(packings, packing_from, quick, warm_from,
                                               target, seed, spec.packings)
        spec = dataclasses.replace(spec, packings=seeds)
        from .rollout import terminate_as_interrupt

        with terminate_as_interrupt():
            ds = run_fit(prof, base, spec, out=out, log=typer.echo, initial=initial,
                         progress=progress,
                         initial_source=source,
                         redo_curvature=redo_curvature, packing_initial=packing_initial)
    except (ProfileError, ParameterError, ValueError) as e:
        _fail(str(e))
    except KeyboardInterrupt:
        typer.echo(f"interrupted; the iterates so far are in {out} (rerun to resume)")
        raise typer.Exit(130) from None
    path = plot_fit(ds, png if png is not None else out.with_suffix(".png"))

    def stated(k):  # where the data leave k open, the prior box's interval says how open
        text = f"{k} = {float(ds[k]):.3g} +- {float(ds[k + '_std']):.2g}"
        if not math.isfinite(float(ds[k + "_std"])) and f"{k}_posterior_lo" in ds:
            text += (f" (prior box: 95 % in {float(ds[k + '_posterior_lo']):.3g} .. "
                     f"{float(ds[k + '_posterior_hi']):.3g})")
        return text

    typer.echo("fit: " + ", ".join(stated(k) for k in ("eta_a", "eta_f", "mu_g"))
               + f"; wrote {out} and {path}")


profile_app = typer.Typer(help="Import, convert and inspect velocity profiles (schema: "
                          "data/README.md).", no_args_is_help=True, add_completion=False)
app.add_typer(profile_app, name="profile")


@profile_app.command("import")
def profile_import(
    source_file: Path = typer.Argument(..., metavar="INPUT", help="a (digitised) CSV or "
                                       "netCDF profile"),
    out: Path = typer.Option(..., "--out", help="output file (.csv or .nc)"),
    name: str = typer.Option(None, "--name"),
    source: str = typer.Option(None, "--source", help="citation (required unless in the input "
                               "file)"),
    method: str = typer.Option(None, "--method", help="how the numbers were obtained (required "
                               "likewise)"),
    licence: str = typer.Option(None, "--licence"),
    avalanche: str = typer.Option(None, "--avalanche"),
    provenance: str = typer.Option(None, "--provenance", help="free text (replaces the "
                                   "input's); a note of the import is appended"),
    window: tuple[float, float] | None = typer.Option(None, "--window",
                                               metavar="T_START T_END",
                                               help="averaging window [s]"),
    dense_height: float = typer.Option(None, "--dense-height", metavar="M",
                                       help="top of the dense layer [m]"),
    default_std: float = typer.Option(None, "--default-std", metavar="M_S",
                                      help="spread for every point when the file has none "
                                      "[m/s]"),
    columns: str = typer.Option(None, "--columns", help="comma-separated column names in file "
                                "order, e.g. velocity,height"),
    sort: bool = typer.Option(False, "--sort", help="sort rows by height"),
):
    """Read a profile, attach its metadata and write it in the schema."""
    import dataclasses as dc
    import hashlib

    from inversion.profiles import ProfileError, load_profile, save_profile

    try:
        digest = hashlib.sha256(source_file.read_bytes()).hexdigest()[:16]
        prof = load_profile(
            source_file, name=name, source=source, method=method, licence=licence,
            avalanche=avalanche, provenance=provenance,
            window=None if not window or window[0] is None else tuple(window),
            dense_height_m=dense_height,
            default_std=default_std, columns=columns.split(",") if columns else None, sort=sort)
        note = (f"Imported with 'snowjax profile import' from {source_file.name} "
                f"(sha256 {digest}...).")
        prof = dc.replace(prof, provenance=f"{prof.provenance} {note}".strip())
        save_profile(prof, out)
    except (ProfileError, OSError) as err:
        _fail(str(err))
    typer.echo(f"wrote {out} ({prof.size} heights, method: {prof.method})")


@profile_app.command("show")
def profile_show(source_file: Path = typer.Argument(..., metavar="INPUT")):
    """Print a profile's metadata and rows."""
    from inversion.profiles import ProfileError, load_profile

    try:
        prof = load_profile(source_file)
    except (ProfileError, OSError) as err:
        _fail(str(err))
    meta = "\n".join(f"  {k}: {v}" for k, v in prof.metadata().items())
    rows = "\n".join(f"  {h:8.3f} m  {u:8.3f} +- {s:.3f} m/s"
                     for h, u, s in zip(prof.height, prof.velocity, prof.velocity_std,
                                        strict=True))
    typer.echo(f"{meta}\n  K = {prof.size} heights\n{rows}")

