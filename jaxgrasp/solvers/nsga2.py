"""NSGA-II (Deb, Pratap, Agarwal & Meyarivan 2002) with fixed shapes, for jit and vmap.

Pure functions in the optax/evosax style:

* :func:`init` ``(X, F, CV) -> State`` ranks an evaluated initial population;
* :func:`ask` ``(key, state, params, lower, upper) -> X`` makes offspring by binary
  tournament on (rank, crowding), SBX crossover and polynomial mutation;
* :func:`tell` ``(X, F, CV, state) -> State`` keeps the best N of parents ∪ offspring.

:func:`solver` wraps them in the common contract (:mod:`jaxgrasp.solvers.base`), and :func:`run`
is one whole run through the common runner; vmap it over scenarios.

Constrained domination (Deb 2002, §VI): a feasible individual beats an infeasible one;
two infeasible ones compare by total violation CV; two feasible ones by Pareto
dominance. Feasible fronts are peeled from an (N, N) dominance matrix in a bounded
``while_loop``. Infeasible individuals ordered by CV form a total order (one front
each); peeling them one by one would cost O(N³), so they are ranked by counting the
infeasible individuals of smaller CV instead (SPEC §6).
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from ..numerics import uniform_index
from . import base


class Params(NamedTuple):
    """Variation hyperparameters (traced; may be vmapped).

    ``mutation_prob`` is the probability that an offspring is mutated at all; each of
    its variables then mutates with probability 1/D (pymoo's convention).
    ``repair_duplicates`` (1.0: on): an offspring identical to a parent or to an earlier
    offspring gets one forced mutation of a random variable. With SBX's per-variable
    probability 0.5 and mutation's 1/D, about a fifth of the offspring of a 3-variable
    problem would otherwise be exact copies; pymoo removes them (``eliminate_duplicates``).
    """

    crossover_prob: float = 0.8
    mutation_prob: float = 0.5
    eta_crossover: float = 15.0
    eta_mutation: float = 20.0
    repair_duplicates: float = 1.0
    lower: jnp.ndarray | None = None  # (D,) the search box (:func:`run` sets it from its bounds)
    upper: jnp.ndarray | None = None


class State(NamedTuple):
    X: jnp.ndarray  # (N, D)
    F: jnp.ndarray  # (N, M) objectives, minimised
    CV: jnp.ndarray  # (N,) total constraint violation
    rank: jnp.ndarray  # (N,) int, 0 = first feasible front
    crowding: jnp.ndarray  # (N,)
    generation: jnp.ndarray  # ()


def count_true(mask: jnp.ndarray, axis: int) -> jnp.ndarray:
    """Number of True along ``axis``, as int32.

    Summed in the narrowest integer type that cannot overflow: XLA:CPU writes the 0/1
    matrix out before reducing it, and a 240 × 240 matrix of uint8 is a quarter of the
    bytes of int32 (the pairwise counts of one generation ran 2× faster).
    """
    n = mask.shape[axis]
    small = jnp.uint8 if n < 2**8 else jnp.uint16 if n < 2**16 else jnp.int32
    return jnp.sum(mask, axis=axis, dtype=small).astype(jnp.int32)


def dominance_matrix(F: jnp.ndarray, feasible: jnp.ndarray) -> jnp.ndarray:
    """``(N, N)`` bool, ``dom[i, j]``: ``i`` dominates ``j`` (both feasible, none worse, one better)."""
    le = jnp.all(F[:, None, :] <= F[None, :, :], axis=-1)
    lt = jnp.any(F[:, None, :] < F[None, :, :], axis=-1)
    return le & lt & feasible[:, None] & feasible[None, :]


def _dominated_by(dom: jnp.ndarray, remaining: jnp.ndarray) -> jnp.ndarray:
    """``(N,)``: dominated by a remaining individual."""
    return jnp.any(remaining[:, None] & dom, axis=0)


def rank_population(F: jnp.ndarray, CV: jnp.ndarray, needed: int | None = None) -> jnp.ndarray:
    """Constrained non-dominated ranks ``(N,)``: feasible fronts 0, 1, …, then infeasible by CV.

    ``needed``: stop peeling fronts once at least this many individuals are ranked (the
    survivor selection of :func:`tell` needs only the best N of 2N). The feasible
    individuals left over share the next rank, ahead of the infeasible ones; no
    individual of the first ``needed`` changes rank.
    """
    n = F.shape[0]
    needed = n if needed is None else needed
    feasible = CV <= 0.0
    dom = dominance_matrix(F, feasible)

    def cond(c):
        _, remaining, _, ranked = c
        return jnp.any(remaining) & (ranked < needed)

    def body(c):
        rank, remaining, r, ranked = c
        front = remaining & ~_dominated_by(dom, remaining)
        return jnp.where(front, r, rank), remaining & ~front, r + 1, ranked + jnp.sum(front)

    init = (jnp.zeros(n, dtype=jnp.int32), feasible, jnp.int32(0), jnp.int32(0))
    rank, remaining, num_fronts, _ = jax.lax.while_loop(cond, body, init)
    rank = jnp.where(remaining, num_fronts, rank)
    num_fronts = num_fronts + jnp.any(remaining)
    worse_cv = count_true(~feasible[None, :] & (CV[None, :] < CV[:, None]), axis=1)
    return jnp.where(feasible, rank, num_fronts + worse_cv)


def ordinal_ranks(v: jnp.ndarray) -> jnp.ndarray:
    """Position of each value in a stable ascending sort of ``v``: #{k: v_k < v_i or (v_k = v_i, k < i)}."""
    idx = jnp.arange(v.shape[0])
    vi, vk = v[:, None], v[None, :]
    return count_true((vk < vi) | ((vk == vi) & (idx[None, :] < idx[:, None])), axis=1)


def fits_packed(n: int) -> bool:
    return (n + 1) * n * n < 2**31


def order_by_rank_then(rank: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """Indices in stable lexicographic order of (rank, v): ``jnp.lexsort((v, rank))``.

    For populations up to ~1,290 the order is one sort of a packed int32 key
    (rank, ordinal of v, index), which XLA sorts several times faster than the
    three-operand sort behind ``lexsort`` (CPU: 12 µs against 80 µs for 240 values).
    """
    n = rank.shape[0]
    if not fits_packed(n):
        return jnp.lexsort((v, rank))
    key = (rank.astype(jnp.int32) * n + ordinal_ranks(v)) * n + jnp.arange(n, dtype=jnp.int32)
    return jax.lax.sort(key) % n


def crowding_distance(F: jnp.ndarray, rank: jnp.ndarray, CV: jnp.ndarray) -> jnp.ndarray:
    """Crowding distance within each feasible front (boundary points inf, infeasible 0).

    Points are ordered by (front, objective), ties by index; a front's span is its
    last minus its first value in that order, so no segment reductions are needed.
    """
    n, m = F.shape
    crowd = jnp.zeros(n, dtype=F.dtype)
    for j in range(m):
        order = order_by_rank_then(rank, F[:, j])
        r = rank[order]
        f = F[order, j]
        first = jnp.concatenate([jnp.array([True]), r[1:] != r[:-1]])
        last = jnp.concatenate([r[:-1] != r[1:], jnp.array([True])])
        # r is sorted: each front's first and last positions by binary search
        start = jnp.searchsorted(r, r, side="left", method="scan_unrolled")
        stop = jnp.searchsorted(r, r, side="right", method="scan_unrolled") - 1
        span = f[stop] - f[start]
        span = jnp.where(span > 0, span, 1.0)
        f_prev = jnp.concatenate([f[:1], f[:-1]])
        f_next = jnp.concatenate([f[1:], f[-1:]])
        d = jnp.where(~first & ~last, (f_next - f_prev) / span, jnp.inf)
        crowd = crowd.at[order].add(d, unique_indices=True)
    return jnp.where(CV <= 0.0, crowd, 0.0)


def survivors(rank: jnp.ndarray, crowd: jnp.ndarray, n: int) -> jnp.ndarray:
    """Indices of the best ``n`` by (rank, −crowding), ties by index: ``jnp.lexsort((-crowd, rank))[:n]``."""
    return order_by_rank_then(rank, -crowd)[:n]


def _state(X, F, CV, generation) -> State:
    rank = rank_population(F, CV)
    return State(X, F, CV, rank, crowding_distance(F, rank, CV), generation)


def init(key, X: jnp.ndarray, F: jnp.ndarray, CV: jnp.ndarray, params: Params | None = None) -> State:
    """State of an evaluated initial population (``key`` and ``params`` unused: the contract's signature)."""
    return _state(X, F, CV, jnp.int32(0))


def _better(state: State, a, b):
    """Binary tournament winner on (rank, crowding); ties go to ``a``."""
    ra, rb = state.rank[a], state.rank[b]
    ca, cb = state.crowding[a], state.crowding[b]
    a_wins = (ra < rb) | ((ra == rb) & (ca >= cb))
    return jnp.where(a_wins, a, b)


def _sbx_pair(u, p1, p2, lower, upper, params: Params):
    """SBX with bounds (Deb & Agrawal 1995; the bounded form used by NSGA-II's C code).

    ``u (1 + 3D,)``: the uniforms on [0, 1) this pair uses (whether to cross, which
    variables, the spread draws, the swaps)."""
    d = p1.shape[0]
    eta = params.eta_crossover
    do = u[0] < params.crossover_prob
    var = u[1 : 1 + d] < 0.5
    uu = u[1 + d : 1 + 2 * d]
    y1, y2 = jnp.minimum(p1, p2), jnp.maximum(p1, p2)
    diff = y2 - y1
    ok = diff > 1e-14
    safe = jnp.where(ok, diff, 1.0)

    def betaq(beta):
        alpha = 2.0 - beta ** (-(eta + 1.0))
        return jnp.where(uu <= 1.0 / alpha, (uu * alpha) ** (1.0 / (eta + 1.0)),
                         (1.0 / (2.0 - uu * alpha)) ** (1.0 / (eta + 1.0)))

    c1 = 0.5 * ((y1 + y2) - betaq(1.0 + 2.0 * (y1 - lower) / safe) * diff)
    c2 = 0.5 * ((y1 + y2) + betaq(1.0 + 2.0 * (upper - y2) / safe) * diff)
    c1, c2 = jnp.clip(c1, lower, upper), jnp.clip(c2, lower, upper)
    swap = u[1 + 2 * d : 1 + 3 * d] < 0.5
    c1, c2 = jnp.where(swap, c2, c1), jnp.where(swap, c1, c2)
    apply = do & var & ok
    return jnp.where(apply, c1, p1), jnp.where(apply, c2, p2)


def _polynomial_mutation(u, x, lower, upper, params: Params, force_one: bool = False):
    """Bounded polynomial mutation (Deb & Goyal 1996); ``force_one``: mutate exactly one random variable.

    ``u (1 + 2D,)``: uniforms on [0, 1) (whether to mutate, which variables, the
    perturbations); with ``force_one``, ``u (1 + D,)``: the variable's draw, the perturbations."""
    d = x.shape[0]
    eta = params.eta_mutation
    span = upper - lower
    safe = jnp.where(span > 0, span, 1.0)
    d1 = (x - lower) / safe
    d2 = (upper - x) / safe
    uu = u[-d:]
    p = 1.0 / (eta + 1.0)
    lo_val = 2.0 * uu + (1.0 - 2.0 * uu) * (1.0 - d1) ** (eta + 1.0)
    hi_val = 2.0 * (1.0 - uu) + 2.0 * (uu - 0.5) * (1.0 - d2) ** (eta + 1.0)
    dq = jnp.where(uu < 0.5, lo_val**p - 1.0, 1.0 - hi_val**p)
    y = jnp.clip(x + dq * span, lower, upper)
    if force_one:
        mutate = jnp.arange(d) == uniform_index(u[0], d)
    else:
        mutate = (u[0] < params.mutation_prob) & (u[1 : 1 + d] < 1.0 / d)
    return jnp.where(mutate & (span > 0), y, x)


def ask(key, state: State, params: Params) -> tuple[jnp.ndarray, State]:
    """Offspring ``(N, D)`` in the box ``params.lower … params.upper``: tournament selection, SBX, polynomial
    mutation; and the state, unchanged.

    Every random number of the generation comes from one ``jax.random.uniform`` draw, cut
    into the pieces each operator uses: per-pair and per-child keys cost a threefry hash
    each, and were as many hashes again as the numbers they drew."""
    lower, upper = params.lower, params.upper
    n, d = state.X.shape
    half = (n + 1) // 2
    sizes = (4 * half, half * (1 + 3 * d), n * (1 + 2 * d), n * (1 + d))
    u = jax.random.uniform(key, (sum(sizes),), dtype=state.X.dtype)
    cuts = [sum(sizes[:i]) for i in range(1, len(sizes))]
    u_sel, u_x, u_m, u_f = jnp.split(u, cuts)
    cand = uniform_index(u_sel, n).reshape(2, 2 * half)
    parents = _better(state, cand[0], cand[1]).reshape(2, half)
    c1, c2 = jax.vmap(lambda uk, a, b: _sbx_pair(uk, state.X[a], state.X[b], lower, upper, params))(
        u_x.reshape(half, 1 + 3 * d), parents[0], parents[1])
    children = jnp.concatenate([c1, c2])[:n]
    off = jax.vmap(lambda uk, x: _polynomial_mutation(uk, x, lower, upper, params))(
        u_m.reshape(n, 1 + 2 * d), children)
    same_parent = jnp.any(jnp.all(off[:, None, :] == state.X[None, :, :], axis=-1), axis=1)
    same_off = jnp.all(off[:, None, :] == off[None, :, :], axis=-1) & (jnp.arange(n)[None, :] < jnp.arange(n)[:, None])
    dup = (same_parent | jnp.any(same_off, axis=1)) & (params.repair_duplicates > 0)
    forced = jax.vmap(lambda uk, x: _polynomial_mutation(uk, x, lower, upper, params, force_one=True))(
        u_f.reshape(n, 1 + d), off)
    return jnp.where(dup[:, None], forced, off), state


def xla_selection(F: jnp.ndarray, CV: jnp.ndarray, n: int):
    """``(rank, crowding, keep)`` of a merged population: its ranks and crowding, and the indices of its best ``n``."""
    rank = rank_population(F, CV, needed=n)
    crowd = crowding_distance(F, rank, CV)
    return rank, crowd, survivors(rank, crowd, n)


# Where the selection kernel runs: "auto" (wherever the program is lowered for an NVIDIA GPU) or "xla"
# (nowhere; ``[solver] selection``). On an H200, benchmarks.fused_check found the kernel's
# selections identical to the XLA form's in all 409,600 of 4,096 scenarios × 100 generations, and whole
# runs 8.8x faster (docs/performance.md).
DEFAULT_SELECTION = "auto"


SELECTIONS = ("auto", "xla")


def selection(F: jnp.ndarray, CV: jnp.ndarray, n: int, how: str = DEFAULT_SELECTION):
    """:func:`xla_selection`, or on an NVIDIA GPU with two objectives (``how = "auto"``, the default) the
    same outputs from one kernel a scenario.

    The kernel (:mod:`jaxgrasp.solvers.selection_kernel`) keeps the merged population on chip for the whole
    selection. Its ranks, crowding and survivors are bit-identical to the XLA form's in Pallas'
    interpreter and, with the crowding divided as XLA divides (``div.full.f32``), on an H200 too
    (docs/performance.md). Which one runs is fixed when the program is lowered
    for its platform: never the kernel on a CPU. ``how = "xla"`` keeps the XLA form on a GPU.
    """
    xla = lambda F, CV: xla_selection(F, CV, n)  # noqa: E731
    if how not in SELECTIONS:
        raise ValueError(f"selection = {how!r}; allowed: 'auto' (the kernel on an NVIDIA GPU) or 'xla'")
    if F.shape[1] != 2 or how == "xla":
        return xla(F, CV)
    from . import selection_kernel

    kernel = lambda F, CV: selection_kernel.select(F, CV, n, on_gpu=True)  # noqa: E731
    return jax.lax.platform_dependent(F, CV, default=xla, cuda=kernel)


def tell(state: State, X: jnp.ndarray, F: jnp.ndarray, CV: jnp.ndarray, params: Params | None = None,
         how: str = DEFAULT_SELECTION) -> State:
    """Environmental selection: the best N of parents ∪ offspring by (rank, −crowding); ``how``:
    :func:`selection`'s."""
    n = state.X.shape[0]
    Xa = jnp.concatenate([state.X, X])
    Fa = jnp.concatenate([state.F, F])
    Ca = jnp.concatenate([state.CV, CV])
    rank, crowd, keep = selection(Fa, Ca, n, how)
    # As in Deb's NSGA-II and pymoo, survivors keep the rank and crowding computed on
    # the merged population; the tournament of the next generation uses them.
    return State(Xa[keep], Fa[keep], Ca[keep], rank[keep], crowd[keep], state.generation + 1)


History = base.History


def population(state: State):
    """The population and its evaluation ``(X, F, CV)``."""
    return state.X, state.F, state.CV


def solver(how: str = DEFAULT_SELECTION) -> base.Solver:
    """NSGA-II as a :class:`~jaxgrasp.solvers.base.Solver` (this module's ``init``, ``ask``, ``tell`` and
    ``population``); params: :class:`Params` with the search box; ``how``: the environmental selection's form
    (:func:`selection`)."""
    return base.Solver(init, ask, functools.partial(tell, how=how), population)


def run(key, evaluate_fn: Callable, lower, upper, *, population_size: int = 120, generations: int = 2000,
        params: Params = Params(), how: str = DEFAULT_SELECTION):
    """One NSGA-II run in the box ``[lower, upper]``: :func:`jaxgrasp.solvers.base.run` of :func:`solver`.
    Returns ``(State, History)``."""
    return base.run(solver(how), key, evaluate_fn, lower, upper, params._replace(lower=lower, upper=upper),
                    population_size=population_size, generations=generations)


def select(state: State, how: str = "min_psi") -> jnp.ndarray:
    """Index of one solution of the first feasible front (:func:`jaxgrasp.solvers.base.choose`)."""
    return base.choose(state.F, state.CV, (state.rank == 0) & (state.CV <= 0), how)
