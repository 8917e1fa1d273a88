"""Figures of a result Dataset (matplotlib, headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_result", "plot_particles", "save_figure"]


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
