"""How many whole NSGA-II runs one ulp in the crowding distances sends down another path (any machine).

    python -m benchmarks.ulp_sensitivity [--batch 4096] [--generations 100] [--fractions 0,2]

On this 2-core CPU (2026-12-17), 4,096 × 100 generations: k = 0, no run changed; k = 2, 14 runs' Ψ
(16 runs' fronts) changed, by up to 2.3 %. About 3 minutes a run.

On an H100 the selection kernel's runs and the XLA selection's parted in 32 of 4,096 scenarios within
100 generations (docs/performance.md); their crowding divisions round differently
(``div.rn.f32`` against XLA's ``div.full.f32``, at most 2 ulp apart). This measures, with the library's
own XLA selection, how many runs a 1-ulp change of the crowding distances alone changes: the run with
``nsga2.crowding_distance`` as it is, then with about 2^-k of its finite positive distances moved up by
one ulp (those whose bits' low k bits are 0), same scenarios and seeds. k = 0 moves every positive
distance and so keeps their order: a control, which must change nothing. Printed, one JSON
line each: how many scenarios' chosen Ψ and first fronts differ from the unperturbed run's, and the
largest relative change of Ψ. It says whether rounding of that size is enough to explain the GPU's
count; it does not say which rounding the GPU did.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.ab_variants import compiled_solver, timed
from benchmarks.nsga2_throughput import scenarios
from jaxgrasp.pipeline import solve
from jaxgrasp.solvers import nsga2


def one_ulp_up(crowding_distance, k: int):
    """``crowding_distance`` with about 2^-k of its finite positive outputs one ulp larger."""

    def perturbed(F, rank, CV):
        crowd = crowding_distance(F, rank, CV)
        low_bits = jax.lax.bitcast_convert_type(crowd, jnp.uint32) & jnp.uint32((1 << k) - 1)
        hit = (low_bits == 0) & jnp.isfinite(crowd) & (crowd > 0)
        return jnp.where(hit, jnp.nextafter(crowd, jnp.inf), crowd)

    return perturbed


def whole_run(keys, scs, generations: int, patch: dict):
    """The library's batch solver traced with ``patch`` (``ab_variants.patched``), compiled, run once."""
    compiled, _ = compiled_solver(keys, scs, generations, patch)
    return timed(compiled, keys, scs)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--generations", type=int, default=100)
    ap.add_argument("--fractions", default="0,2", help="k of 2^-k, comma-separated")
    a = ap.parse_args()
    scs = scenarios(a.batch)
    keys = solve.scenario_keys(0, np.arange(a.batch))
    base, took = whole_run(keys, scs, a.generations, {})
    psi0, front0 = np.asarray(base.psi_evolution), np.asarray(base.front_objectives).reshape(a.batch, -1)
    print(json.dumps({"run": "as_is", "device": jax.devices()[0].device_kind, "batch": a.batch,
                      "generations": a.generations, "seconds": took}), flush=True)
    for k in (int(x) for x in a.fractions.split(",")):
        res, took = whole_run(keys, scs, a.generations, {"crowding_distance": one_ulp_up(nsga2.crowding_distance, k)})
        psi, front = np.asarray(res.psi_evolution), np.asarray(res.front_objectives).reshape(a.batch, -1)
        rel = np.abs(psi - psi0) / np.abs(psi0)
        print(json.dumps({"run": f"one_ulp_up_2^-{k}", "batch": a.batch, "generations": a.generations,
                          "psi_differs": int(np.sum(psi != psi0)),
                          "front_differs": int(np.sum(np.any((front != front0) & ~(np.isnan(front) & np.isnan(front0)), 1))),
                          "max_rel_psi": float(np.nanmax(rel)), "seconds": took}), flush=True)


if __name__ == "__main__":
    main()
