"""Writes the three inversion notebooks (run: python notebooks/make_notebooks.py).

Each notebook reads SNOWJAX_NOTEBOOK_QUICK=1 (set by tests/test_notebooks.py) to shrink its runs
to seconds; without it the fits use `snowjax fit --quick` settings (minutes) and say how to run
the full-size version."""

from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).parent

SETUP = """\
import dataclasses
import os
from pathlib import Path

import matplotlib.pyplot as plt
from IPython.display import Image, display

import inversion
from inversion.directions import constrained_directions
from inversion.fit import fit, partial_uncertainties, plot_fit
from inversion.profiles import load_default
from inversion.quick_start import quick_initial
from snowjax.cli import fit_settings
from snowjax.io import read_dataset

TEST = os.environ.get("SNOWJAX_NOTEBOOK_QUICK") == "1"  # tests: seconds, not minutes
"""


FULL_RESULT = """\
full = Path(inversion.__file__).parents[1] / "docs" / "fits" / "WHICH_full.nc"
if full.exists():
    res = read_dataset(full)
    print(f"{full.name}: {res.attrs['completed_iterations']} iterations, {res.attrs['status']}, "
          f"{res.attrs.get('unconstrained_directions', '?')} unconstrained direction(s)")
    if "eta_a" in res:  # the curvature batch ran
        part = partial_uncertainties(res)
        for k, name in enumerate(("eta_a", "eta_f", "mu_g")):
            print(f"{name} = {float(res[name]):.3g}: std {float(res[name + '_std']):.2g}, "
                  f"with the prior box {part['posterior_std'][k]:.2g}, 95 % in "
                  f"{part['posterior_lo'][k]:.3g} .. {part['posterior_hi'][k]:.3g}")
        print("what the data fix:",
              "; ".join(d.words() for d in constrained_directions(res)) or "nothing")
        print("what the slices bound, at 2 sigma:", res.attrs.get("slice_bounds") or "nothing")
    png = full.with_suffix(".png")
    if png.exists():
        display(Image(filename=str(png)))
else:
    print(f"{full} is not in this installation (it ships with the repository)")
"""

QUICK_FILES = {"front": "data/fit_quick_start.nc", "tail": "data/fit_quick_tail_start.nc"}


def fit_notebook(which: str, paper: str) -> nbf.NotebookNode:
    nb = nbf.v4.new_notebook()
    nb.cells = [
        nbf.v4.new_markdown_cell(
            f"# Fitting the Vallee de la Sionne {which} profile (avalanche #20173032)\n\n"
            "Fits (eta_a, eta_f, mu_g) with `inversion.fit.fit`: Gaussian-smoothed misfit, "
            "antithetic gradients run as one batch, Adam in unconstrained coordinates, and "
            "curvature uncertainties (see the module docstring).\n\n"
            "**The default profile is reconstructed from the paper's text, not measured** (its "
            "`method` field says so, and so does every result derived from it). Replace it "
            "with a digitised profile: `snowjax profile import my.csv ...` "
            "(data/README.md).\n\n"
            f"The paper's choice for this profile: {paper}."),
        nbf.v4.new_code_cell(SETUP),
        nbf.v4.new_code_cell(
            f'profile = load_default("{which}")\n'
            'print(profile.method)\nprint(profile.source)\n'
            'plt.errorbar(profile.velocity, profile.height, xerr=profile.velocity_std, fmt="o")\n'
            'plt.xlabel("velocity [m/s]")\nplt.ylabel("height [m]")\nplt.title(profile.name)\n'
            'plt.show()'),
        nbf.v4.new_markdown_cell(
            "The quick settings (`snowjax fit --quick`) fit on a 0.96 m long, full-depth "
            f"column started from the steady flow shipped in `{QUICK_FILES[which]}`, with "
            "relaxations and averages of seconds, so the fit takes minutes; the full-size "
            "result below is the fit at the paper's size."),
        nbf.v4.new_code_cell(
            f'base, spec = fit_settings(quick=True, target="{which}")  # quick=False: full size\n'
            "if TEST:\n"
            "    spec = dataclasses.replace(spec, max_iter=2, pairs=1, curvature_pairs=5,\n"
            "                               spinup=0.5, relax=0.2, average=0.3, packings=(1,))\n"
            f'ds = fit(profile, base, spec, out="fit_{which}.nc", log=print,\n'
            f'         initial=quick_initial("{which}"), initial_source="{QUICK_FILES[which]}",\n'
            f'         packing_initial={{n: quick_initial("{which}", n) for n in spec.packings}})\n'
            'for k in ("eta_a", "eta_f", "mu_g"):\n'
            '    print(f"{k} = {float(ds[k]):.3g} +- {float(ds[k + \'_std\']):.2g}")'),
        nbf.v4.new_markdown_cell(
            "Directions the data do not constrain: eigenvectors (in ln eta_a, ln eta_f, "
            "logit mu_g) of the Fisher matrix with small or non-positive eigenvalues."),
        nbf.v4.new_code_cell(
            'print(ds["fisher_eigenvalues"].values)\n'
            'print(ds["fisher_eigenvectors"].to_pandas())\n'
            f'display(Image(filename=str(plot_fit(ds, "fit_{which}.png"))))'),
        nbf.v4.new_markdown_cell(
            "## The full-size result\n\n"
            f"`docs/fits/{which}_full.nc` holds the full-size fit of this profile (1329 disks, "
            "10-20 min on 2 cores from a steady state; its command is in docs/RESULTS.md). "
            "Where a direction is unconstrained, every `*_std` is infinite; "
            "`*_posterior_std` and the interval `*_posterior_lo` .. `*_posterior_hi` bound "
            "that direction by the fit's prior box (see "
            "`inversion.fit.partial_uncertainties`), "
            "and what the data fix is printed as combinations of the parameters with their "
            "stds (`inversion.directions.constrained_directions`)."),
        nbf.v4.new_code_cell(FULL_RESULT.replace("WHICH", which)),
    ]
    return nb


def sweep_notebook() -> nbf.NotebookNode:
    nb = nbf.v4.new_notebook()
    nb.cells = [
        nbf.v4.new_markdown_cell(
            "# A batched (eta_a, eta_f) sweep and its regime map\n\n"
            "One compiled `vmap` program per batch (`snowjax.sweep`), profiles per member, "
            "regimes by the documented criterion of `snowjax.regimes` (the paper's Fig 4). "
            "The full Fig 4 grid: `snowjax sweep --eta-a 0.1,0.3,1,3,10 --eta-f 0.1,0.3,1,3,10 "
            "--mu-g 0.5 --out fig4.nc` (see docs/RESULTS.md)."),
        nbf.v4.new_code_cell(
            "import dataclasses\n"
            "import os\n\n"
            "from IPython.display import Image, display\n\n"
            "from snowjax.cli import quick_spec\n"
            "from snowjax.regimes import plot_sweep, regime_map\n"
            "from snowjax.run import RunSpec\n"
            "from snowjax.setup import Start\n"
            "from snowjax.sweep import SweepSpec, run_sweep\n\n"
            'TEST = os.environ.get("SNOWJAX_NOTEBOOK_QUICK") == "1"\n'
            'base = quick_spec(RunSpec(rule="smooth", width=0.05, start=Start(v_ini=1.0)))\n'
            "if TEST:\n"
            "    base = dataclasses.replace(base, t_min=0.2, t_max=0.2, steady_window=0.2,\n"
            "                               record_duration=0.2)\n"
            "sw = SweepSpec((0.1, 10.0), (0.1, 10.0), (0.5,), base=base, batch_size=4)\n"
            'ds = run_sweep(sw, out="sweep_demo.nc", progress=True)\n'
            'print(ds["status"].values.ravel())'),
        nbf.v4.new_code_cell(
            "print(regime_map(ds).sel(mu_g=0.5).to_pandas())\n"
            'display(Image(filename=str(plot_sweep(ds, "sweep_demo.png"))))'),
    ]
    return nb


if __name__ == "__main__":
    nbf.write(fit_notebook("front", "scenario 1, (eta_a, eta_f, mu_g) = (0.1, 10, 0.5): a fast "
                           "sheared flow"), HERE / "fit_front.ipynb")
    nbf.write(fit_notebook("tail", "scenario 7, (eta_a, eta_f, mu_g) = (10, 0.1, 0.35) from "
                           "V_ini = 10 m/s: a slow plug"), HERE / "fit_tail.ipynb")
    nbf.write(sweep_notebook(), HERE / "sweep.ipynb")
