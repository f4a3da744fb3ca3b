"""Gradient polish of evolutionary answers: a log-barrier interior-point method.

The model is differentiable, so the selected solution of each scenario is polished
over the internal forces λ at its layout (equilibrium stays exact) by minimising

    B(λ; t) = Ψ(λ)/s² − t Σ_j log(−g_j(λ)/s)

for a falling sequence t = 10⁻², 10⁻³, … (``stages`` values), each with ``iters``
damped Newton steps (gradient and Hessian by autodiff, d × d with d = 3k − 6) and a
backtracking line search that keeps every iterate strictly feasible and satisfies
Armijo's condition (Boyd & Vandenberghe 2004, §11.3): steps 1, 1/2, … 1/128 tried at once, the
longest that passes taken, none where none does. Steps down to 2⁻²³ (24 tried) cost the polish 1.6×
its time on a CPU and lower Ψ little: on the 16,464 rows of ``peach_sweep_1000.toml`` at 112 radii ×
49 frictions (NSGA-II 8 × 5, 2026-12-24), by 1.4·10⁻⁴ N² on average, by more than 10⁻³ N² on 36 of
5,813 feasible rows and at most by 0.17 N² (0.3 %); the main job's Ψ is the same. s is the scenario's force
scale. Ψ and every constraint are convex in λ at a fixed layout, so this follows the
central path to the global optimum; the evolutionary answer supplies the strictly
feasible start a barrier needs (an infeasible answer is returned unchanged). A
polished point replaces the evolutionary one only if it is feasible and has a lower
Ψ: the polish never makes an answer worse.

Newton rather than a first-order optax optimiser: the barrier's Hessian is a small
d × d matrix, and first-order steps (Adam, L-BFGS with a zoom line search) stall short
of Ψ* or leave the feasible set on these problems, where Newton converges.

Contact coordinates are not polished (the null-space basis comes from an SVD with
full matrices, whose derivative JAX does not provide).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..model.grasp import Equilibrium
from ..model.problem import Evaluation, Scenario, Spec, evaluate, force_scale
from ..numerics import solve_small


def refine(x0: jnp.ndarray, sc: Scenario, eq: Equilibrium, spec: Spec, *, stages: int = 6, iters: int = 12,
           t_start: float = 1e-2, halvings: int = 8):
    """Polish one nullspace decision vector ``x0 (D,)`` of a fixed-layout scenario.

    Returns ``(x, Evaluation, improved)``: the better of ``x0`` and the polished
    point, and whether the polished one was taken.
    """
    if spec.search_layout or spec.formulation != "nullspace":
        raise ValueError("refine: needs a fixed layout and the nullspace formulation")
    s = force_scale(sc) / jnp.sqrt(spec.num_contacts)

    def barrier(z, t):
        ev = evaluate(z * s, sc, eq, spec)
        g = ev.constraints / s
        inside = jnp.all(g < 0)
        value = ev.objectives[0] / s**2 - t * jnp.sum(jnp.log(jnp.where(g < 0, -g, 1.0)))
        return jnp.where(inside, value, jnp.inf)

    steps_alpha = 0.5 ** jnp.arange(halvings, dtype=x0.dtype)

    def newton(z, t):
        b = barrier(z, t)
        grad = jax.grad(barrier)(z, t)
        hess = jax.hessian(barrier)(z, t)
        d = z.shape[0]
        dz = -solve_small(hess + 1e-9 * jnp.trace(jnp.abs(hess)) / d * jnp.eye(d, dtype=z.dtype), grad)
        dz = jnp.where(jnp.all(jnp.isfinite(dz)) & (grad @ dz < 0), dz, -grad)  # fall back to steepest descent
        trial = jax.vmap(lambda a: barrier(z + a * dz, t))(steps_alpha)
        ok = jnp.isfinite(trial) & (trial <= b + 0.25 * steps_alpha * (grad @ dz))
        a = jnp.where(jnp.any(ok), steps_alpha[jnp.argmax(ok)], 0.0)
        return z + a * dz

    def stage(carry, t):
        # Keep the best point that is feasible as evaluated in newtons: near the end of
        # the path the iterates sit within float32 rounding of active constraints.
        z, best = carry
        z, _ = jax.lax.scan(lambda z, _: (newton(z, t), None), z, None, length=iters)
        ev_z, ev_b = evaluate(z * s, sc, eq, spec), evaluate(best * s, sc, eq, spec)
        better = (ev_z.cv <= 0.0) & ((ev_b.cv > 0.0) | (ev_z.objectives[0] < ev_b.objectives[0]))
        return (z, jnp.where(better, z, best)), None

    z0 = x0 / s
    strictly_feasible = jnp.isfinite(barrier(z0, 1.0))
    # t down to 1e-7: the barrier's gap bound m·t is then below float32's resolution of Ψ/s².
    ts = t_start * (0.1 ** jnp.arange(stages, dtype=z0.dtype))
    (_, z), _ = jax.lax.scan(stage, (z0, z0), ts)
    ev0 = evaluate(x0, sc, eq, spec)
    ev1 = evaluate(z * s, sc, eq, spec)
    take = strictly_feasible & (ev1.cv <= 0.0) & (ev1.objectives[0] < ev0.objectives[0])
    pick = lambda a, b: jnp.where(take, b, a)  # noqa: E731
    return pick(x0, z * s), Evaluation(*jax.tree.map(pick, tuple(ev0), tuple(ev1))), take
