"""Does each tightened test fail on the bug it is named for? (issue 16)

    python benchmarks/mutation_check.py

For each mutation: put one deliberate bug into the source (a wrong I_b, a wrong lever-arm sign,
bonds that never break, a misfit that weights one spread twice, a stability limit with four
neighbours, dp_mode 1 without its no-tension cap), run the test named for it, restore the file
(also on an interrupt), and print the exit code with the test's first assertion lines. Every
exit code should be 1. Run it on a clean tree: it edits the files in place.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (what is broken, file, the line(s) as they are, the bug, the test named for it)
MUTATIONS = [
    ("I_b = R^3/3 instead of 2R^3/3", "snowjax/contact/bond.py",
     "inertia = (2.0 / 3.0) * radius**3", "inertia = (1.0 / 3.0) * radius**3",
     "tests/test_contact.py::test_bond_loads_forces_and_moment_follow_the_parallel_bond_geometry"),
    ("wrong lever-arm sign on disk i", "snowjax/forces.py",
     "torque_i = jnp.where(valid, -arm_i * f_shear + m_b_now, 0.0)",
     "torque_i = jnp.where(valid, arm_i * f_shear + m_b_now, 0.0)",
     "tests/test_dynamics.py::test_angular_momentum_conserved_without_wrap"),
    ("bonds never break", "snowjax/rules/exact.py",
     "return ((sigma < sigma_b) & (tau < tau_b)).astype(sigma.dtype)",
     "return (sigma == sigma).astype(sigma.dtype)",
     "tests/test_dynamics.py::test_linear_momentum_conserved_with_contacts_and_bonds"),
    ("misfit weights 2 s_meas^2 instead of s_meas^2 + s_sim^2", "inversion/misfit.py",
     "sigma2 = s_k**2 + s_at**2 + floor_m_s**2", "sigma2 = 2 * s_k**2 + floor_m_s**2",
     "tests/test_misfit.py::test_positive_and_weighted_by_the_spreads"),
    ("stability limit with 4 neighbours instead of 6", "snowjax/stability.py",
     "omega *= math.sqrt(max_coordination)", "omega *= math.sqrt(4)",
     "tests/test_validation.py::test_time_step_above_stability_limit"),
    ("dp_mode 1 without its no-tension cap", "snowjax/forces.py",
     "    if config.dp_mode in (1, 3):\n        fn = jnp.maximum(fn, 0.0)",
     "    if config.dp_mode in (3,):\n        fn = jnp.maximum(fn, 0.0)",
     "tests/test_contact.py::test_no_tension_dashpot_mode_matches_its_analytic_restitution"),
]


def main():
    codes = []
    for name, rel, old, new, test in MUTATIONS:
        path = ROOT / rel
        src = path.read_text()
        if src.count(old) != 1:
            raise SystemExit(f"{rel}: the line to mutate for {name!r} is not there once")
        path.write_text(src.replace(old, new))
        try:
            r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p",
                                "no:cacheprovider", test], cwd=ROOT, capture_output=True,
                               text=True, timeout=900)
        finally:
            path.write_text(src)
        codes.append(r.returncode)
        shown = [ln for ln in r.stdout.splitlines() if ln.startswith("E ")][:4]
        print(f"## {name}: pytest {test} -> exit {r.returncode}")
        for ln in shown + r.stdout.strip().splitlines()[-1:]:
            print("   ", ln[:200])
        sys.stdout.flush()
    print(f"{sum(c == 1 for c in codes)} of {len(codes)} mutations caught")


if __name__ == "__main__":
    main()
