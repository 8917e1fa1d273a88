"""The steady Fig 4 map as a table: each member's regime per seed and its slip / surface
velocity, mean +- std over the seeds whose member flows (docs/REPRODUCE.md, "The steady Fig 4
map"). With ``--against`` a second reading's files, each cell also says where the regime
differs.

Usage::

    python benchmarks/fig4_map.py docs/results/fig4_steady_c05_s0.nc \
        docs/results/fig4_steady_c05_s1.nc \
        --against docs/results/fig4_steady_exact_s0.nc docs/results/fig4_steady_exact_s1.nc

It prints a markdown table (rows eta_a from the largest, columns eta_f) and one JSON line:
``{"regimes": {"eta_a,eta_f": [regime per seed]}, "against": {...}, "agree": N, "members": M}``
(``agree``: cells whose regimes equal the other reading's in every seed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from snowjax.analysis import profile_metrics  # noqa: E402
from snowjax.io import read_dataset  # noqa: E402
from snowjax.regimes import regime_map  # noqa: E402


def cells(paths, mu_g: float) -> dict:
    """{(eta_a, eta_f): [(regime, slip, surface, status) per file]} at ground friction mu_g."""
    out: dict = {}
    for path in paths:
        ds = read_dataset(path)
        grid = [float(v) for v in ds["mu_g"].values]
        if mu_g not in grid:
            raise SystemExit(f"{path}: no member at mu_g = {mu_g} (it has {grid})")
        g = grid.index(mu_g)
        reg = regime_map(ds).values
        y = ds["height"].values
        for i, a in enumerate(ds["eta_a"].values):
            for j, f in enumerate(ds["eta_f"].values):
                m = profile_metrics(y, ds["velocity"].values[i, j, g],
                                    float(ds["flow_height"].values[i, j, g]))
                out.setdefault((float(a), float(f)), []).append(
                    (str(reg[i, j, g]), m.slip_velocity, m.surface_velocity,
                     str(ds["status"].values[i, j, g])))
    return out


def words(entries) -> str:
    """One cell: the regime (per seed where they differ), slip / surface mean +- std."""
    regs = [e[0] for e in entries]
    moving = [e for e in entries if e[0] not in ("stopped", "failed", "pending")]
    odd = [(k, e[3]) for k, e in enumerate(entries) if e[3] not in ("complete", e[0])]
    flag = " (" + ", ".join(f"seed {k} {st}" for k, st in odd) + ")" if odd else ""
    if len(set(regs)) == 1:
        head = regs[0]
    else:
        head = ", ".join(f"seed {k} {r}" for k, r in enumerate(regs))
    if not moving:
        return head + flag
    slip = np.array([e[1] for e in moving])
    surf = np.array([e[2] for e in moving])
    if len(moving) == 1:
        return f"{head} {slip[0]:.1f} / {surf[0]:.1f}{flag}"
    return (f"{head} {slip.mean():.1f} +- {slip.std(ddof=1):.1f} / "
            f"{surf.mean():.1f} +- {surf.std(ddof=1):.1f}{flag}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", type=Path, help="one sweep file per seed")
    ap.add_argument("--against", nargs="*", type=Path, default=(),
                    help="another reading's sweep files, one per seed")
    ap.add_argument("--mu-g", type=float, default=0.5, help="the map's ground friction")
    args = ap.parse_args(argv)
    mine = cells(args.files, args.mu_g)
    other = cells(args.against, args.mu_g) if args.against else {}
    etas_a = sorted({a for a, _ in mine}, reverse=True)
    etas_f = sorted({f for _, f in mine})
    print("| eta_a \\ eta_f | " + " | ".join(f"{f:g}" for f in etas_f) + " |")
    print("|---|" + "---|" * len(etas_f))
    agree = 0
    for a in etas_a:
        row = []
        for f in etas_f:
            text = words(mine[(a, f)])
            if other:
                theirs = [e[0] for e in other.get((a, f), [])]
                same = theirs == [e[0] for e in mine[(a, f)]]
                agree += same
                if not same:
                    text = f"**{text}** (other: {', '.join(theirs) or 'none'})"
            row.append(text)
        print(f"| {a:g} | " + " | ".join(row) + " |")
    key = lambda c: f"{c[0]:g},{c[1]:g}"  # noqa: E731
    print(json.dumps({"regimes": {key(c): [e[0] for e in v] for c, v in sorted(mine.items())},
                      "against": {key(c): [e[0] for e in v] for c, v in sorted(other.items())},
                      "agree": agree if other else None, "members": len(mine)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
