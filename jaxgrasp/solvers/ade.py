"""Adaptive differential evolution: JADE (Zhang & Sanderson 2009), in evosax's shape.

``AdaptiveDE`` follows evosax 0.3's ask/tell contract, so that evosax's own
algorithms and this one run on the same problems through the same runner
(:func:`run_scalar`):

* ``init(key, population, fitness, params) -> state``
* ``ask(key, state, params) -> (population, state)``
* ``tell(key, population, fitness, state, params) -> (state, metrics)``

All three are pure; the object holds only static sizes (no jitted methods, so no
stale compiled code). JADE: current-to-pbest/1 mutation with an optional archive of
replaced parents, per-individual ``F_i ~ Cauchy(μ_F, 0.1)`` and
``CR_i ~ N(μ_CR, 0.1)``, with ``μ_CR ← (1−c) μ_CR + c·mean(S_CR)`` and
``μ_F ← (1−c) μ_F + c·Lehmer mean(S_F)`` over the successful values.

Constraints enter through the fitness: :func:`jaxgrasp.model.problem.scalar_fitness`
encodes Deb's (2000) feasibility rules exactly as one scalar, so selection here (and
in any evosax algorithm) follows them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from ..numerics import materialise, uniform_index
from . import base


class Params(NamedTuple):
    lower: jnp.ndarray  # (D,) bounds, used by JADE's midpoint repair
    upper: jnp.ndarray
    c: float = 0.1  # adaptation rate
    archive: bool = True
    mu_f_init: float = 0.5
    # JADE's paper starts μ_CR at 0.5. The grasp problems couple every variable
    # (layout and internal forces move the same contact forces), and DE on
    # non-separable problems wants high CR: starting at 0.9 halved the median best Ψ
    # on seed 2's problem (experiments/seed2_min_normal.md), so it is the default.
    mu_cr_init: float = 0.9
    clip_bounds: bool = False  # False: JADE's midpoint repair; True: clip to the bounds


class State(NamedTuple):
    population: jnp.ndarray  # (N, D)
    fitness: jnp.ndarray  # (N,)
    mu_f: jnp.ndarray  # ()
    mu_cr: jnp.ndarray  # ()
    f: jnp.ndarray  # (N,) F_i used by the last ask
    cr: jnp.ndarray  # (N,) CR_i used by the last ask
    archive: jnp.ndarray  # (N, D), valid entries first
    archive_size: jnp.ndarray  # ()
    best_solution: jnp.ndarray  # (D,)
    best_fitness: jnp.ndarray  # ()
    generation_counter: jnp.ndarray  # ()


def _clean(fitness):
    return jnp.where(jnp.isnan(fitness), jnp.inf, fitness)


@dataclass(frozen=True)
class AdaptiveDE:
    """JADE with ``population_size`` members of ``num_dims`` variables; pbest is drawn
    from the best ``p_best`` fraction (static)."""

    population_size: int
    num_dims: int
    p_best: float = 0.2  # JADE recommends 0.05-0.2; 0.2 was better on seed 2's problem

    def default_params(self, lower, upper, **kwargs) -> Params:
        return Params(jnp.asarray(lower), jnp.asarray(upper), **kwargs)

    def init(self, key, population, fitness, params: Params) -> State:
        fitness = _clean(fitness)
        n = self.population_size
        best = jnp.argmin(fitness)
        dtype = population.dtype
        return State(population, fitness, jnp.asarray(params.mu_f_init, dtype), jnp.asarray(params.mu_cr_init, dtype),
                     jnp.zeros(n, dtype), jnp.zeros(n, dtype), jnp.zeros_like(population), jnp.int32(0),
                     population[best], fitness[best], jnp.int32(0))

    def ask(self, key, state: State, params: Params):
        n, d = self.population_size, self.num_dims
        # One draw of uniforms for the whole generation (a row per use): one threefry
        # call instead of eight, and no spare bits (jax.random.randint draws two words
        # per integer, the 4-try Cauchy regeneration four candidates).
        u = jax.random.uniform(key, (7 + d, n), dtype=state.mu_f.dtype)
        # F_i ~ Cauchy(μ_F, 0.1) regenerated while ≤ 0, truncated to 1: the regeneration
        # is the Cauchy conditioned on F > 0, drawn exactly by its inverse CDF from one
        # uniform on [C(0), 1), C the Cauchy's CDF.
        c0 = 0.5 + jnp.arctan(-state.mu_f / 0.1) / jnp.pi
        f = state.mu_f + 0.1 * jnp.tan(jnp.pi * (c0 + (1.0 - c0) * u[0] - 0.5))
        f = jnp.clip(f, jnp.finfo(f.dtype).tiny, 1.0)
        # CR_i ~ N(μ_CR, 0.1), clipped to [0, 1], by the normal's inverse CDF.
        z = jnp.sqrt(2.0) * jax.scipy.special.erfinv(jnp.clip(2.0 * u[1] - 1.0, -1.0 + 1e-7, 1.0 - 1e-7))
        cr = jnp.clip(state.mu_cr + 0.1 * z, 0.0, 1.0)
        # current-to-pbest/1 with archive.
        top = max(1, int(round(self.p_best * n)))
        best = jax.lax.top_k(-state.fitness, top)[1]  # the top fraction; cheaper than a full sort
        pbest = best[uniform_index(u[2], top)]
        idx = jnp.arange(n)
        r1 = (idx + 1 + uniform_index(u[3], n - 1)) % n  # any member but i
        pool = jnp.concatenate([state.population, state.archive])
        pool_size = n + jnp.where(params.archive, state.archive_size, 0)
        r2a = uniform_index(u[4], pool_size)
        r2b = uniform_index(u[5], pool_size)
        clash = (r2a == idx) | (r2a == r1)
        r2 = jnp.where(clash, r2b, r2a)
        x = state.population
        v = x + f[:, None] * (x[pbest] - x) + f[:, None] * (x[r1] - pool[r2])
        jrand = uniform_index(u[6], d)
        take = (u[7:].T < cr[:, None]) | (jnp.arange(d)[None, :] == jrand[:, None])
        trial = jnp.where(take, v, x)
        # JADE's repair: halfway between the parent and the violated bound.
        # (Clipping instead reaches optima that lie on a bound, e.g. a latitude limit.)
        lo_fix = jnp.where(params.clip_bounds, params.lower, 0.5 * (params.lower + x))
        hi_fix = jnp.where(params.clip_bounds, params.upper, 0.5 * (params.upper + x))
        trial = jnp.where(trial < params.lower, lo_fix, trial)
        trial = jnp.where(trial > params.upper, hi_fix, trial)
        return trial, state._replace(f=f, cr=cr)

    def tell(self, key, population, fitness, state: State, params: Params):
        n = self.population_size
        fitness = _clean(fitness)
        replace = fitness <= state.fitness
        success = fitness < state.fitness
        ns = jnp.sum(success)
        w = success.astype(state.f.dtype)
        mean_cr = jnp.sum(w * state.cr) / jnp.maximum(ns, 1)
        lehmer_f = jnp.sum(w * state.f**2) / jnp.maximum(jnp.sum(w * state.f), 1e-12)
        mu_cr = jnp.where(ns > 0, (1 - params.c) * state.mu_cr + params.c * mean_cr, state.mu_cr)
        mu_f = jnp.where(ns > 0, (1 - params.c) * state.mu_f + params.c * lehmer_f, state.mu_f)
        # Archive of replaced parents, at most N: each fills the next free slot, and once the
        # archive is full overwrites a uniformly drawn one (JADE's "randomly removed"; where two
        # draw the same slot the later parent wins). Before, random priorities and a top_k over
        # the 2N candidates kept a uniform subset of old and new; dropping them made a seed-2 run
        # about 10 % faster, and the median and mean best Ψ of 2,048 runs were the same with
        # either (docs/performance.md).
        idx = jnp.arange(n)
        fill = state.archive_size + jnp.cumsum(success) - 1
        slot = jnp.where(fill < n, fill, uniform_index(jax.random.uniform(key, (n,), dtype=state.f.dtype), n))
        writer = jnp.full(n, -1, jnp.int32).at[jnp.where(success, slot, n)].max(idx, mode="drop")
        archive = jnp.where((writer >= 0)[:, None], state.population[jnp.maximum(writer, 0)], state.archive)
        archive_size = jnp.minimum(state.archive_size + ns, n).astype(jnp.int32)
        pop = jnp.where(replace[:, None], population, state.population)
        fit = jnp.where(replace, fitness, state.fitness)
        b = jnp.argmin(fit)
        better = fit[b] < state.best_fitness
        best_solution = jnp.where(better, pop[b], state.best_solution)
        best_fitness = jnp.where(better, fit[b], state.best_fitness)
        state = State(pop, fit, mu_f, mu_cr, state.f, state.cr, archive, archive_size, best_solution, best_fitness,
                      state.generation_counter + 1)
        return state, {"best_fitness": best_fitness, "mu_f": mu_f, "mu_cr": mu_cr}


class ScalarHistory(NamedTuple):
    best_fitness: jnp.ndarray  # (G,) best-so-far scalar fitness


def run_scalar(strategy, key, fitness_fn: Callable, lower, upper, params, *, generations: int):
    """Run any evosax-shaped strategy on a box-bounded scalar problem in one ``lax.scan``.

    Candidates are clipped to the bounds before evaluation (evosax's algorithms do
    not know bounds; JADE's own repair keeps its trials inside already). The
    best-so-far solution is tracked here, identically for every strategy.

    Returns ``(best_x (D,), best_fitness (), ScalarHistory)``.
    """
    k0, k_init, k_run = jax.random.split(key, 3)
    n = strategy.population_size
    d = lower.shape[0]
    X0 = lower + (upper - lower) * jax.random.uniform(k0, (n, d), dtype=lower.dtype)
    f0 = _clean(fitness_fn(X0))
    state = strategy.init(k_init, X0, f0, params)
    b = jnp.argmin(f0)

    def step(carry, k):
        state, bx, bf = carry
        k_ask, k_tell = jax.random.split(k)
        X, state = strategy.ask(k_ask, state, params)
        # Written once: fused into the fitness, the trial vectors' arithmetic (mutation,
        # crossover, erfinv) was recomputed for every element that reads them.
        (X,) = materialise(jnp.clip(X, lower, upper))
        fit = _clean(fitness_fn(X))
        state, _ = strategy.tell(k_tell, X, fit, state, params)
        i = jnp.argmin(fit)
        better = fit[i] < bf
        bx = jnp.where(better, X[i], bx)
        bf = jnp.where(better, fit[i], bf)
        return (state, bx, bf), bf

    (state, bx, bf), hist = jax.lax.scan(step, (state, X0[b], f0[b]), jax.random.split(k_run, generations))
    return bx, bf, ScalarHistory(hist)


class ContractState(NamedTuple):
    """:func:`solver`'s state: JADE's, the population's objectives and violations, and the key ``tell`` uses."""

    de: State
    F: jnp.ndarray  # (N, M)
    CV: jnp.ndarray  # (N,)
    tell_key: jnp.ndarray


def deb_fitness(F: jnp.ndarray, CV: jnp.ndarray, objective_bound) -> jnp.ndarray:
    """Deb's (2000) feasibility rules as one scalar: ``F[:, 0]`` when feasible, else
    ``objective_bound + 1 + CV`` (every feasible point beats every infeasible one, and infeasible
    points compare by violation). ``objective_bound`` bounds ``F[:, 0]`` over the feasible set."""
    return jnp.where(CV <= 0.0, F[:, 0], objective_bound + 1.0 + CV)


def solver(population_size: int, num_dims: int, objective_bound, p_best: float = 0.2) -> base.Solver:
    """JADE as a :class:`~jaxgrasp.solvers.base.Solver`; params: :meth:`AdaptiveDE.default_params`.

    Selection follows :func:`deb_fitness` on the first objective; the population's objectives and
    violations are kept beside it, so a caller reads the final population like NSGA-II's.
    """
    strat = AdaptiveDE(population_size, num_dims, p_best)

    def init(key, X, F, CV, params):
        return ContractState(strat.init(key, X, deb_fitness(F, CV, objective_bound), params), F, CV, key)

    def ask(key, state, params):
        k_ask, k_tell = jax.random.split(key)
        X, de = strat.ask(k_ask, state.de, params)
        # Written once: fused into the evaluation, the trial vectors' arithmetic (mutation,
        # crossover, erfinv) was recomputed for every element that reads them.
        (X,) = materialise(jnp.clip(X, params.lower, params.upper))
        return X, state._replace(de=de, tell_key=k_tell)

    def tell(state, X, F, CV, params):
        fit = _clean(deb_fitness(F, CV, objective_bound))
        keep = fit <= state.de.fitness
        de, _ = strat.tell(state.tell_key, X, fit, state.de, params)
        return ContractState(de, jnp.where(keep[:, None], F, state.F), jnp.where(keep, CV, state.CV), state.tell_key)

    return base.Solver(init, ask, tell, lambda state: (state.de.population, state.F, state.CV))


def evosax_de(population_size: int, num_dims: int):
    """evosax's classic ``DifferentialEvolution`` (no adaptation) and its default params."""
    from evosax.algorithms import DifferentialEvolution

    de = DifferentialEvolution(population_size=population_size, solution=jnp.zeros(num_dims))
    return de, de.default_params
