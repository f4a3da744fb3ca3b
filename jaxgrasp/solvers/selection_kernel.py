"""NSGA-II's environmental selection (``nsga2.tell``'s ranks, crowding and survivors) as one Pallas kernel.

``nsga2.selection`` runs it where the program is lowered for an NVIDIA GPU and ``[solver] selection``
is ``"auto"`` (the default). One program a scenario keeps the merged population's objectives and violations
(240 individuals, padded to 256) on chip for the whole selection, so the (N, N) dominance matrix, the
ordinals and the sorts of the XLA program (83 % of a generation in an H100 profile) never reach HBM:

* the fronts are peeled as the library peels them, but each trip recomputes "dominated by a remaining
  individual" from the objectives (two comparisons a pair) instead of reading the stored matrix;
* the three (rank, value) orders are counted pairwise (each index's place in the order), not sorted;
  the places are inverted by a scatter into a small scratch vector, from which the neighbours, the
  front's ends and the survivors are gathered;
* each pairwise pass is a loop over tiles of (16, 256) (``chunk``), one tile live at a time (74
  registers a thread for sm_90a and no spills; unrolled, 255 and 2 KB of spills, counted by ``ptxas -v``
  on the Triton IR Pallas lowers, 2026-12-17).

Every step mirrors the library's arithmetic (the same ordinals, keys, spans and the same two additions
of the crowding), so the outputs are bit-identical to ``nsga2.tell`` where the crowding's one division
rounds as the XLA program's does. In Pallas' interpreter (CPU) both are IEEE division. On an NVIDIA GPU
XLA lowers an f32 division to PTX ``div.full.f32`` (LLVM's ``-nvptx-prec-divf32=1``, set in XLA's
``nvptx_backend.cc``), which can be up to 2 ulp from the correctly rounded quotient, and so does
Triton's own ``a / b``: that is the default here. ``ptx_div=True`` divides with the correctly rounded
``div.rn.f32`` by inline PTX instead; that was the default until 2026-12-17, when on an H100 whole runs
with the kernel were 10.2x faster than with the XLA selection but not bit-identical (32 of 4,096 runs
differed after 100 generations). ``benchmarks.fused_check`` compares both divisions with the XLA
selection on the same inputs: on an H200 (2026-12-20), over 4,096 scenarios × 100 generations, the
default differed in none of the 409,600 selections and ``div.rn.f32`` in 395,092 (their crowding).

On a CPU the kernel runs in Pallas' interpreter (slow, for the tests only).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl


def _pad_size(n: int) -> int:
    return max(16, 1 << (n - 1).bit_length())


def _div(a, b, exact_ptx: bool):
    if not exact_ptx:
        return a / b
    from jax.experimental.pallas import triton as plgpu

    return plgpu.elementwise_inline_asm("div.rn.f32 $0, $1, $2;", args=[a, b], constraints="=f,f,f", pack=1,
                                        result_shape_dtypes=[jax.ShapeDtypeStruct(a.shape, a.dtype)])[0]


def _barrier(on_gpu: bool):
    if on_gpu:
        from jax.experimental.pallas import triton as plgpu

        plgpu.debug_barrier()


def _fold(reduce, total, part):
    """One tile's reduction folded into the running one (a sum or a maximum)."""
    return total + part if reduce is jnp.sum else jnp.maximum(total, part)


def _pairwise(reduce, fn, k_side, j_side, *, chunk: int):
    """``reduce`` over the other individual ``k`` of ``fn(k, *k_side, *j_side)`` → ``(P,)``, one per subject ``j``.

    ``fn`` sees ``(c, 1)`` slices of the ``k`` side (``k`` its indices, padding excluded by the caller's
    ``k < n``) and ``(1, P)`` rows of the ``j`` side. The ``k`` axis is cut into ``P / chunk`` tiles
    of ``(chunk, P)``, each reduced and folded in: a (256, 256) tile is 256 values a thread at 8 warps,
    a (32, 256) one 32.
    """
    p = j_side[0].shape[0]
    parts = p // chunk
    k = jax.lax.broadcasted_iota(jnp.int32, (p,), 0)
    cut = [jnp.split(x, parts) if parts > 1 else [x] for x in (k, *k_side)]
    rows = [x[None, :] for x in j_side]
    total = None
    for c in range(parts):
        part = reduce(fn(*(x[c][:, None] for x in cut), *rows), axis=0)
        total = part if total is None else _fold(reduce, total, part)
    return total


def _pairwise_looped(reduce, fn, k_side, j_side, *, chunk: int, side_ref, on_gpu: bool):
    """:func:`_pairwise` with the tiles as the trips of a loop, not unrolled: the ``k`` side is stored
    in ``side_ref`` (``(3, P)`` f32 scratch, integers bit-cast) and each trip loads its ``chunk`` rows,
    so that one tile's values are live at a time. The folds are of int32 counts or 0/1 maxima: the
    order of the trips changes nothing."""
    p = j_side[0].shape[0]
    as_f32 = lambda x: x if x.dtype == jnp.float32 else jax.lax.bitcast_convert_type(x, jnp.float32)  # noqa: E731
    _barrier(on_gpu)  # the previous pairwise pass has read side_ref
    for i, x in enumerate(k_side):
        side_ref[i, :] = as_f32(x)
    _barrier(on_gpu)
    rows = [x[None, :] for x in j_side]

    def trip(c, total):
        lo = pl.multiple_of(c * chunk, chunk)
        ks = [side_ref[i, pl.ds(lo, chunk)] for i in range(len(k_side))]
        ks = [v if x.dtype == jnp.float32 else jax.lax.bitcast_convert_type(v, x.dtype) for v, x in zip(ks, k_side)]
        k = lo + jax.lax.broadcasted_iota(jnp.int32, (chunk,), 0)
        part = reduce(fn(k[:, None], *(v[:, None] for v in ks), *rows), axis=0)
        return _fold(reduce, total, part)

    return jax.lax.fori_loop(0, p // chunk, trip, jnp.zeros((p,), jnp.int32))


def _kernel(f0_ref, f1_ref, cv_ref, rank_ref, crowd_ref, keep_ref, perm_ref, side_ref, *, n: int, needed: int,
            on_gpu: bool, chunk: int, ptx_div: bool, looped: bool):
    """One scenario: ``(P,)`` inputs (the first ``n`` valid), ``(P,)`` outputs; ``perm_ref`` and
    ``side_ref`` are scratch."""
    p = f0_ref.shape[0]
    j = jax.lax.broadcasted_iota(jnp.int32, (p,), 0)
    valid = j < n
    f0, f1, cv = f0_ref[...], f1_ref[...], cv_ref[...]
    feas = (cv <= 0.0) & valid
    if looped:
        pair = functools.partial(_pairwise_looped, chunk=chunk, side_ref=side_ref, on_gpu=on_gpu)
    else:
        pair = functools.partial(_pairwise, chunk=chunk)

    def count(fn, k_side, j_side):
        """The number of valid ``k`` for which ``fn`` holds, for each subject."""
        return pair(jnp.sum, lambda k, *a: ((k < n) & fn(k, *a)).astype(jnp.int32), k_side, j_side)

    # nsga2.rank_population: peel feasible fronts until `needed` are ranked
    def cond(c):
        _, remaining, _, ranked = c
        return (jnp.max(remaining) > 0) & (ranked < needed)

    def body(c):
        rank, remaining, r, ranked = c
        # "dominated by a remaining individual", recomputed each trip from the objectives (two
        # comparisons a pair) rather than held. remaining ⊂ feasible, and a remaining subject is
        # feasible: the library's feasibility factors of the dominance matrix change nothing here.
        dominated = pair(jnp.max, lambda k, a0, a1, rem, b0, b1: jnp.where(
            (a0 <= b0) & (a1 <= b1) & ((a0 < b0) | (a1 < b1)), rem, 0), (f0, f1, remaining), (f0, f1))
        front = (remaining > 0) & (dominated == 0)
        return (jnp.where(front, r, rank), jnp.where(front, 0, remaining), r + 1,
                ranked + jnp.sum(front.astype(jnp.int32)))

    init = (jnp.zeros((p,), jnp.int32), feas.astype(jnp.int32), jnp.int32(0), jnp.int32(0))
    rank, remaining, num_fronts, _ = jax.lax.while_loop(cond, body, init)
    rank = jnp.where(remaining > 0, num_fronts, rank)
    num_fronts = num_fronts + (jnp.max(remaining) > 0).astype(jnp.int32)
    worse_cv = count(lambda k, ck, fk, cj: (fk == 0) & (ck < cj), (cv, feas.astype(jnp.int32)), (cv,))
    rank = jnp.where(feas, rank, num_fronts + worse_cv)

    # the (rank, ·) orders: each front's first and last places are shared by every order
    start = count(lambda k, rk, rj: rk < rj, (rank,), (rank,))
    stop = count(lambda k, rk, rj: rk <= rj, (rank,), (rank,)) - 1
    last_place = jnp.int32(n - 1)

    def places(v):
        """Each valid index's place in the library's (rank, ordinal of v, index) order; padding keeps its own."""
        ordinal = count(lambda k, vk, vj, jj: (vk < vj) | ((vk == vj) & (k < jj)), (v,), (v, j))
        key = (rank * n + ordinal) * n + j
        return jnp.where(valid, count(lambda k, a, b: a < b, (key,), (key,)), j)

    # nsga2.crowding_distance
    crowd = jnp.zeros((p,), f0.dtype)
    for v_ref, v in ((f0_ref, f0), (f1_ref, f1)):
        place = places(v)
        perm_ref[place] = j  # perm[place] = index
        _barrier(on_gpu)
        at = lambda q: v_ref[perm_ref[jnp.clip(q, 0, last_place)]]  # noqa: E731 (value at a place)
        f_prev, f_next, f_start, f_stop = at(place - 1), at(place + 1), at(start), at(stop)
        _barrier(on_gpu)  # every gather done before the next order overwrites perm
        span = f_stop - f_start
        span = jnp.where(span > 0, span, 1.0)
        interior = (place != start) & (place != stop)
        crowd = crowd + jnp.where(interior, _div(f_next - f_prev, span, on_gpu and ptx_div), jnp.inf)
    crowd = jnp.where(feas, crowd, 0.0)

    # nsga2.survivors: the order by (rank, −crowding)
    keep_ref[places(-crowd)] = j
    rank_ref[...] = rank
    crowd_ref[...] = crowd


@functools.lru_cache(maxsize=None)
def pallas_call_for(n: int, needed: int, p: int, dtype, on_gpu: bool, num_warps: int, chunk: int, ptx_div: bool,
          looped: bool):
    kernel = functools.partial(_kernel, n=n, needed=needed, on_gpu=on_gpu, chunk=min(chunk, p), ptx_div=ptx_div,
                               looped=looped)
    out_shape = (jax.ShapeDtypeStruct((p,), jnp.int32), jax.ShapeDtypeStruct((p,), dtype),
                 jax.ShapeDtypeStruct((p,), jnp.int32), jax.ShapeDtypeStruct((p,), jnp.int32),
                 jax.ShapeDtypeStruct((3, p) if looped else (1,), jnp.float32))
    kw = {}
    if on_gpu:
        from jax.experimental.pallas import triton as plgpu

        kw["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    return pl.pallas_call(kernel, out_shape=out_shape, interpret=not on_gpu, **kw)


def select(F, CV, needed: int, *, num_warps: int = 8, chunk: int = 16, ptx_div: bool = False,
           looped: bool = True, on_gpu: bool | None = None):
    """``(rank (n,), crowding (n,), keep (needed,))`` of a merged population ``F (n, 2)``, ``CV (n,)``:
    what ``nsga2.tell`` computes with ``rank_population``, ``crowding_distance`` and ``survivors``.

    ``num_warps``: a program's warps (GPU); ``chunk``: rows of a pairwise tile; ``ptx_div``: on the GPU,
    the crowding's division as IEEE ``div.rn.f32`` (inline PTX) rather than Triton's own
    ``div.full.f32``, which is XLA's too (the default, so that the outputs are XLA's); ``looped``:
    the pairwise tiles as a loop's trips (:func:`_pairwise_looped`) rather than unrolled."""
    n, m = F.shape
    if m != 2:
        raise ValueError(f"fused_tell: F has {m} objectives; the kernel is written for 2")
    if chunk < 1 or chunk & (chunk - 1):
        raise ValueError(f"fused_tell: chunk = {chunk}; allowed: a power of 2 (rows of a pairwise tile)")
    if on_gpu is None:
        on_gpu = jax.default_backend() == "gpu"
    p = _pad_size(n)
    pad = lambda x: jnp.pad(x, (0, p - n))  # noqa: E731
    call = pallas_call_for(n, needed, p, F.dtype, on_gpu, num_warps, chunk, ptx_div, looped)
    rank, crowd, keep, *_ = call(pad(F[:, 0]), pad(F[:, 1]), pad(CV))
    return rank[:n], crowd[:n], keep[:needed]


def make_selection(num_warps: int = 8, chunk: int = 16, ptx_div: bool = False, looped: bool = True,
                   on_gpu: bool | None = None):
    """A drop-in for ``nsga2.selection`` (what ``nsga2.tell`` selects with) that runs the kernel."""
    return functools.partial(select, num_warps=num_warps, chunk=chunk, ptx_div=ptx_div, looped=looped,
                             on_gpu=on_gpu)
