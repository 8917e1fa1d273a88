"""Flow regimes of a sweep (the paper's Fig 4 map) and the figure of its profile grid.

Each member's profile is named by :func:`snowjax.analysis.classify_shape` and merged into the
four regimes of Fig 4: ``sheared`` (shear through the depth: Bagnold, inverted or sheared),
``two-layer`` (a sheared basal layer under a block), ``plug`` (the column slides as a block on
the ground) and ``stopped``; a member that failed or is not finished is ``failed`` /
``pending``. The tests and thresholds: docs/MODEL.md §10.

Example::

    regime_map(xr.open_dataset("sweep.nc"))  # [eta_a, eta_f, mu_g] regime names
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

from .analysis import classify_shape

REGIMES = ("sheared", "two-layer", "plug", "stopped")
_MERGE = {"Bagnold": "sheared", "sheared": "sheared", "inverted": "sheared"}

__all__ = ["REGIMES", "regime_map", "plot_sweep"]


def regime(height, velocity, flow_height) -> str:
    shape = classify_shape(height, velocity, flow_height)[0]
    return _MERGE.get(shape, shape)


def regime_map(ds: xr.Dataset) -> xr.DataArray:
    """[eta_a, eta_f, mu_g] regime of every member of a sweep Dataset."""
    out = np.full(ds["status"].shape, "", dtype=object)
    y = ds["height"].values
    for ix in np.ndindex(*out.shape):
        st = str(ds["status"].values[ix])
        if st.startswith("failed"):
            out[ix] = "failed"
        elif st in ("pending", "not-requested"):
            out[ix] = st
        else:
            out[ix] = regime(y, ds["velocity"].values[ix], float(ds["flow_height"].values[ix]))
    return xr.DataArray(out.astype(str), dims=ds["status"].dims,
                        coords={d: ds[d] for d in ds["status"].dims}, name="regime",
                        attrs={"long_name": "flow regime (snowjax.regimes criterion)"})


_COLORS = {"sheared": "C0", "two-layer": "C2", "plug": "C3", "stopped": "0.4", "failed": "k",
           "pending": "w", "not-requested": "w", "undefined": "w"}


def plot_sweep(ds: xr.Dataset, path, mu_g=None, compare: xr.Dataset | None = None) -> Path:
    """Fig 4-like grid of velocity profiles (rows eta_a, columns eta_f, one mu_g) coloured by
    regime, and the regime map. ``compare``: a second sweep (e.g. the exact rule at some
    members) drawn dashed on the same panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = float(ds["mu_g"].values[0] if mu_g is None else mu_g)
    one = ds.sel(mu_g=g)
    reg = regime_map(ds).sel(mu_g=g)
    ea, ef = one["eta_a"].values, one["eta_f"].values
    fig = plt.figure(figsize=(3.0 * len(ef) + 3.5, 2.4 * len(ea)))
    gs = fig.add_gridspec(len(ea), len(ef) + 2, width_ratios=[1] * len(ef) + [0.15, 1.6])
    y = one["height"].values
    vmax = float(np.nanmax(np.abs(one["velocity"].values))) if np.isfinite(
        one["velocity"].values).any() else 1.0
    for i, a in enumerate(ea[::-1]):
        for j, f in enumerate(ef):
            ax = fig.add_subplot(gs[i, j])
            m = one.sel(eta_a=a, eta_f=f)
            r = str(reg.sel(eta_a=a, eta_f=f).item())
            h = float(m["flow_height"])
            ok = np.isfinite(m["velocity"].values) & (y <= (h if np.isfinite(h) else y.max()))
            ax.plot(m["velocity"].values[ok], y[ok], color=_COLORS.get(r, "k"), lw=1.5,
                    label=f"{ds.attrs.get('rule', 'sweep')}: {r}")
            if compare is not None and a in compare["eta_a"] and f in compare["eta_f"] \
                    and g in compare["mu_g"]:
                c = compare.sel(eta_a=a, eta_f=f, mu_g=g)
                if str(c["status"].item()) in ("complete", "not-steady"):
                    hc = float(c["flow_height"])
                    okc = np.isfinite(c["velocity"].values) & (y <= hc)
                    rc = regime(y, c["velocity"].values, hc)
                    ax.plot(c["velocity"].values[okc], y[okc], "k--", lw=1.0,
                            label=f"exact: {rc}")
            ax.set_xlim(-0.05 * vmax, 1.05 * vmax)  # one scale for the grid, as in Fig 4
            ax.set_title(f"eta_a={a:g}, eta_f={f:g}", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.legend(fontsize=6, loc="upper left")
            if i == len(ea) - 1:
                ax.set_xlabel("u [m/s]", fontsize=8)
            if j == 0:
                ax.set_ylabel("y [m]", fontsize=8)
    ax = fig.add_subplot(gs[:, -1])
    codes = {r: k for k, r in enumerate(REGIMES + ("failed", "pending", "not-requested"))}
    grid = np.array([[codes.get(str(reg.sel(eta_a=a, eta_f=f).item()), len(codes))
                      for f in ef] for a in ea], float)
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap([_COLORS[r] for r in codes])
    ax.imshow(grid, origin="lower", cmap=cmap, vmin=-0.5, vmax=len(codes) - 0.5)
    for i, a in enumerate(ea):
        for j, f in enumerate(ef):
            ax.text(j, i, str(reg.sel(eta_a=a, eta_f=f).item()), ha="center", va="center",
                    fontsize=6, color="w")
    # the paper's Fig 10 text: the flow is strongly affected once eta_f < eta_a (its Fig 4:
    # sheared where eta_a is low and eta_f high, stopped in the opposite corner)
    if len(ea) > 1 and len(ef) > 1:
        jj = np.arange(len(ef), dtype=float)
        ii = np.interp(np.log(ef), np.log(ea), np.arange(len(ea), dtype=float),
                       left=np.nan, right=np.nan)
        ax.plot(jj, ii, "k--", lw=1.0, label="eta_f = eta_a (paper: cohesion takes over below)")
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.08))
    ax.set_xticks(range(len(ef)), [f"{f:g}" for f in ef])
    ax.set_yticks(range(len(ea)), [f"{a:g}" for a in ea])
    ax.set_xlabel("eta_f")
    ax.set_ylabel("eta_a")
    ax.set_title(f"regime map (mu_g = {g:g})", fontsize=9)
    rule = str(ds.attrs.get("rule"))
    width = f", width {ds.attrs.get('width')}" if rule == "smooth" else ""
    reading = ""
    if "snowjax_spec" in ds.attrs:
        from .io import spec_from_json
        from .readings import reading_of

        reading = reading_of(spec_from_json(ds.attrs["snowjax_spec"]))
    fig.suptitle(f"snowjax sweep: rule {rule}{width}; reading: {reading or 'the defaults'}",
                 fontsize=10)
    from snowjax.plot import save_figure

    return save_figure(fig, path, dpi=110, tight=True)
