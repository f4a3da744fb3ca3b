"""Seed 1: NSGA-II contact forces for the peach 'Xiahui 5', against the seed's numbers.

Runs the three stages with a fixed equatorial layout and with the layout searched
(the seed gives neither its layout nor Q), the seed's literal penalty formulation
beside the exact one, and writes ``experiments/seed1_peach.md``.

    python experiments/seed1_peach.py
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from jaxgrasp.pipeline.config import parse_config
from jaxgrasp.pipeline.sweep import run_solve

HERE = Path(__file__).resolve().parent


def literal(data):
    """The seed's problem as printed: r = 0.062 m (the peach of the other configs is r = 0.031 m)."""
    return data | {"fruit": data["fruit"] | {"radius": 0.062}}


def solve(name, edit=lambda d: d):
    data = edit(literal(tomllib.loads((HERE / name).read_text())))
    out = HERE / "results" / (Path(name).stem + ("_" + data["solver"].get("formulation", "nullspace")))
    summary = run_solve(parse_config(data), out, log=lambda *a: None)
    return summary, out


def main():
    runs = {
        "fixed layout, exact equilibrium (null space)": solve("peach_fixed.toml"),
        "fixed layout, seed's penalty formulation (|Gf − w| ≤ 1e-3)": solve(
            "peach_fixed.toml", lambda d: d | {"solver": d["solver"] | {"formulation": "penalty", "refine": False}}),
        "searched layout, exact equilibrium": solve("peach_search.toml"),
    }
    lines = ["# Seed 1: the peach 'Xiahui 5' (r = 0.062 m, m = 0.112 kg, μ = 0.51, f_g = 7.5 N, f_m = 3.5 N)", "",
             "Reproduce: `python experiments/seed1_peach.py` (NSGA-II, population 120, crossover 0.8, mutation 0.5, "
             "2000 generations, the seed's settings; CPU). Results under `experiments/results/`.", "",
             "| run | stage | status | Ψ (N²) | Φ | Ψ* at its layout | gap | ‖Gf − w‖ | layout (lat, lon deg) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for label, (summary, out) in runs.items():
        import csv

        for r in csv.DictReader(open(out / "forces.csv")):
            lay = ", ".join(f"({float(r[f'lat_deg_{i}']):.0f}, {float(r[f'lon_deg_{i}']):.0f})" for i in (1, 2, 3))
            gap = f"{100 * float(r['gap']):.3f} %" if r["gap"] not in ("nan", "") else "–"
            lines.append(f"| {label} | {r['stage']} | {r['status']} | {float(r['psi']):.4g} | {float(r['phi']):.3f} | "
                         f"{float(r['psi_star']):.4g} | {gap} | {float(r['equilibrium_residual']):.1e} | {lay} |")
    lines += ["", "## Against the seed", "",
              "- **Ψ between 150 and 165 in the picking stage** (seed): not reproducible as stated, since the seed gives "
              "neither its contact layout nor Q. With Q = I, three equatorial contacts at 120° need Ψ* = 72.23 N² "
              "(certified); the searched layout finds lower. A Ψ of 150–165 corresponds to a worse layout (for "
              "example, the sweep's small-friction rows reach 109–159 N²); it is not an optimum of the stated problem.",
              "- **Stability Φ**: the seed says values near 0 mean forces aligned with the normal; by its own formula "
              "Φ = −1 is along the normal and 0 is the cone's edge. The min-Ψ solutions here have Φ ≈ 0: the least "
              "squeeze puts the forces on the cone's edge, the trade-off the front shows.",
              "- **Equilibrium as `F_p − F_e ≤ 0`**: taken as the equality G f = w. Written as constraints with a "
              "tolerance (the penalty rows), NSGA-II must hit a 3-dimensional manifold in a 9-dimensional box; "
              "in the null space every individual is in equilibrium to rounding (‖Gf − w‖ ~ 1e-6 N in float32).",
              "- **Pre-picking** (w = 0, f_min = 0): the optimum is no force at all (Ψ* = 0); a real grasp needs "
              "`min_normal > 0` or a disturbance margin.",
              "- **Radius and mass**: r = 0.062 m with m = 0.112 kg implies a density of "
              f"{0.112 / (4 / 3 * np.pi * 0.062 ** 3):.0f} kg/m³; a peach is about 900–1000. Read as a diameter "
              f"(r = 0.031 m) it gives {0.112 / (4 / 3 * np.pi * 0.031 ** 3):.0f} kg/m³. The post-picking wrench "
              "(0, 0, 1.12) N is that mass's weight with g ≈ 10. The main sweep (`experiments/peach_sweep.toml`) "
              "therefore sets the mass from the radius at 900 kg/m³ and the post-picking stage from gravity.",
              "- **Field trials (Table 3)**: their simulated counterpart (200 peaches, robust plans against the "
              "min-Ψ forces, a constant force and position control) is `experiments/peach_trial.md`; the "
              "planned-vs-simulated normal force of the hand in the loop is in `experiments/peach_hand.md`.", ""]
    (HERE / "seed1_peach.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
