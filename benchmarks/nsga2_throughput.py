"""NSGA-II throughput on the seed-1 picking stage: jaxgrasp (any device) vs pymoo (CPU).

Same problem, same exact-equilibrium formulation (the null-space parameterisation:
3 variables, objectives Ψ and Φ, the constraints of SPEC §4), population 120, the
same number of generations, in the same run. Prints one JSON line per measurement
and a table of ratios.

    python -m benchmarks.nsga2_throughput --batches 1,8,64 --generations 2000 [--pymoo 3]

On the GPU: ``--batches 1,64,1024,4096,16384`` (no pymoo there).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.model import problem as P
from jaxgrasp.pipeline.solve import Settings, batch_solver, scenario_keys
from jaxgrasp.solvers.certificate import certify

WRENCH = np.array([0, -3, -5.2, 0, -0.1, -0.17])


def scenarios(n, seed=0):
    """n seed-1 picking scenarios: friction 0.45–0.7, the three contacts jittered about the equator.

    Built in one vmapped call (a Python loop took 7 ms a scenario, minutes at 65,536), from the
    same draws in the same order as one ``rng.uniform`` per field and scenario.
    """
    u = np.random.default_rng(seed).random((n, 7))
    lon = np.deg2rad([0, 120, 240]) + (-0.2 + 0.4 * u[:, 0:3])
    friction = 0.45 + 0.25 * u[:, 3]
    lat = -0.1 + 0.2 * u[:, 4:7]
    make = lambda mu, la, lo: P.make_scenario(  # noqa: E731
        radius=0.062, mass=0.112, friction=mu, grasp_limit=7.5, manipulation_limit=3.5, wrench=WRENCH, lat=la, lon=lo)
    return jax.jit(jax.vmap(make))(jnp.asarray(friction), jnp.asarray(lat), jnp.asarray(lon))


def hypervolume(F, ref):
    """2-D hypervolume of the points F (minimised) against ``ref``."""
    F = F[np.all(F < ref, axis=1)]
    if not len(F):
        return 0.0
    F = F[np.argsort(F[:, 0])]
    hv, best_y = 0.0, ref[1]
    for x, y in F:
        if y < best_y:
            hv += (ref[0] - x) * (best_y - y)
            best_y = y
    return hv


def bench_jaxgrasp(batch, generations, repeats, refine=False):
    st = Settings(population=120, generations=generations, refine=refine)
    spec = P.Spec(num_contacts=3)
    fn = batch_solver(spec, st)
    scs = scenarios(batch)
    t = time.perf_counter()
    res = jax.block_until_ready(fn(scenario_keys(0, np.arange(batch)), scs))
    first = time.perf_counter() - t
    times = []
    for r in range(repeats):
        t = time.perf_counter()
        res = jax.block_until_ready(fn(scenario_keys(r + 1, np.arange(batch)), scs))
        times.append(time.perf_counter() - t)
    med = float(np.median(times))
    return dict(solver="jaxgrasp", batch=batch, generations=generations, first_call_s=first,
                compile_s=max(first - med, 0.0), median_s=med, scenarios_per_s=batch / med), res, scs


def bench_pymoo(generations, repeats, sc, seed0=0):
    from pymoo.algorithms.moo.nsga2 import NSGA2
    from pymoo.core.problem import Problem
    from pymoo.operators.crossover.sbx import SBX
    from pymoo.operators.mutation.pm import PM
    from pymoo.optimize import minimize

    spec = P.Spec(num_contacts=3)
    eq = P.prepare(sc)
    lo, hi = (np.asarray(v, float) for v in P.bounds(sc, spec))
    ev = jax.jit(lambda X: P.evaluate_population(X, sc, eq, spec))  # used to check the NumPy twin

    f0, N = np.asarray(eq.particular, float), np.asarray(eq.basis, float)
    mu, fm, fg = float(sc.friction), float(sc.manipulation_limit), float(sc.grasp_limit)
    alpha = np.arctan(mu)

    def numpy_eval(X):
        """The same formulation in NumPy (pymoo's native way): f = G⁺w + Nλ, SPEC §4-§5."""
        f = (f0[None, :] + X @ N.T).reshape(-1, 3, 3)
        ft = np.hypot(f[..., 0], f[..., 1])
        fz = f[..., 2]
        G = np.concatenate([ft - mu * fz, ft - fm, fz - fg, -fz], axis=1)
        beta = np.arctan2(ft, fz)
        F = np.stack([np.sum(fz**2, 1), np.mean((beta - alpha) / (beta + alpha), 1)], 1)
        return F, G

    class Grasp(Problem):
        def __init__(self):
            super().__init__(n_var=3, n_obj=2, n_ieq_constr=12, xl=lo, xu=hi)

        def _evaluate(self, X, out, *a, **k):
            out["F"], out["G"] = numpy_eval(X)

    # The NumPy evaluation agrees with jaxgrasp's (same problem for both solvers).
    Xt = lo + (hi - lo) * np.random.default_rng(0).uniform(size=(50, 3))
    e = ev(jnp.asarray(Xt, jnp.float32))
    assert np.allclose(numpy_eval(Xt)[0], np.asarray(e.objectives), rtol=1e-4, atol=1e-4)

    times, fronts = [], []
    for r in range(repeats):
        alg = NSGA2(pop_size=120, crossover=SBX(prob=0.8, eta=15), mutation=PM(prob=0.5, eta=20))
        t = time.perf_counter()
        res = minimize(Grasp(), alg, ("n_gen", generations), seed=seed0 + r, verbose=False)
        times.append(time.perf_counter() - t)
        fronts.append(np.atleast_2d(res.F) if res.F is not None else np.zeros((0, 2)))
    return dict(solver="pymoo", batch=1, generations=generations, median_s=float(np.median(times)),
                scenarios_per_s=1.0 / float(np.median(times))), fronts


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="1,8,64")
    ap.add_argument("--generations", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pymoo", type=int, default=0, help="pymoo repeats (0: skip)")
    ap.add_argument("--pymoo-only", action="store_true", help="measure pymoo and the batch-1 quality only")
    args = ap.parse_args()
    d = jax.devices()[0]
    print(json.dumps({"device": d.platform, "kind": d.device_kind, "jax": jax.__version__}), flush=True)
    rows = []
    last = None
    for b in [int(x) for x in args.batches.split(",")]:
        row, res, scs = bench_jaxgrasp(b, args.generations, args.repeats)
        rows.append(row)
        print(json.dumps(row), flush=True)
        last = (res, scs)
    # Front quality of the first scenario: hypervolume and min Ψ against Ψ*.
    res, scs = last
    sc0 = jax.tree.map(lambda a: a[0], scs)
    _, _, G = P.layout_grasp(sc0.radius, sc0.lat, sc0.lon)
    try:
        star = certify(np.asarray(G, float), np.asarray(sc0.wrench, float), float(sc0.friction), 7.5, 3.5).psi_star
    except ImportError:  # no cvxpy on this machine (the GPU machine): report the front's min Ψ only
        star = float("nan")
    ref = np.array([2 * star if np.isfinite(star) else 200.0, 0.0])
    Fj = np.asarray(res.front_objectives[0])[np.asarray(res.front_mask[0])]
    quality = {"psi_star": star, "jaxgrasp_min_psi_gap": float((Fj[:, 0].min() - star) / star),
               "jaxgrasp_hv": hypervolume(Fj, ref)}
    if args.pymoo:
        prow, fronts = bench_pymoo(args.generations, args.pymoo, sc0)
        print(json.dumps(prow), flush=True)
        quality["pymoo_min_psi_gap"] = float(np.median([(f[:, 0].min() - star) / star for f in fronts if len(f)]))
        quality["pymoo_hv"] = float(np.median([hypervolume(f, ref) for f in fronts]))
        for r in rows:
            r["ratio_vs_pymoo"] = r["scenarios_per_s"] / prow["scenarios_per_s"]
    print(json.dumps(quality), flush=True)
    print("\n| batch | median s | scenarios/s | compile s |" + (" × pymoo |" if args.pymoo else ""))
    for r in rows:
        print(f"| {r['batch']} | {r['median_s']:.3f} | {r['scenarios_per_s']:.2f} | {r['compile_s']:.1f} |"
              + (f" {r['ratio_vs_pymoo']:.1f} |" if args.pymoo else ""))


if __name__ == "__main__":
    main()
