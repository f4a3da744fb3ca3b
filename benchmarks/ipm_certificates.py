"""The batched JAX interior point (``jaxgrasp.solvers.ipm``) against cvxpy + Clarabel, side by side.

    python -m benchmarks.ipm_certificates [--n 10000] [--batch 1024] [--contacts 3,5]
        [--reference 2000] [--precision float64,float32] [--compact off[,on]]
        [--out benchmarks/results/ipm_DEVICE_DATE.json]

Random fixed-layout scenarios (contacts at random latitudes and longitudes on spheres of 2–6 cm,
μ 0.3–0.9, f_g 3–10 N, f_m 1–5 N, f_min 0–0.5 N, random wrenches: about a third feasible):

* agreement: every scenario certified by both; the same verdict, and Ψ* of the optimal ones,
  relative error (``--reference`` limits how many Clarabel solves; 0 = all ``--n``);
* float32: float32 iterations, then each polished in float64 (``ipm.solve_batch(polish=True)``), as
  ``certify_rows`` runs it;
* speed: seconds per scenario of Clarabel (one scenario at a time, as ``certificate = "clarabel"``
  runs) and of the interior point at ``--batch`` as ``certify_rows`` runs it (the batch, then
  phase I for any it leaves unconverged; compiled once, timed on a second call), batch by batch on
  the same scenarios one after the other; the ratio is the median of the batches' ratios
  (``speedup_range``: their smallest and largest). ``--reference 0`` on a machine without cvxpy: ``--no-clarabel`` times the interior
  point alone;
* ``--compact off,on``: each loop in one (the default) and with its stragglers gathered
  (``ipm.solve_batch(compact=True)``), each's compilation and run on the same scenarios.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from pathlib import Path

import numpy as np


def scenarios(k: int, n: int, seed: int):
    import jax
    import jax.numpy as jnp

    from jaxgrasp.model.layout import layout_grasp

    rng = np.random.default_rng(seed)
    lat = rng.uniform(-0.5, 0.5, (n, k))
    lon = np.sort(rng.uniform(0, 2 * np.pi, (n, k)), 1) + np.arange(k) * 0.3
    r = rng.uniform(0.02, 0.06, n)
    G = np.asarray(jax.jit(jax.vmap(lambda a, b, c: layout_grasp(a, b, c)[2]))(jnp.asarray(r), jnp.asarray(lat),
                                                                            jnp.asarray(lon)), float)
    w = np.concatenate([rng.normal(0, 2, (n, 3)), rng.normal(0, 0.05, (n, 3))], 1)
    return dict(G=G, w=w, r=r, mu=rng.uniform(0.3, 0.9, n), fg=rng.uniform(3, 10, n), fm=rng.uniform(1, 5, n),
                fmin=rng.uniform(0, 0.5, n))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--contacts", default="3,5")
    ap.add_argument("--reference", type=int, default=2000, help="Clarabel solves per contact count (0: all)")
    ap.add_argument("--precision", default="float64,float32")
    ap.add_argument("--compact", default="off", help="off, on or both (off,on): the loops gathered or not")
    ap.add_argument("--no-clarabel", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    compacts = [{"off": False, "on": True}[c] for c in args.compact.split(",")]

    import jax
    import jax.numpy as jnp

    from jaxgrasp.solvers import ipm, ipm_rows

    device = jax.devices()[0]
    results = dict(date=datetime.date.today().isoformat(), device=f"{device.platform}: {device.device_kind}",
                   jax=jax.__version__, n=args.n, batch=args.batch, runs=[])
    precs = args.precision.split(",")
    for k in map(int, args.contacts.split(",")):
        d = scenarios(k, args.n, seed=k)
        m = args.n if args.reference == 0 else min(args.reference, args.n)
        clarabel = not args.no_clarabel
        if clarabel:
            from jaxgrasp.solvers.certificate import certify

            certify(d["G"][0], d["w"][0], d["mu"][0], d["fg"][0], d["fm"][0], d["fmin"][0], diagnose=False)  # build
        ref, t_ref = [], []
        variants = [(p, c) for p in precs for c in compacts]
        runs = {v: dict(status=[], psi=[], t=[], compile_s=None) for v in variants}
        build = jax.jit(jax.vmap(ipm.build))
        # Batch by batch: the interior point in each precision, then Clarabel on the same scenarios, so
        # the ratio of each batch compares runs made within seconds of each other on this machine.
        for b0 in range(0, args.n, args.batch):
            idx = np.minimum(np.arange(b0, b0 + args.batch), args.n - 1)
            keep = min(args.batch, args.n - b0)
            for prec, compact in variants:
                r = runs[prec, compact]
                with jax.enable_x64(True):  # float32 is polished in float64, as certify_rows runs it
                    dt = jnp.float64 if prec == "float64" else jnp.float32
                    polish = prec == "float32"
                    pr = build(*[jnp.asarray(d[c][idx], dt) for c in ("G", "w", "r", "mu", "fg", "fm", "fmin")])
                    if r["compile_s"] is None:
                        t0 = time.perf_counter()
                        ipm.solve_batch.lower(pr, polish=polish, rolled=polish, compact=compact).compile()
                        r["compile_s"] = time.perf_counter() - t0
                    # What certify_rows runs: the batch, then phase I for any it leaves unconverged
                    # (a first call compiles that for the sub-batch's size; the second is timed).
                    ipm_rows.solve_rows(pr, keep, polish, compact)
                    t0 = time.perf_counter()
                    sol = ipm_rows.solve_rows(pr, keep, polish, compact)
                    r["t"].append((time.perf_counter() - t0) / args.batch)
                    r["status"] += list(np.asarray(sol.status)[:keep])
                    r["psi"] += list(np.asarray(sol.psi, float)[:keep])
            todo = range(b0, min(b0 + keep, m))
            if clarabel and len(todo):
                t0 = time.perf_counter()
                ref += [certify(d["G"][i], d["w"][i], d["mu"][i], d["fg"][i], d["fm"][i], d["fmin"][i],
                                diagnose=False) for i in todo]
                t_ref.append((time.perf_counter() - t0) / len(todo))
        for prec, compact in variants:
            r = runs[prec, compact]
            status = np.asarray(r["status"])
            run = dict(contacts=k, precision=prec, compact=compact, compile_s=r["compile_s"],
                       ipm_s_per_scenario=float(np.median(r["t"])),
                       optimal=int(np.sum(status == 0)), infeasible=int(np.sum(status == 1)),
                       not_converged=int(np.sum(status == 2)))
            if clarabel:
                verdict_ref = np.array([0 if c.status == "optimal" else 1 if c.status == "infeasible" else 2
                                        for c in ref])
                st = status[:m]
                both = (st == 0) & (verdict_ref == 0)
                psi_ref = np.array([c.psi_star for c in ref])
                rel = np.abs(np.asarray(r["psi"][:m])[both] - psi_ref[both]) / np.maximum(np.abs(psi_ref[both]), 1e-3)
                ratios = np.asarray(t_ref) / np.asarray(r["t"][:len(t_ref)])
                run.update(compared=m, same_verdict=int(np.sum(st == verdict_ref)),
                           psi_rel_error_max=float(rel.max()) if rel.size else None,
                           clarabel_s_per_scenario=float(np.median(t_ref)), speedup=float(np.median(ratios)),
                           speedup_range=[float(ratios.min()), float(ratios.max())])
            results["runs"].append(run)
            print(json.dumps(run))
    out = Path(args.out or Path(__file__).parent / "results" /
               f"ipm_{device.platform}_{results['date']}.json")
    out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
