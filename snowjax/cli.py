"""The ``snowjax`` command line (typer: typed options, help text and shell completion for free).

    snowjax run --scenario 1 --out s1.nc          # a paper scenario at full size
    snowjax run --eta-a 1 --eta-f 1 --mu-g 0.4 --out custom.nc --quick
    snowjax run --from s1.nc --out again.nc       # rerun from a result file alone
    snowjax plot s1.nc --out s1.png
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="snowjax: differentiable 2D DEM of dense snow avalanches.")

QUICK_CONFIG = dict(length=0.96, height=0.8)
QUICK_TIMES = dict(t_min=1.0, t_max=3.0, record_duration=1.0, steady_window=1.0)


def quick_spec(spec):
    """A small, short version of a run (~130 disks, a few seconds of flow) for tests and CI."""
    cfg = spec.config.replace(**QUICK_CONFIG)
    return dataclasses.replace(spec, config=cfg, **QUICK_TIMES)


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
    t_max: float = typer.Option(None, "--t-max", help="longest transient before recording [s]"),
    quick: bool = typer.Option(False, "--quick", help="small system, short run (CI-sized)"),
    from_file: Path = typer.Option(None, "--from", help="rerun the spec stored in a result file"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
):
    """Run one flow to steady state, record 10 s and write the profiles as netCDF."""
    from .io import read_dataset, result_to_dataset, spec_from_dataset, write_dataset
    from .params import ParameterError
    from .rollout import SimulationError
    from .run import RunSpec
    from .run import run as run_flow
    from .scenarios import get_scenario
    from .setup import Start

    try:
        if from_file is not None:
            spec = spec_from_dataset(read_dataset(from_file))
        elif scenario is not None:
            sc = get_scenario(scenario)
            spec = RunSpec(eta_a=sc.eta_a, eta_f=sc.eta_f, ground_friction=sc.ground_friction,
                           start=sc.start, name=f"scenario {sc.number}")
        else:
            spec = RunSpec()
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
        cfg_changes = {"dtype": dtype}
        if dt is not None:
            cfg_changes["dt"] = dt
        changes["config"] = spec.config.replace(**cfg_changes)
        if from_file is None:
            changes.update(seed=seed, rule=rule, width=width)
        if scenario is None and from_file is None and (eta_a or eta_f or mu_g is not None):
            changes["name"] = "custom"
        spec = dataclasses.replace(spec, **changes)
        if quick:
            spec = quick_spec(spec)
            spec = dataclasses.replace(spec, name=spec.name + " (quick)")
        _ = Start  # re-exported for --from specs
        result = run_flow(spec, progress=progress)
    except (ParameterError, ValueError) as e:
        _fail(str(e))
    except SimulationError as e:
        _fail(f"simulation failed: {e}")
    ds = result_to_dataset(result)
    write_dataset(ds, out)
    msg = (f"{spec.name}: {result.status}; {result.steps} steps in {result.wall_time:.1f} s "
           f"wall ({result.wall_time / max(result.steps, 1) * 1e6:.0f} us/step incl. set-up); "
           f"wrote {out}")
    if "velocity" in ds:
        v = ds["velocity"].values
        msg += f"\n  velocity: base {v[0]:.2f} m/s, max {float(max(v)):.2f} m/s"
    typer.echo(msg)
    if result.status == "interrupted":
        raise typer.Exit(130)


@app.command()
def plot(
    result: Path = typer.Argument(..., help="a result netCDF file from `snowjax run`"),
    out: Path = typer.Option(None, "--out", help="PNG path (default: next to the result)"),
):
    """Velocity, pressure and bond profiles of a result next to the paper's reported values."""
    from .io import read_dataset
    from .plot import plot_result
    from .scenarios import SCENARIOS

    if not result.exists():
        _fail(f"no such result file: {result}")
    ds = read_dataset(result)
    paper = None
    title = ds.attrs.get("title", "")
    for sc in SCENARIOS.values():
        if f"scenario {sc.number}" in title:
            paper = sc.paper
    out = out or result.with_suffix(".png")
    plot_result(ds, out, paper=paper)
    typer.echo(f"wrote {out}")


def main():  # pragma: no cover
    sys.exit(app())
