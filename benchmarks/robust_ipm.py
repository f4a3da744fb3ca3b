"""The robust program (SPEC §11) by the batched interior point (``jaxgrasp.solvers.robust_ipm``) against
Clarabel (``jaxgrasp.solvers.robust.solve_robust``), side by side.

    python -m benchmarks.robust_ipm [--rows 256] [--contacts 3,5] [--reference 256]
        [--precision float64] [--compact [off,]on] [--no-clarabel]
        [--out benchmarks/results/robust_ipm_DEVICE_DATE.json]

Random robust programs: contacts at random latitudes and longitudes on spheres of 2–5 cm, μ 0.4–0.9,
friction error 0–30 %, placement σ 0–2 mm with the default sample count for the contact count
(:func:`jaxgrasp.model.uncertainty.default_samples`), a wrench box on two components, headroom 0–20 %
(about a third feasible). Per contact count: the same verdict, Ψ* relative error and the interior
point's own dual gap; seconds per row of Clarabel (row by row, as ``certificate = "clarabel"``
runs it) and of the interior point (every row in one call, compiled once, timed on a second call).
``--compact off,on``: each loop in one and with its stragglers gathered (``robust_ipm.solve_batch(compact=True)``,
the default, as the pipeline runs it), each's first call (its compilation) and run on the same rows.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from pathlib import Path

import numpy as np


def cases(k: int, n: int, seed: int):
    from jaxgrasp.model import uncertainty as U

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        lat = rng.uniform(-0.4, 0.4, k)
        lon = np.sort(rng.uniform(0, 2 * np.pi, k)) + np.arange(k) * 0.3
        w = np.concatenate([rng.normal(0, 1.0, 3), rng.normal(0, 0.02, 3)])
        spec = U.RobustSpec(friction_rel_error=rng.uniform(0, 0.3), placement_error=rng.uniform(0.0002, 0.002),
                            wrench_margin=(rng.uniform(0, 0.3), 0, 0, 0, 0, rng.uniform(0, 0.01)),
                            force_headroom=rng.uniform(0, 0.2), samples=U.default_samples(k),
                            seed=int(rng.integers(1000)))
        c = dict(radius=rng.uniform(0.02, 0.05), friction=rng.uniform(0.4, 0.9), fg=rng.uniform(5, 10),
                 fm=rng.uniform(2, 5), fmin=rng.uniform(0, 0.3), headroom=spec.force_headroom)
        c["real"] = U.realisations(c["radius"], lat, lon, w, c["friction"], spec)
        out.append(c)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=256)
    ap.add_argument("--contacts", default="3,5")
    ap.add_argument("--reference", type=int, default=256, help="Clarabel solves per contact count")
    ap.add_argument("--precision", default="float64")
    ap.add_argument("--compact", default="on", help="on, off or both (off,on): the loops gathered or not")
    ap.add_argument("--no-clarabel", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import jax

    from jaxgrasp.solvers import robust as R
    from jaxgrasp.solvers.robust_ipm import solve_robust_rows

    device = jax.devices()[0]
    results = dict(date=datetime.date.today().isoformat(), device=f"{device.platform}: {device.device_kind}",
                   jax=jax.__version__, rows=args.rows, runs=[])
    for k in map(int, args.contacts.split(",")):
        cs = cases(k, args.rows, seed=k)
        reals = [c["real"] for c in cs]
        col = lambda key: np.array([c[key] for c in cs])  # noqa: E731
        call = lambda prec, compact: solve_robust_rows(  # noqa: E731
            reals, col("fg"), col("fm"), col("fmin"), None, col("headroom"), friction=col("friction"), precision=prec,
            diagnose=False, fallback=False, compact=compact)
        ref = None
        m = min(args.reference, args.rows)
        if not args.no_clarabel:
            t0 = time.perf_counter()
            ref = [R.solve_robust(c["real"], c["fg"], c["fm"], c["fmin"], None, c["headroom"], diagnose=False)
                   for c in cs[:m]]
            t_ref = (time.perf_counter() - t0) / m
        for prec, compact in [(p, c) for p in args.precision.split(",") for c in args.compact.split(",")]:
            compact = {"off": False, "on": True}[compact]
            t0 = time.perf_counter()
            call(prec, compact)
            t_first = time.perf_counter() - t0
            t0 = time.perf_counter()
            plans = call(prec, compact)
            t_ipm = (time.perf_counter() - t0) / args.rows
            opt = [p for p in plans if p.status == "optimal"]
            run = dict(contacts=k, realisations=int(reals[0].grasp.shape[0]), precision=prec, compact=compact,
                       first_call_s=t_first, ipm_s_per_row=t_ipm,
                       optimal=len(opt), infeasible=sum(p.status == "infeasible" for p in plans),
                       not_converged=sum(p.status == "error" for p in plans),
                       dual_gap_rel_max=max([(p.psi - p.dual) / max(1.0, p.psi) for p in opt] + [0.0]))
            if ref is not None:
                both = [(p, q) for p, q in zip(plans, ref) if p.status == q.status == "optimal"]
                run.update(compared=m, same_verdict=sum(p.status == q.status for p, q in zip(plans, ref)),
                           psi_rel_error_max=max([abs(p.psi - q.psi) / max(q.psi, 1e-3) for p, q in both] + [0.0]),
                           clarabel_s_per_row=t_ref, speedup=t_ref / t_ipm)
            results["runs"].append(run)
            print(json.dumps(run))
    out = Path(args.out or Path(__file__).parent / "results" /
               f"robust_ipm_{device.platform}_{results['date']}.json")
    out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
