"""The host-side row API of the fixed-layout interior point: rows of NumPy inputs certified in batches.

:func:`certify_rows` pads a batch of rows to one of few sizes (:func:`bucket`), builds their cone
programs (:func:`jaxgrasp.solvers.ipm.build`), solves them (:func:`solve_rows`: phase II alone, the
few left unconverged again with phase I) and returns each row's verdict, Ψ*, reason and certificate
(:data:`PROOF_FIELDS`). An infeasible row's reason is the first relaxation of the chain (range(G),
friction, bruise limits, f_min, actuator limits) that is still proven infeasible, as the Clarabel
certificate words it (:func:`jaxgrasp.solvers.certificate.certify`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..numerics import bucket
from .conic import COMPACT_SHARE, ITERATIONS, to_float64
from .ipm import Problem, Solution, build, solve_batch

LOOSE = 1e3  # N: stands for "no limit" in the relaxations that name an infeasibility's reason


@functools.partial(jax.jit, static_argnames=("actuators",))
def _build_rows(G, wrench, radius, friction, fg, fm, fmin, weights, effort_map, effort_limit, actuators: bool):
    one = lambda *a: build(*a[:8], *((a[8], a[9]) if actuators else (None, None)))  # noqa: E731
    return jax.vmap(one)(G, wrench, radius, friction, fg, fm, fmin, weights, effort_map, effort_limit)


def solve_rows(pr: Problem, n: int, polish: bool = False) -> Solution:
    """:func:`solve_batch` of a batch (NumPy out); of its first ``n`` scenarios, those it leaves
    unconverged in phase II alone are solved again with phase I, then phase II, in sub-batches of
    one size per batch size (``B /`` :data:`COMPACT_SHARE`, at least 8: one more compilation).
    ``polish``: float32 problems polished in float64 (:func:`solve_batch`), the few left solved again
    in float64."""
    sol = jax.tree.map(np.asarray, solve_batch(pr, polish=polish))
    again = np.flatnonzero(sol.status[:n] == 2)
    m = max(8, sol.status.shape[0] // COMPACT_SHARE)
    full = to_float64(pr) if polish and len(again) else pr
    for c0 in range(0, len(again), m):
        part = again[c0:c0 + m]
        sel = part[np.minimum(np.arange(m), len(part) - 1)]
        redo = jax.tree.map(np.asarray, solve_batch(jax.tree.map(lambda a: a[sel], full), phase_one=True))
        sol = jax.tree.map(lambda a, b: _put(a, part, b[:len(part)]), sol, redo)
    return sol


def _put(a, idx, b):
    a = np.array(a)
    a[idx] = b
    return a


def _row_args(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal, weights, effort_map,
              effort_limit):
    """The rows' inputs (float64), padded to :func:`bucket`'s size, and whether any actuator limit is finite."""
    S = G.shape[0]
    idx = np.minimum(np.arange(bucket(S)), S - 1)
    elim = np.asarray(effort_limit, float)
    return ([np.asarray(a, float)[idx] for a in (G, wrench, radius, friction, grasp_limit, manipulation_limit,
                                                 min_normal, weights, effort_map, elim)],
            bool(np.isfinite(elim).any()))


def problem_rows(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal, weights, effort_map,
                 effort_limit) -> Problem:
    """The cone-program data of a batch of rows (NumPy in, a :class:`Problem` of NumPy float64 arrays out,
    leading axis S), as :func:`certify_rows` solves them."""
    S = G.shape[0]
    args, actuators = _row_args(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal, weights,
                                effort_map, effort_limit)
    with jax.enable_x64(True):
        pr = _build_rows(*[jnp.asarray(a, jnp.float64) for a in args], actuators=actuators)
        return jax.tree.map(lambda a: np.asarray(a)[:S], pr)


def certify_rows(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal, weights,
                 effort_map, effort_limit, precision: str | None = None):
    """Certify a batch of fixed-layout rows (NumPy inputs, leading axis S) with the interior point.

    Returns ``(status, psi_star, reason, proof)``: lists, and the rows' certificates (NumPy, float64:
    :class:`Solution`'s ``x, y, z_l, z_q``, the dual point of an optimal row, the Farkas ray of an
    infeasible one): ``"optimal"`` with Ψ* proven by the dual bound,
    ``"infeasible"`` with a Farkas certificate and the reason (the relaxation chain of
    :func:`jaxgrasp.solvers.certificate.certify`: range(G), friction, bruise limits, f_min,
    actuator limits), or ``"error"`` when the method did not converge within :data:`ITERATIONS`.
    ``precision``: ``"float64"`` (default on CPU) or ``"float32"`` (default on accelerators:
    float32 iterations, then a float64 polish of each, :func:`polish`, so that verdicts and Ψ* are
    float64's).
    """
    precision = precision or ("float64" if jax.default_backend() == "cpu" else "float32")
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision = {precision!r}: allowed 'float32', 'float64'")
    S = G.shape[0]
    if S == 0:
        return [], [], [], {}
    args, actuators = _row_args(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal, weights,
                                effort_map, effort_limit)
    with jax.enable_x64(True):
        dt = jnp.float64 if precision == "float64" else jnp.float32
        cast = [jnp.asarray(a, dt) for a in args]
        sol = solve_rows(_build_rows(*cast, actuators=actuators), S, polish=precision == "float32")
        status = ["optimal" if s == 0 else "infeasible" if s == 1 else "error" for s in sol.status[:S]]
        psi = [float(p) if st == "optimal" else float("nan") for p, st in zip(sol.psi[:S], status)]
        bad = [i for i in range(S) if status[i] == "infeasible"]
        reasons = [""] * S
        if bad:
            reasons_bad = _reasons(args, bad, sol, dt)
            for i, r in zip(bad, reasons_bad):
                reasons[i] = r
    for i in range(S):
        if status[i] == "error":
            reasons[i] = f"the interior point did not converge in {ITERATIONS} iterations"
    proof = {k: np.asarray(getattr(sol, k)[:S], np.float64) for k in PROOF_FIELDS}
    return status, psi, reasons, proof


PROOF_FIELDS = ("x", "y", "z_l", "z_q")  # a row's certificate, as :class:`Solution` holds it


def _reasons(args, bad, sol, dt):
    """The first relaxation that is still infeasible names the reason (as the Clarabel certificate)."""
    G, w, r, mu, fg, fm, fmin, q, E, lim = args
    n_bad = len(bad)
    B = bucket(n_bad)
    sel = np.asarray(bad)[np.minimum(np.arange(B), n_bad - 1)]
    part = [jnp.asarray(a[sel], dt) for a in args]
    loose = np.full(B, LOOSE)

    def infeasible(fg_, fm_, fmin_, act):
        pr = _build_rows(*part[:4], jnp.asarray(fg_, dt), jnp.asarray(fm_, dt), jnp.asarray(fmin_, dt), part[7],
                         part[8], part[9], actuators=act)
        return solve_rows(pr, n_bad, polish=dt == jnp.float32).status[:n_bad] == 1

    no_friction_only = infeasible(loose, loose, -loose, False)
    bruise = infeasible(fg[sel], fm[sel], -loose, False)
    fmin_ = infeasible(fg[sel], fm[sel], fmin[sel], False)
    out = []
    for j, i in enumerate(bad):
        if sol.range_residual[i] > 1e-6 * (1.0 + np.linalg.norm(w[i])):  # float64's test (float32 is polished)
            out.append("stage wrench outside range(G): no contact forces at this layout produce it "
                       f"(residual {sol.range_residual[i]:.3g})")
        elif no_friction_only[j]:
            out.append(f"no forces inside the friction cones (mu = {mu[i]:g}) balance the stage wrench at this layout")
        elif bruise[j]:
            out.append(f"bruise limits too low: grasp_limit = {fg[i]:g} N / manipulation_limit = {fm[i]:g} N cannot "
                       "hold the stage wrench")
        elif fmin_[j]:
            out.append(f"min_normal = {fmin[i]:g} N cannot be met within the other limits")
        else:
            out.append("actuator effort limits too low for the required contact forces")
    return out
