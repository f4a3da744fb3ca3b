"""Convex certificate: the global optimum Ψ* of a fixed-layout scenario (SPEC §6).

With the contacts fixed, minimising ``Ψ = Σ Q_i f_zi²`` subject to ``G f = w``, the
friction cones ``‖f_t‖ ≤ μ f_z``, the caps ``‖f_t‖ ≤ f_m``, ``f_min ≤ f_z ≤ f_g`` and
the linear actuator limits ``|A_i f_i| ≤ e_max`` is a second-order-cone program. It is
solved with cvxpy + Clarabel through one parametrised (DPP) problem per shape, so a
solve only swaps parameter values.

``gap = (Ψ − Ψ*) / max(Ψ*, PSI_FLOOR)``: Ψ* is 0 for a zero wrench with f_min = 0, so
the gap is relative with a floor of 1e-3 N² (an interior-point Ψ* is accurate to ~1e-8 N²) (then it is an absolute gap in N²).

An infeasible scenario is *certified* infeasible, and the reason is found by solving
relaxations in turn: wrench outside range(G); no force inside the friction cones
balances the wrench; the bruise limits (f_g, f_m) are too low; f_min cannot be met;
the actuator limits are too low.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from .conic import ITERATIONS

PSI_FLOOR = 1e-3
_BIG = 1e6  # stands for "no limit" in a relaxation (N, N·m)


# Why a fixed-layout stage has no proven optimum: a fixed vocabulary (a row's reason code indexes it), worded
# by :func:`reason_text` from the rows' inputs, every row at once.
REASONS = ("", "infeasible", "range", "friction", "bruise", "min_normal", "actuator", "unconverged", "farkas",
           "inaccurate", "failed")
CODE = {name: np.int8(i) for i, name in enumerate(REASONS)}


def reason_text(code, residual=0.0, friction=0.0, grasp_limit=0.0, manipulation_limit=0.0, min_normal=0.0,
                iterations: int | None = None):
    """The words of reason codes (:data:`REASONS`), row by row from the rows' inputs (arrays, or scalars):
    ``residual`` the wrench's distance from range(G) (N), the rest the stage's limits. A NumPy array of str;
    only the rows that carry a code are worded."""
    code = np.asarray(code, np.int8)
    one = code.ndim == 0
    code = np.atleast_1d(code)
    col = lambda v: np.broadcast_to(np.asarray(v, np.float64), code.shape)  # noqa: E731
    residual, friction, grasp_limit, manipulation_limit, min_normal = map(
        col, (residual, friction, grasp_limit, manipulation_limit, min_normal))
    cat = lambda *parts: functools.reduce(np.char.add, parts)  # noqa: E731
    iterations = ITERATIONS if iterations is None else iterations
    words = {  # each code's words for the rows ``m`` that carry it
        "infeasible": lambda m: "infeasible",
        "range": lambda m: cat("stage wrench outside range(G): no contact forces at this layout produce it (residual ",
                               np.char.mod("%.3g", residual[m]), ")"),
        "friction": lambda m: cat("no forces inside the friction cones (mu = ", np.char.mod("%g", friction[m]),
                                  ") balance the stage wrench at this layout"),
        "bruise": lambda m: cat("bruise limits too low: grasp_limit = ", np.char.mod("%g", grasp_limit[m]),
                                " N / manipulation_limit = ", np.char.mod("%g", manipulation_limit[m]),
                                " N cannot hold the stage wrench"),
        "min_normal": lambda m: cat("min_normal = ", np.char.mod("%g", min_normal[m]),
                                    " N cannot be met within the other limits"),
        "actuator": lambda m: "actuator effort limits too low for the required contact forces",
        "unconverged": lambda m: f"the interior point did not converge in {iterations} iterations",
        "farkas": lambda m: "infeasible (Clarabel's Farkas certificate; its relaxations name no single reason)",
        "inaccurate": lambda m: "Clarabel found it only inaccurately: not proven",
        "failed": lambda m: "Clarabel failed on this row",
    }
    out = np.full(code.shape, "", dtype=object)
    for name, word in words.items():
        m = code == CODE[name]
        if m.any():
            out[m] = word(m)
    out = out.astype(str)
    return out[0] if one else out


class Certificate(NamedTuple):
    status: str  # "optimal" | "infeasible" | "inaccurate" (Clarabel's *_INACCURATE: no proof) | "error"
    psi_star: float  # nan unless optimal (inaccurate: Clarabel's inaccurate objective)
    force_contact: np.ndarray  # (k, 3) optimal forces (nan unless optimal)
    reason: str  # why infeasible ("" when optimal)
    prover: str = "clarabel"  # what answered: "clarabel" or "clarabel (inaccurate)"
    code: int = 0  # the reason's code (:data:`REASONS`) when infeasible
    residual: float = 0.0  # the wrench's distance from range(G) (N), when diagnosed


@functools.lru_cache(maxsize=16)
def _socp(k: int, a: int, objective: str = "psi"):
    import cvxpy as cp

    f = cp.Variable((k, 3))
    G = cp.Parameter((6, 3 * k))
    w = cp.Parameter(6)
    sqrt_q = cp.Parameter(k, nonneg=True)
    mu = cp.Parameter(nonneg=True)
    fm = cp.Parameter(nonneg=True)
    fg = cp.Parameter(nonneg=True)
    fmin = cp.Parameter()
    A = cp.Parameter((k * a, 3 * k))
    emax = cp.Parameter(k * a, nonneg=True)
    fvec = cp.reshape(f, (3 * k,), order="C")
    cons = [G @ fvec == w, f[:, 2] <= fg, f[:, 2] >= fmin, cp.abs(A @ fvec) <= emax]
    for i in range(k):
        cons += [cp.norm(f[i, :2]) <= mu * f[i, 2], cp.norm(f[i, :2]) <= fm]
    if objective == "psi":
        goal = cp.sum_squares(cp.multiply(sqrt_q, f[:, 2]))
    elif objective == "max_normal":
        goal = cp.max(f[:, 2])
    else:
        raise ValueError(f"objective = {objective!r}: allowed 'psi', 'max_normal'")
    prob = cp.Problem(cp.Minimize(goal), cons)
    return prob, dict(f=f, G=G, w=w, sqrt_q=sqrt_q, mu=mu, fm=fm, fg=fg, fmin=fmin, A=A, emax=emax)


def _block_effort(effort_map: np.ndarray) -> np.ndarray:
    k, a, _ = effort_map.shape
    A = np.zeros((k * a, 3 * k))
    for i in range(k):
        A[i * a : (i + 1) * a, 3 * i : 3 * i + 3] = effort_map[i]
    return A


def certify(G, wrench, friction, grasp_limit, manipulation_limit, min_normal=0.0, weights=None,
            effort_map=None, effort_limit=None, range_tol: float = 1e-6, diagnose: bool = True,
            objective: str = "psi") -> Certificate:
    """Global optimum of one fixed-layout scenario (NumPy inputs, float64 inside).

    ``objective`` is ``"psi"`` (Ψ, the default) or ``"max_normal"`` (the largest
    normal force, as in the ``grasp.mod`` test problem).

    Args:
      G: ``(6, 3k)`` grasp matrix; wrench ``(6,)`` the net contact wrench.
      effort_map: ``(k, a, 3)`` and effort_limit ``(k, a)`` (inf entries = no limit).
    """
    import cvxpy as cp

    G = np.asarray(G, dtype=float)
    w = np.asarray(wrench, dtype=float)
    k = G.shape[1] // 3
    emap = np.zeros((k, 1, 3)) if effort_map is None else np.asarray(effort_map, dtype=float)
    elim = np.full(emap.shape[:2], np.inf) if effort_limit is None else np.asarray(effort_limit, dtype=float)
    elim = np.where(np.isfinite(elim), elim, _BIG)
    weights = np.ones(k) if weights is None else np.asarray(weights, dtype=float)
    prob, p = _socp(k, emap.shape[1], objective)
    p["G"].value, p["w"].value = G, w
    p["sqrt_q"].value = np.sqrt(weights)
    p["mu"].value = float(friction)
    p["A"].value = _block_effort(emap)

    def solve(fg, fm, fmin, emax):
        p["fg"].value, p["fm"].value, p["fmin"].value, p["emax"].value = fg, fm, fmin, np.ravel(emax)
        try:
            # warm_start=False: a solve must not depend on the previous one (resumed sweeps
            # are compared bit for bit with uninterrupted ones).
            prob.solve(solver=cp.CLARABEL, warm_start=False)
        except cp.error.SolverError:
            return "error"
        return prob.status

    status = solve(float(grasp_limit), float(manipulation_limit), float(min_normal), elim)
    if status == cp.OPTIMAL:
        return Certificate("optimal", float(prob.value), np.asarray(p["f"].value), "")
    if status in (cp.OPTIMAL_INACCURATE, cp.INFEASIBLE_INACCURATE):  # an answer, not a proof
        what = "optimal" if status == cp.OPTIMAL_INACCURATE else "infeasible"
        return Certificate("inaccurate", float(prob.value) if what == "optimal" else float("nan"),
                           np.full((k, 3), np.nan), f"Clarabel found it {what} only inaccurately: not proven",
                           "clarabel (inaccurate)")
    if status not in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        return Certificate("error", float("nan"), np.full((k, 3), np.nan), f"solver status {status}")
    code, resid = CODE["infeasible"], 0.0
    if diagnose:
        resid = np.linalg.norm(G @ np.linalg.lstsq(G, w, rcond=None)[0] - w)
        big = np.full_like(elim, _BIG)
        if resid > range_tol * (1.0 + np.linalg.norm(w)):
            code = CODE["range"]
        elif solve(_BIG, _BIG, -_BIG, big) not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            code = CODE["friction"]
        elif solve(float(grasp_limit), float(manipulation_limit), -_BIG, big) not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            code = CODE["bruise"]
        elif solve(float(grasp_limit), float(manipulation_limit), float(min_normal), big) not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            code = CODE["min_normal"]
        else:
            code = CODE["actuator"]
    reason = str(reason_text(code, resid, friction, grasp_limit, manipulation_limit, min_normal))
    return Certificate("infeasible", float("nan"), np.full((k, 3), np.nan), reason, code=int(code),
                       residual=float(resid))


def clarabel_proof(P, c, G, w, A_l, h_l, A_q, h_q):
    """One cone program as :func:`jaxgrasp.solvers.ipm.build` writes it (NumPy, float64), solved by
    Clarabel directly, with its certificate in the same Lagrangian (``½xᵀPx + cᵀx + yᵀ(Gx − w) +
    zᵀ(Ax − h)``, Clarabel's ``A x + s = b`` with ``A = (G; A_l; A_q)``): ``(status, psi_star, x, y,
    z_l, z_q)``. ``status``: ``"optimal"`` (z the dual point), ``"infeasible"`` (z the Farkas ray:
    ``Aᵀz = 0``, ``bᵀz < 0``), ``"inaccurate"`` (Clarabel's ``AlmostSolved`` or
    ``AlmostPrimalInfeasible``: no proof, zeros) or ``"error"``."""
    import clarabel
    import scipy.sparse as sp

    n, nl, nc = P.shape[0], A_l.shape[0], A_q.shape[0]
    A = sp.csc_matrix(np.concatenate([G, A_l, A_q.reshape(-1, n)]))
    b = np.concatenate([w, h_l, h_q.ravel()])
    cones = [clarabel.ZeroConeT(G.shape[0]), clarabel.NonnegativeConeT(nl)] + [clarabel.SecondOrderConeT(3)] * nc
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.diag(P)), np.asarray(c, float), A, b, cones, settings).solve()
    S = clarabel.SolverStatus
    zeros = (np.zeros(n), np.zeros(G.shape[0]), np.zeros(nl), np.zeros((nc, 3)))
    if sol.status in (S.Solved, S.PrimalInfeasible):
        z = np.asarray(sol.z, float)
        m = G.shape[0]
        proof = (np.asarray(sol.x, float) if sol.status == S.Solved else np.zeros(n), z[:m], z[m:m + nl],
                 z[m + nl:].reshape(nc, 3))
        return ("optimal", float(sol.obj_val), *proof) if sol.status == S.Solved else ("infeasible", float("nan"), *proof)
    if sol.status in (S.AlmostSolved, S.AlmostPrimalInfeasible):
        return ("inaccurate", float(sol.obj_val) if sol.status == S.AlmostSolved else float("nan"), *zeros)
    return ("error", float("nan"), *zeros)


def relative_gap(psi, psi_star):
    """``(Ψ − Ψ*) / max(Ψ*, PSI_FLOOR)``."""
    psi, psi_star = np.asarray(psi, dtype=float), np.asarray(psi_star, dtype=float)
    return (psi - psi_star) / np.maximum(psi_star, PSI_FLOOR)


def grasp_mod():
    """Vanderbei's ``grasp.mod`` (Lobo, Vandenberghe, Boyd & Lebret 1998), SPEC §6,
    solved through the same path as every certificate (grasp matrix + :func:`certify`).

    Five contacts p_j = (0.3 + cos(2πj/5), sin(2πj/5), p₁² + p₂²) on the paraboloid
    z = x² + y², unit normals v_j = (−2p₁, −2p₂, 1)/‖·‖ (the direction of the normal
    force), μ = 0.3, external force (0, 0, −1), so the contacts exert (0, 0, 1) and no
    torque; minimise the largest normal force. Returns ``(optimum, certificate)``;
    the published optimum is 0.49109288.
    """
    import jax.numpy as jnp

    from ..model.grasp import grasp_matrix

    j = np.arange(1, 6)
    px = 0.3 + np.cos(2 * np.pi * j / 5)
    py = np.sin(2 * np.pi * j / 5)
    P = np.stack([px, py, px**2 + py**2], 1)
    V = np.stack([-2 * px, -2 * py, np.ones(5)], 1)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    # Contact frames with z = v_j (the normal force direction), x ⊥ z, y = z × x.
    X = np.cross([0.0, 0.0, 1.0], V)
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    Y = np.cross(V, X)
    R = np.stack([X, Y, V], axis=-1)
    G = np.asarray(grasp_matrix(jnp.asarray(P), jnp.asarray(R)))
    cert = certify(G, [0, 0, 1, 0, 0, 0], friction=0.3, grasp_limit=_BIG, manipulation_limit=_BIG,
                   min_normal=0.0, objective="max_normal")
    return cert.psi_star, cert
