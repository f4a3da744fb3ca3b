"""Searched layouts: the joint search against the bilevel one, on seed 1's picking stage.

    python -m benchmarks.layout_search [--contacts 3,4] [--out benchmarks/results/layout_search_DEVICE_DATE.json]

Seed 1's peach as the seed prints it (r = 0.062 m, μ = 0.51, f_g 7.5 N, f_m 3.5 N; the picking
stage's wrench; latitudes ±60°, contacts ≥ 30° apart: ``experiments/peach_search.toml``). Each run
is ``jaxgrasp solve`` end to end in this process (compilation, search, certificate, outputs), so
its wall time is what a user waits for:

* joint: NSGA-II over coordinates and internal forces, the seed's settings (population 120,
  2,000 generations), and the same with 500 generations;
* bilevel: adaptive DE and NSGA-II over coordinates only, the forces the interior point's optimum
  at each layout (population 64, 100 generations).

Reported per run: wall seconds, Ψ of the answer, Ψ* (the certificate at its layout), and Ψ against
the lowest Ψ any run found for that contact count.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

RUNS = {
    "joint nsga2 120x2000": dict(layout_search="joint", algorithm="nsga2", population=120, generations=2000),
    "joint nsga2 120x500": dict(layout_search="joint", algorithm="nsga2", population=120, generations=500),
    "bilevel ade 64x100": dict(layout_search="bilevel", algorithm="ade", population=64, generations=100),
    "bilevel nsga2 64x100": dict(layout_search="bilevel", algorithm="nsga2", population=64, generations=100),
}


def config(k: int, solver: dict) -> dict:
    data = tomllib.loads((ROOT / "experiments" / "peach_search.toml").read_text())
    data["fruit"]["radius"] = 0.062  # as seed 1 prints it (experiments/seed1_peach.md)
    data["contacts"]["count"] = k
    data["objective"]["weights"] = [1.0] * k
    data["stages"] = [s for s in data["stages"] if s["name"] == "picking"]
    data["solver"] = data["solver"] | solver
    return data


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--contacts", default="3,4")
    ap.add_argument("--runs", default=",".join(RUNS), help="comma-separated names of RUNS")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import jax

    from jaxgrasp.pipeline.config import parse_config
    from jaxgrasp.pipeline.sweep import run_solve

    device = jax.devices()[0]
    results = dict(date=datetime.date.today().isoformat(), device=f"{device.platform}: {device.device_kind}",
                   jax=jax.__version__, runs=[])
    for k in map(int, args.contacts.split(",")):
        found = []
        for name in args.runs.split(","):
            with tempfile.TemporaryDirectory() as out:
                t0 = time.perf_counter()
                run_solve(parse_config(config(k, RUNS[name])), out, force=True, log=lambda *a: None)
                wall = time.perf_counter() - t0
                row = next(csv.DictReader(open(Path(out) / "forces.csv")))
            run = dict(contacts=k, run=name, wall_s=round(wall, 1), status=row["status"], psi=float(row["psi"]),
                       psi_star=float(row["psi_star"]),
                       layout_deg=[[round(float(row[f"lat_deg_{i}"]), 1), round(float(row[f"lon_deg_{i}"]), 1)]
                                   for i in range(1, k + 1)])
            found.append(run)
            print(json.dumps(run), flush=True)
        best = min(r["psi"] for r in found if r["status"] == "feasible")
        for r in found:
            r["above_best"] = r["psi"] / best - 1.0 if r["status"] == "feasible" else None
        results["runs"] += found
    out = Path(args.out or ROOT / "benchmarks" / "results" / f"layout_search_{device.platform}_{results['date']}.json")
    out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
