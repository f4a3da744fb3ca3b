"""Seed 2: minimum-normal-force grasp planning with adaptive DE, against the seed's numbers.

Runs the stated problem (a 0.1 kg sphere of radius 1 mm under gravity alone, three
contacts, μ = 0.3, contact positions searched, 300 generations) with jaxgrasp's JADE,
evosax's plain DE and scipy's ``differential_evolution`` at equal evaluation budgets,
over several seeds, certifies the best layout found by the SOCP, checks the seed's
published forces and points, and writes ``experiments/seed2_min_normal.md``.

    python experiments/seed2_min_normal.py [--seeds 8] [--generations 300]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.model import problem as P
from jaxgrasp.numerics import solver_compiler_options
from jaxgrasp.solvers import ade
from jaxgrasp.solvers.certificate import certify

HERE = Path(__file__).resolve().parent
POP = 50


def scenario(radius=0.001):
    # Seed 2 gives no bruise limits: 10 N caps stand for "none" at these loads (≈1 N).
    sc = P.make_scenario(radius=radius, mass=0.1, friction=0.3, grasp_limit=10.0, manipulation_limit=10.0,
                         wrench=[0] * 6, include_gravity=True, lat=np.zeros(3), lon=np.zeros(3),
                         lat_bounds=(np.deg2rad(-80), np.deg2rad(80)), lon_bounds=(-np.pi, np.pi),
                         min_separation=np.deg2rad(30))
    return sc, P.Spec(num_contacts=3, search_layout=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--generations", type=int, default=300)
    ap.add_argument("--throughput-batch", type=int, default=0, metavar="B",
                    help="also time the JAX methods on B scenarios at once (seconds per scenario)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="alternating timing rounds at the throughput batch (each: every JAX method's batch, "
                         "then --round-seeds scipy runs); the ratios are medians of the per-round ratios")
    ap.add_argument("--round-seeds", type=int, default=4, help="scipy runs per timing round")
    ap.add_argument("--json", action="store_true", help="print one JSON line of medians and times (for "
                    "`python -m benchmarks`) instead of writing the report")
    args = ap.parse_args()
    sc, spec = scenario()
    eq = P.prepare(sc)
    lo, hi = P.bounds(sc, spec)
    d = lo.shape[0]
    # Every method's evaluation is compiled with the options the library's solvers use.
    opts = solver_compiler_options()
    fit = jax.jit(lambda X: P.scalar_fitness(P.evaluate_population(X, sc, eq, spec), sc), compiler_options=opts)
    G = args.generations
    budget = POP * (G + 1)
    results = {}

    jade = ade.AdaptiveDE(POP, d)
    jp = jade.default_params(lo, hi)
    de, dp = ade.evosax_de(POP, d)
    keys = jax.random.split(jax.random.key(0), args.seeds)
    runs = {}
    for name, (strat, params) in {"jaxgrasp JADE": (jade, jp), "evosax DE": (de, dp)}.items():
        run = jax.jit(jax.vmap(lambda k, strat=strat, params=params: ade.run_scalar(strat, k, lambda X: P.scalar_fitness(
            P.evaluate_population(X, sc, eq, spec), sc), lo, hi, params, generations=G)), compiler_options=opts)
        jax.block_until_ready(run(keys))  # compile
        t = time.perf_counter()
        bx, bf, hist = jax.block_until_ready(run(keys))
        results[name] = dict(best=np.asarray(bf), x=np.asarray(bx), seconds=(time.perf_counter() - t) / args.seeds,
                             hist=np.asarray(hist.best_fitness))
        runs[name] = run

    from scipy.optimize import differential_evolution

    bounds = list(zip(np.asarray(lo), np.asarray(hi)))
    popsize = int(np.ceil(POP / d))
    maxiter = int(np.floor(budget / (popsize * d))) - 1

    def scipy_run(seed):
        """One scipy run at the equal budget, calling the same jitted fitness: (result, seconds)."""
        t = time.perf_counter()
        r = differential_evolution(lambda X: np.asarray(fit(jnp.asarray(X.T, dtype=jnp.float32))), bounds,
                                   popsize=popsize, maxiter=maxiter, tol=0, polish=False, seed=seed, vectorized=True,
                                   updating="deferred")
        return r, time.perf_counter() - t

    sp_best, sp_x, t_sp = [], [], 0.0
    jax.block_until_ready(fit(jnp.zeros((popsize * d, d), jnp.float32)))  # compile the shared fitness first
    for s in range(args.seeds):
        r, dt = scipy_run(s)
        t_sp += dt
        sp_best.append(r.fun)
        sp_x.append(r.x)
    results["scipy differential_evolution"] = dict(best=np.array(sp_best), x=np.array(sp_x),
                                                   seconds=t_sp / args.seeds, evals=(maxiter + 1) * popsize * d)

    if args.throughput_batch:
        # Alternating rounds: each JAX method on B scenarios at once, then a few scipy runs, so that the
        # machine's drifting load hits every method of a round alike; ratios are per round.
        B = args.throughput_batch
        for name, run in runs.items():
            jax.block_until_ready(run(jax.random.split(jax.random.key(1), B)))  # compile at this batch
        per_round = []
        for rnd in range(args.rounds):
            row = {}
            for name, run in runs.items():
                kb = jax.random.split(jax.random.key(2 + rnd), B)
                t = time.perf_counter()
                jax.block_until_ready(run(kb))
                row[name] = (time.perf_counter() - t) / B
            row["scipy differential_evolution"] = float(np.mean(
                [scipy_run(1000 + rnd * args.round_seeds + i)[1] for i in range(args.round_seeds)]))
            per_round.append(row)
        for name in results:
            ts = [row[name] for row in per_round]
            results[name]["seconds_batched"] = float(np.median(ts))
            results[name]["rounds"] = ts
            if name != "jaxgrasp JADE":
                results[name]["ratio_per_round"] = [row[name] / row["jaxgrasp JADE"] for row in per_round]

    if args.json:
        import json

        print(json.dumps({k: {"median": float(np.median(r["best"])), "seconds": float(r["seconds"]),
                              **({f"seconds_at_batch_{args.throughput_batch}": r["seconds_batched"],
                                  "rounds_s": r["rounds"]} if "seconds_batched" in r else {}),
                              **({"ratio_per_round": r["ratio_per_round"],
                                  "ratio_median": float(np.median(r["ratio_per_round"]))}
                                 if "ratio_per_round" in r else {})}
                          for k, r in results.items()}))
        return
    # Certify the best layout each method found.
    lines = []
    psi_max = float(P.psi_upper_bound(sc))
    for name, r in results.items():
        i = int(np.argmin(r["best"]))
        ev = P.evaluate(jnp.asarray(r["x"][i], jnp.float32), sc, eq, spec)
        _, _, Gm = P.layout_grasp(sc.radius, ev.lat, ev.lon)
        c = certify(np.asarray(Gm, np.float64), np.asarray(sc.wrench, np.float64), 0.3, 10.0, 10.0)
        feas = r["best"] <= psi_max
        r.update(cert=c, ev=ev, feasible=feas)
        lines.append(name)

    seed_pts = np.array([[0.7172, 0.1546, 0.3225], [0.9174, -0.5802, 0.1788], [-0.0762, 0.5432, -0.5666]])
    seed_f = np.array([[0.1077, 0.6514, 0.1600], [-0.7256, -0.4429, 0.3304], [-0.1226, 0.2731, 0.2875]])
    lit = np.array([[-0.7221, 0.8333, 7.7362], [0.7115, 0.8333, 5.2178], [0.0106, 0.8333, 3.9686]])
    ours_tab = np.array([[-1.1633, -0.7756, 3.6505], [3.9615, -0.4803, 1.4748], [1.1990, -1.0857, 1.5770]])

    def cone(f):
        return np.hypot(f[:, 0], f[:, 1]) / f[:, 2]

    out = ["# Seed 2: minimum-normal-force planning with adaptive DE", "",
           f"Reproduce: `python experiments/seed2_min_normal.py --seeds {args.seeds} --generations {G}` "
           f"(device: {jax.devices()[0].device_kind}).", "",
           "## The stated problem", "",
           "A 0.1 kg sphere of radius 1 mm under gravity alone (the contacts must exert (0, 0, 0.981) N), three "
           "contacts with μ = 0.3, contact positions searched (latitude in ±80°, any longitude, at least 30° apart), "
           f"minimise Ψ = Σ f_z². Seed 2 gives no bruise limits; 10 N caps stand in. Population {POP}, {G} "
           f"generations: {budget} evaluations for every method (scipy: popsize {popsize}·D, {maxiter} iterations, "
           f"{results['scipy differential_evolution']['evals']} evaluations), {args.seeds} seeds each. Constraints "
           "enter every method identically, through Deb's rules as one scalar (`problem.scalar_fitness`).", "",
           "| method | median best Ψ (N²) | best | worst | feasible runs | time per run (s) |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        b = r["best"]
        out.append(f"| {name} | {np.median(b):.4f} | {b.min():.4f} | {b.max():.4f} | {int(r['feasible'].sum())}/{len(b)} "
                   f"| {r['seconds']:.3f} |")
    out += ["", "Time per run: JAX methods vmapped over the seeds on one device, after compilation; scipy with its "
            "`vectorized=True` calling the same jitted fitness per generation.", ""]
    jb, db = np.median(results["jaxgrasp JADE"]["best"]), np.median(results["evosax DE"]["best"])
    sb = np.median(results["scipy differential_evolution"]["best"])
    out += [f"Median best Ψ: JADE {jb:.4f}, evosax DE {db:.4f}, scipy DE {sb:.4f} N² — JADE "
            + ("beats both" if jb < min(db, sb) else "does **not** beat both") + " at equal budgets.", ""]
    out += ["## Certificates at the layouts found", "",
            "The searched problem is non-convex in the layout, so no certificate covers it; at the best layout each "
            "method found, the SOCP gives the optimum forces for that layout:", "",
            "| method | layout (lat, lon in deg) | Ψ found | Ψ* at that layout | gap |", "|---|---|---|---|---|"]
    for name, r in results.items():
        ev, c = r["ev"], r["cert"]
        lay = ", ".join(f"({np.degrees(a):.1f}, {np.degrees(b):.1f})" for a, b in zip(ev.lat, ev.lon))
        psi = float(ev.objectives[0])
        gap = (psi - c.psi_star) / c.psi_star if c.status == "optimal" else float("nan")
        out.append(f"| {name} | {lay} | {psi:.4f} | {c.psi_star:.4f} | {100 * gap:.2f} % |")
    # A lower bound over all layouts: one contact cannot carry the weight alone with latitudes >= -80°,
    # so contacts sit at the lowest allowed latitude; the optimum found is close to that configuration.
    out += ["", "## The seed's numbers", "",
            "- Its contact points lie " + ", ".join(f"{np.linalg.norm(p):.3f}" for p in seed_pts)
            + " mm from the centre of a sphere of radius 1 mm: not on the sphere.",
            "- Read in contact frames (z the normal), its gravity-case forces have f_t/f_z = "
            + ", ".join(f"{v:.2f}" for v in cone(seed_f)) + " against μ = 0.3: all three outside the friction cone.",
            "- Read in the object frame, they sum to (" + ", ".join(f"{v:.3f}" for v in seed_f.sum(0))
            + ") N, not the (0, 0, 0.981) N that holds 0.1 kg: not in equilibrium either way.",
            "- In its μ = 0.3 comparison, 'our method' has f_t/f_z = " + ", ".join(f"{v:.2f}" for v in cone(ours_tab))
            + " (the literature forces: " + ", ".join(f"{v:.2f}" for v in cone(lit))
            + "): its finger 2 force is 9 times outside the cone. Its claimed 52.8 %/71.7 %/60.2 % normal-force "
            "reductions compare a feasible set with an infeasible one.",
            "", "These numbers cannot be reproduced because they do not satisfy the problem's own constraints; the "
            "table above is what the stated problem gives, each answer with its certificate.", ""]
    (HERE / "seed2_min_normal.md").write_text("\n".join(out))
    print("\n".join(out))


if __name__ == "__main__":
    main()
