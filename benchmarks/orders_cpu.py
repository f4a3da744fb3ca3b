"""The ways of ordering 240 values that ``nsga2`` could use, each timed alone on this backend.

``python -m benchmarks.orders_cpu [--batch 64] [--n 240]`` times, for a ``(batch, n)`` array of float32
values with ties, each way inside a 200-trip ``fori_loop`` (so that dispatch drops out), medians of 5,
and prints one JSON line each in µs a call of the whole batch:

* ``pairwise_ordinal``: the library's ``nsga2.ordinal_ranks`` (each value's place counted pairwise);
* ``sort_f32``, ``sort_int32``: a one-operand sort of the floats, or of int32 values;
* ``argsort_int32``: a stable two-operand sort (values, indices), what ``argsort`` lowers to;
* ``binary_search_place``: ``searchsorted(sort(v), v)``, each value's place found by sorting.

It explains ``benchmarks.ab_variants``' ``sort_order`` (docs/performance.md, "Each solver on this CPU").
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp

from benchmarks.roofline_cpu import median_s
from jaxgrasp.solvers import nsga2


def _int32(v):
    return (v * 1000).astype(jnp.int32)  # the values (tenths) as exact integers, ties kept


def _argsort_int32(v):
    _, order = jax.lax.sort((_int32(v), jnp.arange(v.shape[0], dtype=jnp.int32)), num_keys=1, is_stable=True)
    return order


WAYS = {
    "pairwise_ordinal": nsga2.ordinal_ranks,
    "sort_f32": lambda v: jnp.sort(v).astype(jnp.int32),
    "sort_int32": lambda v: jax.lax.sort(_int32(v)),
    "argsort_int32": _argsort_int32,
    "binary_search_place": lambda v: jnp.searchsorted(jnp.sort(v), v, method="scan_unrolled").astype(jnp.int32),
}


def time_way(f, v, trips=200, repeats=5):
    """Median seconds of one call of ``vmap(f)`` on ``v``, from a ``trips``-long ``fori_loop``."""

    def loop(v):
        def body(i, acc):  # the "+ i * 0" keeps XLA from hoisting the call out of the loop
            return acc + jax.vmap(f)(v + i.astype(v.dtype) * 0.0)

        return jax.lax.fori_loop(0, trips, body, jnp.zeros(v.shape, jnp.int32))

    return median_s(jax.jit(loop).lower(v).compile(), v, repeats=repeats) / trips


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--n", type=int, default=240)
    a = ap.parse_args()
    v = jnp.round(jax.random.normal(jax.random.PRNGKey(0), (a.batch, a.n)) * 10) / 10  # ties, as fronts have
    for name, f in WAYS.items():
        print(json.dumps({"way": name, "device": jax.devices()[0].device_kind, "batch": a.batch, "n": a.n,
                          "us_per_call": 1e6 * time_way(f, v)}), flush=True)


if __name__ == "__main__":
    main()
