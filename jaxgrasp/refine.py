"""Gradient polish of evolutionary answers with optax (log-barrier, feasible steps).

The model is differentiable, so the selected solution of each scenario is polished
over the internal forces λ at its layout (equilibrium stays exact) by minimising

    B(λ; t) = Ψ(λ)/s² − t Σ_j log(−g_j(λ)/s),

with Adam steps and t falling geometrically from ``t_start`` to ``t_end`` (s is the
scenario's force scale). A step is taken only if it stays strictly feasible and does
not increase B; otherwise it is retried at half the step size (the scale recovers by
×1.2 after each accepted step). The polish therefore never leaves the feasible set
and never returns a worse Ψ than it was given; it needs a strictly feasible start,
so an infeasible evolutionary answer is returned unchanged.

Measured (``tests/test_solvers.py``, ``experiments/``): on the seed-1 picking stage
it takes NSGA-II's answer after 300 generations from 0.36 % above Ψ* to 0.005 %.
An augmented-Lagrangian form was tried first and abandoned: with Adam it wandered
out of the feasible set and ended above the evolutionary Ψ.

Contact coordinates are not polished (the null-space basis comes from an SVD with
full matrices, whose derivative JAX does not provide).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from .grasp import Equilibrium
from .problem import Evaluation, Scenario, Spec, evaluate, force_scale


def refine(x0: jnp.ndarray, sc: Scenario, eq: Equilibrium, spec: Spec, *, steps: int = 1500,
           learning_rate: float = 1e-2, t_start: float = 1e-2, t_end: float = 1e-9):
    """Polish one nullspace decision vector ``x0 (D,)`` of a fixed-layout scenario.

    Returns ``(x, Evaluation, improved)``: the better of ``x0`` and the polished
    point, and whether the polished one was taken.
    """
    if spec.search_layout or spec.formulation != "nullspace":
        raise ValueError("refine: needs a fixed layout and the nullspace formulation")
    s = force_scale(sc) / jnp.sqrt(spec.num_contacts)

    def parts(z):
        ev = evaluate(z * s, sc, eq, spec)
        return ev.objectives[0] / s**2, ev.constraints / s

    def barrier(z, t):
        psi, g = parts(z)
        return psi - t * jnp.sum(jnp.log(jnp.maximum(-g, 1e-30)))

    # A short second-moment memory (b2 = 0.9): the barrier gradient is huge while a start
    # sits next to a constraint and must not freeze the step size for thousands of steps.
    opt = optax.adam(learning_rate, b2=0.9)

    def step(carry, i):
        z, st, eta = carry
        t = t_start * (t_end / t_start) ** (i / steps)
        b, grad = jax.value_and_grad(barrier)(z, t)
        u, st_new = opt.update(grad, st, z)
        z_new = z + eta * u
        _, g_new = parts(z_new)
        ok = jnp.all(g_new < 0) & (barrier(z_new, t) <= b)
        keep = lambda a, c: jnp.where(ok, a, c)  # noqa: E731
        return (keep(z_new, z), jax.tree.map(keep, st_new, st), jnp.where(ok, jnp.minimum(1.2 * eta, 1.0), 0.5 * eta)), None

    z0 = x0 / s
    _, g0 = parts(z0)
    strictly_feasible = jnp.all(g0 < 0)
    (z, _, _), _ = jax.lax.scan(step, (z0, opt.init(z0), jnp.asarray(1.0, z0.dtype)),
                                jnp.arange(steps, dtype=z0.dtype))
    ev0 = evaluate(x0, sc, eq, spec)
    ev1 = evaluate(z * s, sc, eq, spec)
    take = strictly_feasible & (ev1.cv <= 0.0) & (ev1.objectives[0] < ev0.objectives[0])
    pick = lambda a, b: jnp.where(take, b, a)  # noqa: E731
    return pick(x0, z * s), Evaluation(*jax.tree.map(pick, tuple(ev0), tuple(ev1))), take
