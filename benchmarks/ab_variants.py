"""Candidate rewrites of NSGA-II's hot paths against the library's code, in one process, alternating.

    python -m benchmarks.ab_variants --batch 4096 --generations 100 [--variants packed_peel,lexsort] [--runs 3]

For the GPU, where ``benchmarks.ab_nsga2``'s two checkouts would cost a compile each in two more
processes. Each variant replaces functions of ``jaxgrasp.solvers.nsga2`` while the batch solver is traced
(the library itself is untouched), is compiled with the library's options, and is run ``--runs``
times, alternating with the library's program on the same inputs. Prints one JSON line per variant:
compile time, the runs, the median ratio (library / variant: above 1 means the variant is faster),
and whether every output array is bit-identical to the library's.

Variants:

* ``packed_peel``: the feasible dominance matrix packed 32 individuals to a uint32 word (an eighth of
  the bytes), so that each trip of the front peeling reads 7.7 kB a scenario instead of 57.6 kB.
  On the 2-core CPU it was slower (74–79 s against 54–60 s a call at batch 64, 2000 generations).
* ``lexsort``: the (rank, value) orders by ``jnp.lexsort`` instead of the pairwise ordinals and
  one packed-key sort (the CPU's faster form).
* ``count_order``: the same orders with no sort at all: each index's place counted pairwise (one more
  fused O(N²) count) and inverted by a scatter.
* ``fused_tell`` (the library's form on the GPU: the pairwise tiles as a loop's trips of (16, 256), 8
  warps a program; ``_l8``, ``_l32``: (8, 256) or (32, 256) tiles; ``_w4``: 4 warps; ``_unrolled``: the
  8 tiles of (32, 256) unrolled at 16 warps; ``_rn``: the crowding's
  division correctly rounded, ``div.rn.f32``, rather than XLA's and Triton's ``div.full.f32``): the
  whole environmental selection (ranks, crowding, survivors) as one Pallas kernel a scenario, with
  the merged population on chip (``jaxgrasp.solvers.selection_kernel``, which the library itself runs on an
  NVIDIA GPU). For the GPU; on a CPU it runs in Pallas' interpreter.
* ``count_f32``, ``count_split``: the pairwise counts (ordinals, violations' order) summed in float32,
  or as two uint8 sums of 8 × 30 so that XLA:CPU's tree-reduction rewrite (a reduce-window of 32, after
  the 0/1 matrix is written out) is not used. For the CPU.
* ``sort_order``: the (rank, value) orders with each value's place among the smaller ones found by a
  binary search in ``sort(v)`` instead of counted pairwise.

The "library" every variant is compared with is the XLA form of the selection everywhere
(``JAXGRASP_SELECTION=xla``), so that the kernel's forms are A/B'd against the program it replaces.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.nsga2_throughput import scenarios
from jaxgrasp.model import problem as P
from jaxgrasp.pipeline import solve
from jaxgrasp.solvers import nsga2
from jaxgrasp.solvers import selection_kernel as fused_tell

_WORD = 32


def _pack_bits(mask):
    """``(N,)`` bool → ``(ceil(N / 32),)`` uint32, bit ``b`` of word ``w`` = ``mask[32 w + b]``."""
    n = mask.shape[0]
    words = -(-n // _WORD)
    m = jnp.pad(mask, (0, words * _WORD - n)).reshape(words, _WORD).astype(jnp.uint32)
    return jnp.sum(m << jnp.arange(_WORD, dtype=jnp.uint32), axis=1, dtype=jnp.uint32)


def _dominance_bits(F, feasible):
    """``nsga2.dominance_matrix`` packed: ``(N, ceil(N / 32))`` uint32, bit ``b`` of word ``w`` of row ``j``:
    ``32 w + b`` dominates ``j``."""
    n = F.shape[0]
    words = -(-n // _WORD)
    pad = words * _WORD - n
    Fi = jnp.pad(F, ((0, pad), (0, 0))).reshape(words, _WORD, 1, -1)
    fi = jnp.pad(feasible, (0, pad)).reshape(words, _WORD, 1)  # padding never dominates
    Fj = F[None, None, :, :]
    dom = jnp.all(Fi <= Fj, axis=-1) & jnp.any(Fi < Fj, axis=-1) & fi & feasible[None, None, :]
    shift = jnp.arange(_WORD, dtype=jnp.uint32)[None, :, None]
    return jnp.sum(dom.astype(jnp.uint32) << shift, axis=1, dtype=jnp.uint32).T  # distinct bits: sum = or


def _dominated_by_bits(bits, remaining):
    """``nsga2._dominated_by`` on the packed matrix: any word of (dominators of j) & (remaining) set."""
    return jnp.any((bits & _pack_bits(remaining)[None, :]) != 0, axis=1)


def order_by_counting(rank, v):
    """``nsga2.order_by_rank_then`` without a sort: each index's place in the (rank, v, index) order
    is counted pairwise, as the ordinals are, and the places are inverted by a scatter."""
    n = rank.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    ri, rk, vi, vk = rank[:, None], rank[None, :], v[:, None], v[None, :]
    before = (rk < ri) | ((rk == ri) & ((vk < vi) | ((vk == vi) & (idx[None, :] < idx[:, None]))))
    place = nsga2.count_true(before, axis=1)
    return jnp.zeros(n, dtype=jnp.int32).at[place].set(idx, unique_indices=True)


def _count_f32(mask, axis):
    """``nsga2.count_true`` summed in float32 (exact for fewer than 2**24 terms)."""
    return jnp.sum(mask, axis=axis, dtype=jnp.float32).astype(jnp.int32)


_library_count = nsga2.count_true  # kept before any patch: the fallback of _count_split


def _count_split(mask, axis, parts=8):
    """``nsga2.count_true`` as two short uint8 sums (each under XLA:CPU's 32-long tree-reduction window)."""
    mask = jnp.moveaxis(mask, axis, -1)
    n = mask.shape[-1]
    if n % parts or n >= 2**8:  # the library's own sum where 8 parts do not divide it or uint8 could overflow
        return _library_count(mask, -1)
    m = mask.reshape(mask.shape[:-1] + (parts, n // parts))
    return jnp.sum(jnp.sum(m, axis=-1, dtype=jnp.uint8), axis=-1, dtype=jnp.uint8).astype(jnp.int32)


def order_by_sorting(rank, v):
    """``nsga2.order_by_rank_then`` with each value's place among smaller ones found by sorting, not counted.

    ``#{k: v_k < v_i}`` (a binary search of ``v_i`` in ``sort(v)``) orders the packed (rank, place, index)
    keys exactly as the library's stable ordinal does: equal values share a place and fall back on the
    index, which is the ordinal's own tie rule."""
    n = rank.shape[0]
    if not nsga2.fits_packed(n):
        return jnp.lexsort((v, rank))
    place = jnp.searchsorted(jnp.sort(v), v, side="left", method="scan_unrolled").astype(jnp.int32)
    key = (rank.astype(jnp.int32) * n + place) * n + jnp.arange(n, dtype=jnp.int32)
    return jax.lax.sort(key) % n


VARIANTS = {
    "sort_order": {"order_by_rank_then": order_by_sorting},
    "count_f32": {"count_true": _count_f32},
    "count_split": {"count_true": _count_split},
    "packed_peel": {"dominance_matrix": _dominance_bits, "_dominated_by": _dominated_by_bits},
    "lexsort": {"order_by_rank_then": lambda rank, v: jnp.lexsort((v, rank))},
    "count_order": {"order_by_rank_then": order_by_counting},
    "fused_tell": {"_selection": fused_tell.make_selection()},
    "fused_tell_l8": {"_selection": fused_tell.make_selection(chunk=8)},
    "fused_tell_l32": {"_selection": fused_tell.make_selection(chunk=32)},
    "fused_tell_w4": {"_selection": fused_tell.make_selection(num_warps=4)},
    "fused_tell_unrolled": {"_selection": fused_tell.make_selection(num_warps=16, chunk=32, looped=False)},
    "fused_tell_rn": {"_selection": fused_tell.make_selection(ptx_div=True)},
}


@contextlib.contextmanager
def patched(patch):
    """``jaxgrasp.solvers.nsga2`` with the functions of ``patch`` (a name → function dict) replaced, inside.

    Leaving the block raises if a replacement was never called: a rewrite the library's code never
    reached would be "bit-identical" by running the library twice."""
    saved = {k: getattr(nsga2, k) for k in patch}
    called = set()

    def recording(name, f):
        def g(*args, **kwargs):
            called.add(name)
            return f(*args, **kwargs)

        return g

    try:
        for k, f in patch.items():
            setattr(nsga2, k, recording(k, f))
        yield
    finally:
        for k, f in saved.items():
            setattr(nsga2, k, f)
    if called != set(patch):
        raise RuntimeError(f"the trace never called the rewrite's {sorted(set(patch) - called)}")


def compiled_solver(keys, scs, generations, patch):
    """The library's batch solver, traced with ``patch`` applied and compiled: ``(compiled, seconds)``."""
    st = solve.Settings(population=120, generations=generations, refine=False)
    # The uncached builder: a fresh jit (the cached one would reuse the library's trace), same options.
    fn = solve.batch_solver.__wrapped__(P.Spec(num_contacts=3), st)
    with patched(patch):
        t = time.perf_counter()
        compiled = fn.lower(keys, scs).compile()
    return compiled, time.perf_counter() - t


def _differences(ref, out):
    """Where two outputs differ: per differing leaf, its path, how many elements and the largest gap."""
    found = []
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(ref), jax.tree.leaves(out)):
        x, y = np.asarray(x), np.asarray(y)
        bad = ~((x == y) | (np.isnan(x) & np.isnan(y)) if x.dtype.kind == "f" else (x == y))
        if bad.any():
            gap = np.abs(x.astype(np.float64) - y.astype(np.float64))[bad]
            found.append({"leaf": jax.tree_util.keystr(path), "elements": int(bad.sum()), "of": int(bad.size),
                          "largest_gap": float(np.nanmax(gap)) if np.isfinite(gap).any() else float("inf")})
    return found


def timed(compiled, keys, scs):
    t = time.perf_counter()
    out = jax.block_until_ready(compiled(keys, scs))
    return out, time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--generations", type=int, default=100)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    os.environ["JAXGRASP_SELECTION"] = "xla"  # the baseline: the XLA program the kernel replaces
    scs = scenarios(a.batch)
    keys = solve.scenario_keys(0, np.arange(a.batch))
    base, t_base = compiled_solver(keys, scs, a.generations, {})
    ref, _ = timed(base, keys, scs)  # warm-up; also the outputs every variant is compared with
    print(json.dumps({"variant": "library", "device": jax.devices()[0].device_kind, "batch": a.batch,
                      "generations": a.generations, "compile_s": t_base}), flush=True)
    for name in a.variants.split(","):
        if name not in VARIANTS:
            raise SystemExit(f"--variants: {name!r} is not one of {', '.join(VARIANTS)}")
        try:
            comp, t_c = compiled_solver(keys, scs, a.generations, VARIANTS[name])
            out, _ = timed(comp, keys, scs)
        except Exception as e:  # a rewrite the backend cannot compile: say why, go on with the next
            msg = f"{type(e).__name__}: {e}"  # a compiler's reason is often at the end of a long message
            msg = msg if len(msg) <= 4000 else msg[:1500] + " ... " + msg[-2500:]
            print(json.dumps({"variant": name, "error": msg}), flush=True)
            continue
        diff = _differences(ref, out)
        same = not diff
        tb, tv = [], []
        for r in range(a.runs):
            k = solve.scenario_keys(r + 1, np.arange(a.batch))
            tb.append(timed(base, k, scs)[1])
            tv.append(timed(comp, k, scs)[1])
        print(json.dumps({"variant": name, "compile_s": t_c, "library_s": tb, "variant_s": tv,
                          "speedup": float(np.median(tb) / np.median(tv)), "bit_identical": same,
                          **({"differences": diff} if diff else {})}), flush=True)


if __name__ == "__main__":
    main()
