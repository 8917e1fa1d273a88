"""Figures of a result Dataset (matplotlib, headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_result", "plot_particles", "save_figure", "plot_scenario_job", "plot_fig7",
           "plot_fig10", "plot_fit", "plot_identifiability"]


def save_figure(fig, path, dpi: int = 110, tight: bool = False) -> Path:
    """Write ``fig`` to ``path`` (parent folders created) and close it."""
    if tight:
        fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_result(ds, path, paper=None, title: str | None = None) -> Path:
    """Velocity (with std bars), pressure and bond-fraction profiles, plus the KE series.

    ``paper``: a :class:`snowjax.scenarios.PaperReport` to draw the paper's reported slip and
    surface velocities (at the base and at the flow height).
    """
    fig, axes = plt.subplots(1, 4, figsize=(15, 4.6), constrained_layout=True)
    h = ds["height"].values if "height" in ds.coords else np.array([])
    ax = axes[0]
    if "velocity" in ds:
        ax.errorbar(ds["velocity"], h, xerr=ds["velocity_std"], fmt="o-", ms=3, color="k",
                    ecolor="0.6", capsize=2, label="snowjax")
    if paper is not None and paper.slip_velocity is not None:
        top = float(ds.attrs.get("flow_height_m", h.max() if h.size else 1.0))
        ax.plot([paper.slip_velocity, paper.surface_velocity], [0.05, top], "rs--", ms=7,
                label=f"paper: {paper.note}")
    ax.set_xlabel("velocity u_x [m/s]")
    ax.set_ylabel("height above ground [m]")
    ax.legend(fontsize=7, loc="upper left")
    ax = axes[1]
    if "pressure" in ds:
        ax.plot(ds["pressure"] / 1e3, h, "k.-", label="P")
        sb = ds.attrs.get("bond_strength_sigma_b_Pa")
        fa = ds.attrs.get("bond_force_F_a_N")
        r_mean = 0.5 * (ds.attrs.get("config_r_min", 0.032) + ds.attrs.get("config_r_max", 0.048))
        if sb is not None:
            ax.axvline(sb / 1e3, color="r", label=f"sigma_b = {sb:.3g} Pa")
        if fa is not None:
            sa = fa / (2 * r_mean)
            ax.axvline(sa / 1e3, color="b", label=f"sigma_a = F_a/2r = {sa:.3g} Pa")
        pmax = float(np.nanmax(ds["pressure"])) / 1e3 if ds["pressure"].size else 1.0
        ax.set_xlim(0, 1.3 * max(pmax, 1e-3))
    ax.set_xlabel("pressure [kPa]")
    ax.legend(fontsize=7)
    ax = axes[2]
    if "bond_fraction" in ds:
        ax.plot(ds["bond_fraction"], h, "g.-")
    if "volume_fraction" in ds:
        ax.plot(ds["volume_fraction"], h, "c.-", label="volume fraction")
        ax.legend(fontsize=7)
    ax.set_xlabel("bond fraction (green) / volume fraction")
    ax.set_xlim(0, 1)
    ax = axes[3]
    ax.plot(ds["time"], ds["kinetic_energy"], "k-")
    st = ds.attrs.get("steady_time_s", np.nan)
    if np.isfinite(st):
        ax.axvline(st, color="r", ls=":", label="steady state declared")
        ax.legend(fontsize=7)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("kinetic energy [J/m]")
    fig.suptitle(title or ds.attrs.get("title", ""), fontsize=10)
    return save_figure(fig, path)


def plot_particles(position, radius, mobile, pairs, bond, length, path, velocity=None,
                   title="") -> Path:
    """Picture of the disks (coloured by velocity if given) and bonds (black segments)."""
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.patches import Circle

    position = np.asarray(position)
    fig, ax = plt.subplots(figsize=(8, 6.5), constrained_layout=True)
    circles = [Circle(p, r) for p, r in zip(position, np.asarray(radius), strict=True)]
    coll = PatchCollection(circles, cmap="viridis", edgecolor="none")
    if velocity is not None:
        coll.set_array(np.where(np.asarray(mobile), np.asarray(velocity)[:, 0], np.nan))
        fig.colorbar(coll, ax=ax, label="u_x [m/s]")
    else:
        coll.set_facecolor(np.where(np.asarray(mobile)[:, None], [0.6, 0.7, 0.9, 1], [0.3] * 4))
    ax.add_collection(coll)
    n = position.shape[0]
    i, j = np.asarray(pairs)
    sel = (i < n) & (np.asarray(bond) > 0.5)
    segs = []
    for a, b in zip(i[sel], j[sel], strict=True):
        d = position[b] - position[a]
        d[0] -= length * np.round(d[0] / length)
        segs.append([position[a], position[a] + d])
    if segs:
        ax.add_collection(LineCollection(segs, colors="k", linewidths=0.8))
    ax.set_xlim(0, length)
    ax.set_ylim(-0.1, max(float(position[:, 1].max()) + 0.1, 0.5))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title + f" ({int(sel.sum())} bonds)")
    return save_figure(fig, path)


# -- the reproduction's figures

def plot_scenario_job(job, ds, out: Path):
    """The profile and particle figures of a reproduction scenario job, into ``out``."""
    from .scenarios import SCENARIOS

    n = int(job.key.split("_")[1])
    plot_result(ds, out / f"{job.key}.png", paper=SCENARIOS[n].paper,
                title=f"{job.key} ({ds.attrs.get('status')}, {ds.attrs.get('reproduce_mode')})")
    plot_particles(ds["final_position"].values, ds["final_radius"].values,
                   ds["final_mobile"].values.astype(bool), ds["final_pairs"].values,
                   ds["final_bond"].values, float(ds.attrs["config_length"]),
                   out / f"{job.key}_particles.png", velocity=ds["final_velocity"].values,
                   title=job.key)


_SEED_STYLES = (("o", "-"), ("s", "--"), ("^", ":"), ("D", "-."))


def plot_fig7(results: dict, out: Path, mode, failed: tuple = (), reasons=None) -> Path:
    """Fig 7 analogue: every packing seed in ``results`` (``ds.attrs["seed"]``, default 0) as
    its own line, seed 0 solid. ``failed``: the Jobs that failed. A Fig 7a one is a cross on
    the axis at its mu_g, and its seed's line is broken there; a Fig 7b one is a cross on the
    time axis where it failed (``reasons``: {key: error text}, read for "at t = ... s"; t = 0
    when unknown), labelled with its start and seed. A study with no results gets a panel that
    says so."""
    import re

    from .analysis import recording_mean_velocity

    def seed(ds):
        return int(ds.attrs.get("seed", 0))

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    fig7a = {k: ds for k, ds in results.items() if k.startswith("fig7a_")}
    failed_b = [j for j in failed if j.study == "fig7b"]
    failed = tuple(j for j in failed if j.study == "fig7a")
    seeds = sorted({seed(ds) for ds in fig7a.values()} | {j.spec.seed for j in failed})
    marked = False
    for v_ini, color in ((0.0, "k"), (1.0, "r")):
        prefix = f"fig7a_v{v_ini:g}_"
        for s in seeds:
            pts = sorted((ds.attrs["mu_g"], recording_mean_velocity(ds))
                         for key, ds in fig7a.items() if key.startswith(prefix) and seed(ds) == s)
            bad = sorted(j.spec.ground_friction for j in failed
                         if j.key.startswith(prefix) and j.spec.seed == s)
            pts = sorted(pts + [(mu, np.nan) for mu in bad])  # NaN breaks the line
            marker, style = _SEED_STYLES[seeds.index(s) % len(_SEED_STYLES)]
            label = f"V_ini = {v_ini:g} m/s" + (f", seed {s}" if len(seeds) > 1 else "")
            if pts:
                a.plot(*zip(*pts, strict=True), marker=marker, ls=style, color=color,
                       label=label)
            if bad:
                a.plot(bad, np.zeros(len(bad)), "x", color=color, ms=9, mew=2, clip_on=False,
                       label=None if marked else "run failed (no result)")
                marked = True
    decays = sorted((ds.attrs["start_v_ini"], seed(ds), ds) for key, ds in results.items()
                    if key.startswith("fig7b_"))
    starts = sorted({v for v, _, _ in decays} | {j.spec.start.v_ini for j in failed_b})
    decay_seeds = sorted({s for _, s, _ in decays} | {j.spec.seed for j in failed_b})
    for v_ini, s, ds in decays:
        _, style = _SEED_STYLES[decay_seeds.index(s) % len(_SEED_STYLES)]
        b.plot(ds["time"], ds["mean_velocity"], ls=style, color=f"C{starts.index(v_ini)}",
               label=f"V_ini = {v_ini:g} m/s" + (f", seed {s}" if len(decay_seeds) > 1 else ""))
    for j in failed_b:
        m = re.search(r"at t = ([0-9.eE+-]+) s", (reasons or {}).get(j.key, ""))
        t_fail = float(m.group(1)) if m else 0.0
        b.plot([t_fail], [0.0], "x", color=f"C{starts.index(j.spec.start.v_ini)}", ms=9, mew=2,
               clip_on=False, label=f"V_ini = {j.spec.start.v_ini:g} m/s, seed {j.spec.seed}: "
               f"failed" + (f" at {t_fail:.1f} s (no result)" if m else " (no result)"))
    for ax, shown, name in ((a, fig7a or failed, "Fig 7a"), (b, decays or failed_b, "Fig 7b")):
        if not shown:
            ax.text(0.5, 0.5, f"{name}: no results in this directory", ha="center", va="center",
                    transform=ax.transAxes)
            ax.set_axis_off()
    if fig7a or failed:
        a.axvline(0.09, color="k", ls=":", label="paper: starts below mu_g 0.09 (V_ini = 0)")
        a.axvline(0.4, color="r", ls=":", label="paper: stops above mu_g 0.4 (V_ini = 1)")
        a.set_xlabel("ground friction mu_g")
        a.set_ylabel("mean velocity over the recording [m/s]")
        a.legend(fontsize=7)
    if decays or failed_b:
        b.axhline(2.0, color="k", ls=":", label="paper: all decay to ~2 m/s")
        b.set_xlabel("time [s]")
        b.set_ylabel("mean velocity [m/s]")
        b.legend(fontsize=7)
    fig.suptitle(f"Fig 7 analogue (eta_f = 0.1, eta_a = 10; {mode.name} mode)")
    path = out / "fig7.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_fig10(ds, before, out: Path, mode) -> Path:
    """Fig 10 analogue: profiles through time, velocities and the ramped numbers."""
    fig, (a, b, c) = plt.subplots(3, 1, figsize=(9, 10), constrained_layout=True, sharex=True)
    if "profile_velocity" in ds:
        t, y = ds["profile_time"].values, ds["profile_height"].values
        mesh = a.pcolormesh(t, y, ds["profile_velocity"].values.T, shading="nearest")
        fig.colorbar(mesh, ax=a, label="u_x [m/s]")
        a.plot(t, ds["profile_flow_height"], "w--", lw=1, label="flow height")
        a.legend(fontsize=7)
    a.set_ylabel("height [m]")
    for src, lab in ((before, "scenario 1"), (ds, "transition")):
        if src is None:
            continue
        b.plot(src["time"], src["max_velocity"], color="darkred", lw=1,
               label=f"max ({lab})" if lab == "transition" else None)
        b.plot(src["time"], src["mean_velocity"], color="red", lw=1,
               label=f"mean ({lab})" if lab == "transition" else None)
    b.set_ylabel("velocity [m/s]")
    b.legend(fontsize=7)
    t0, t1 = ds.attrs["ramp_t0_s"], ds.attrs["ramp_t1_s"]
    tt = ds["time"].values
    if before is not None:
        tt = np.concatenate([before["time"].values, tt])
    s = np.clip((tt - t0) / (t1 - t0), 0, 1)
    sig = ds.attrs["sigma_ref_Pa"]
    r_mean = 0.5 * (ds.attrs["config_r_min"] + ds.attrs["config_r_max"])

    def lin(name):
        return ds.attrs[f"ramp_{name}_start"] + s * (ds.attrs[f"ramp_{name}_end"]
                                                     - ds.attrs[f"ramp_{name}_start"])

    c.semilogy(tt, sig / lin("bond_strength"), label="eta_f = <sigma> / sigma_b")
    c.semilogy(tt, sig * 2 * r_mean / lin("bond_force"), label="eta_a = <sigma> A / F_a")
    c2 = c.twinx()
    c2.plot(tt, lin("ground_friction"), "g-", label="mu_g")
    c2.set_ylabel("mu_g", color="g")
    c.set_xlabel("time [s]")
    c.legend(fontsize=7, loc="center left")
    for ax in (a, b, c):
        ax.axvspan(t0, t1, color="0.9", zorder=-1)
    fig.suptitle(f"Fig 10 analogue: scenario 1 -> 7 ramp over {t1 - t0:g} s ({mode.name} mode)")
    path = out / "fig10.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# -- fits

def plot_fit(ds, path) -> Path:
    """PNG of the fitted profile over the data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
    y = ds["data_height"].values
    ax[0].errorbar(ds["data_velocity"].values, y, xerr=ds["data_velocity_std"].values, fmt="o",
                   color="k", ms=4, label=f"data: {ds.attrs.get('profile_name', '')}")
    if "fit_velocity" in ds:
        yf = ds["fit_height"].values
        ok = yf <= float(ds["fit_flow_height"]) + 1e-9
        u, s = ds["fit_velocity"].values[ok], ds["fit_velocity_std"].values[ok]
        chi2 = f" (chi2 {float(ds['fit_loss']):.3g})" if "fit_loss" in ds else ""
        ax[0].plot(u, yf[ok], "C0-", label="fit" + chi2 + ": " + ", ".join(
            f"{k} {float(ds[k]):.3g}+-{float(ds[k + '_std']):.2g}"
            for k in ("eta_a", "eta_f", "mu_g")))
        ax[0].fill_betweenx(yf[ok], u - s, u + s, color="C0", alpha=0.2)
    ax[0].set_xlabel("velocity [m/s]")
    ax[0].set_ylabel("height above ground [m]")
    ax[0].legend(fontsize=7, loc="upper left")
    n = int(ds.attrs["completed_iterations"])
    for s in ds["start"].values:  # iterations counted from 1, as the log counts them
        ax[1].errorbar(np.arange(1, n + 1), ds["loss"].values[:n, s],
                       yerr=ds["loss_std"].values[:n, s], marker=".", label=f"start {s}")
    if "best_iteration" in ds.attrs:
        it, st = int(ds.attrs["best_iteration"]), int(ds.attrs["best_start"])
        ax[1].plot(it + 1, ds["loss"].values[it, st], "k*", ms=12, label="best iterate")
    ax[1].set_xlabel("iteration")
    ax[1].set_ylabel("smoothed chi2")
    ax[1].set_yscale("log")
    ax[1].legend(fontsize=8)
    fig.suptitle(f"snowjax fit ({ds.attrs.get('status', '')}); data: "
                 f"{ds.attrs.get('profile_method', '')}", fontsize=9)
    from snowjax.plot import save_figure

    return save_figure(fig, path, dpi=120, tight=True)


def plot_identifiability(ds, path) -> Path:
    """PNG of the chi2 slices of ``benchmarks/identifiability.py``: log10 chi2 over
    (ln eta_a, ln eta_f) and (ln eta_f, logit mu_g), the centre marked, failed members crossed."""
    names = (("ln eta_a", "ln eta_f"), ("ln eta_f", "logit mu_g"))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for k, ax in enumerate(axes):
        x, y = ds[f"slice{k}_x"].values, ds[f"slice{k}_y"].values
        c = np.log10(ds[f"slice{k}_chi2"].values)
        im = ax.pcolormesh(x, y, c.T, shading="nearest", cmap="viridis")
        if np.isfinite(c).sum() >= 4:
            ax.contour(x, y, c.T, colors="w", linewidths=0.6)
        bad = ds[f"slice{k}_error"].values != 0
        xx, yy = np.meshgrid(x, y, indexing="ij")
        ax.plot(xx[bad], yy[bad], "rx")
        ax.plot(x[len(x) // 2], y[len(y) // 2], "r*", ms=12, label="centre")
        ax.set_xlabel(names[k][0])
        ax.set_ylabel(names[k][1])
        fig.colorbar(im, ax=ax, label="log10 chi2")
        ax.legend(fontsize=8)
    fig.suptitle(f"chi2 slices around ({ds.attrs['centre_eta_a']:.3g}, "
                 f"{ds.attrs['centre_eta_f']:.3g}, {ds.attrs['centre_mu_g']:.3g}); profile "
                 f"{ds.attrs['profile']}" + (" (quick column)" if ds.attrs["quick"] else ""),
                 fontsize=9)
    return save_figure(fig, path, dpi=120, tight=True)
