"""Robust plans: commanded normal forces that hold under the uncertainty of a real pick (SPEC §11).

The RH56 closes each finger until its force threshold is reached, so what the hand is told is
one normal force per finger, ``f_z (k,)``; the tangential forces are reactions. A plan *holds*
for a realisation of the uncertainty (true friction, a disturbance wrench, displaced contacts)
when tangential forces exist that balance it inside the cones and the bruise caps:

    G_j [t_j; f_z] = w_j,   ‖t_ji‖ ≤ μ_low f_zi,   ‖t_ji‖ ≤ f_m,   f_min ≤ f_zi ≤ f_g (1 − h).

For a fixed layout the robust plan is the convex program

    minimise Σ Q_i f_zi²  over f_z and t_1 … t_R  subject to the above for j = 1 … R,

one shared ``f_z`` and one set of tangential forces per realisation. The realisations are:

* friction: only its low end ``μ_low = μ (1 − δ)`` (a cone that holds at μ_low holds above);
* the wrench box ``w + [−m, m]`` (per component): the wrenches a fixed ``f_z`` balances form
  a convex set, so the box is covered by its vertices, all of them at the nominal layout;
* contact placement: the fruit's centre off the point the fingers aim at by ``c ~ N(0, σ² I)``,
  each finger moving along its planned axis until it touches; displacement is not convex, so
  it is sampled (the scenario approach, Campi & Garatti 2008), each sample with a random
  vertex of the wrench box.

With N sampled scenarios and d = k decision variables (the shared normal forces; the
tangential forces are per-scenario recourse), the probability over the samples that the plan's
violation probability exceeds ε is at most ``Σ_{i<d} C(N, i) ε^i (1 − ε)^{N − i}``
(:func:`jaxgrasp.model.uncertainty.scenario_bound`); the realisations and that bound are
:mod:`jaxgrasp.model.uncertainty`'s.

The program is solved with Clarabel's interior point directly (no modelling layer), in float64;
each plan carries Clarabel's primal and dual objectives and its own primal residuals, so its
optimality is certified by the duality gap, not by comparison with another program.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..model.uncertainty import Realisations


class RobustPlan(NamedTuple):
    """A robust plan of one scenario and its certificate.

    Attributes:
      status: ``"optimal"`` or ``"infeasible"`` (or ``"error"`` with the solver's status in ``reason``).
      fz: ``(k,)`` commanded normal forces (N; nan unless optimal).
      tangential: ``(R, k, 2)`` a tangential-force witness per realisation (contact frames).
      psi: Ψ of the plan (N²); dual: Clarabel's dual objective, a lower bound on it.
      residual: largest equilibrium residual over the realisations (N, N·m).
      cone_violation: largest ``‖t‖ − μ_low f_z`` or ``‖t‖ − f_m`` (N; ≤ ~1e-8 when optimal).
      reason: why it is infeasible ("" when optimal).
    """

    status: str
    fz: np.ndarray
    tangential: np.ndarray
    psi: float
    dual: float
    residual: float
    cone_violation: float
    reason: str

    def row(self, s) -> RobustPlan:
        """Row ``s`` of plans held as arrays (:func:`stack_plans`, :func:`plan_at` of a batch)."""
        return RobustPlan(str(self.status[s]), self.fz[s], self.tangential[s], float(self.psi[s]), float(self.dual[s]),
                          float(self.residual[s]), float(self.cone_violation[s]), str(self.reason[s]))


def stack_plans(plans: list[RobustPlan]) -> RobustPlan:
    """Plans of rows with the same realisation count as one :class:`RobustPlan` of arrays (a leading row axis)."""
    status, fz, tangential, psi, dual, residual, cone_violation, reason = zip(*plans)
    return RobustPlan(np.asarray(status), np.stack(fz), np.stack(tangential), np.asarray(psi, float),
                      np.asarray(dual, float), np.asarray(residual, float), np.asarray(cone_violation, float),
                      np.asarray(reason))


def _program(real: Realisations, grasp_limit, manipulation_limit, min_normal, weights, headroom,
             effort_map=None, effort_limit=None):
    """Clarabel's ``(P, q, A, b, cones)`` of the robust program (variables ``[f_z; t_1; …; t_R]``)."""
    import clarabel
    from scipy import sparse

    G = real.grasp
    R, _, k3 = G.shape
    k = k3 // 3
    n = k + 2 * k * R
    mu, fm = real.friction, float(manipulation_limit)
    ub = float(grasp_limit) * (1.0 - float(headroom))
    cols_t = (k + 2 * k * np.arange(R)[:, None, None] + 2 * np.arange(k)[None, :, None] + np.arange(2)).reshape(R, -1)
    # Equilibrium, 6 rows per realisation: the normal columns of G on f_z, the tangential on t_j.
    tan = G.reshape(R, 6, k, 3)[..., :2].reshape(R, 6, 2 * k)
    nor = G.reshape(R, 6, k, 3)[..., 2]
    rows = np.arange(6 * R).reshape(R, 6)
    eq_r = np.concatenate([np.repeat(rows, k, 1).ravel(), np.repeat(rows, 2 * k, 1).ravel()])
    eq_c = np.concatenate([np.tile(np.arange(k), (R, 6)).ravel(), np.repeat(cols_t[:, None, :], 6, 1).ravel()])
    eq_v = np.concatenate([nor.ravel(), tan.ravel()])
    blocks = [sparse.csc_matrix((eq_v, (eq_r, eq_c)), shape=(6 * R, n))]
    b = [real.wrench.ravel()]
    cones = [clarabel.ZeroConeT(6 * R)]
    # Bounds f_min ≤ f_z ≤ f_g (1 − h).
    eye = sparse.eye(k, n, format="csc")
    blocks += [eye, -eye]
    b += [np.full(k, ub), -np.full(k, float(min_normal))]
    lin = 2 * k
    if effort_map is not None:
        emap = np.asarray(effort_map, float)
        elim = np.asarray(effort_limit, float)
        live = np.isfinite(elim)
        if live.any():
            # |A_i (t_ji, f_zi)| ≤ e_max for every realisation j, contact i and actuator a.
            ii, aa = np.nonzero(live)
            m = len(ii)
            r_ = np.arange(R * m)
            jj = np.repeat(np.arange(R), m)
            ci, ca = np.tile(ii, R), np.tile(aa, R)
            vals = emap[ci, ca]  # (R m, 3)
            rr = np.repeat(r_, 3)
            cc = np.stack([cols_t[jj, 2 * ci], cols_t[jj, 2 * ci + 1], ci], 1).ravel()
            E = sparse.csc_matrix((vals.ravel(), (rr, cc)), shape=(R * m, n))
            blocks += [E, -E]
            b += [np.tile(elim[ii, aa], R)] * 2
            lin += 2 * R * m
    cones.append(clarabel.NonnegativeConeT(lin))
    # Cones, per realisation and contact: (μ f_z, t) ∈ Q³ and (f_m, t) ∈ Q³.
    q_rows = np.arange(6 * k * R).reshape(R, k, 2, 3)
    jj, ii = np.meshgrid(np.arange(R), np.arange(k), indexing="ij")
    r_, c_, v_ = [], [], []
    for which in (0, 1):
        rows3 = q_rows[:, :, which]
        if which == 0:
            r_.append(rows3[..., 0].ravel())
            c_.append(np.broadcast_to(ii, (R, k)).ravel())
            v_.append(np.full(R * k, -mu))
        for a in (0, 1):
            r_.append(rows3[..., 1 + a].ravel())
            c_.append(cols_t[jj, 2 * ii + a].ravel())
            v_.append(-np.ones(R * k))
    blocks.append(sparse.csc_matrix((np.concatenate(v_), (np.concatenate(r_), np.concatenate(c_))), shape=(6 * k * R, n)))
    bq = np.zeros((R, k, 2, 3))
    bq[:, :, 1, 0] = fm
    b.append(bq.ravel())
    cones += [clarabel.SecondOrderConeT(3)] * (2 * k * R)
    w = np.ones(k) if weights is None else np.asarray(weights, float)
    P = sparse.csc_matrix((2.0 * w, (np.arange(k), np.arange(k))), shape=(n, n))
    return P, np.zeros(n), sparse.vstack(blocks, format="csc"), np.concatenate(b), cones, cols_t


def _solve(real, grasp_limit, manipulation_limit, min_normal, weights, headroom, effort_map=None, effort_limit=None):
    import clarabel

    P, q, A, b, cones, cols_t = _program(real, grasp_limit, manipulation_limit, min_normal, weights, headroom,
                                         effort_map, effort_limit)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    sol = clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()
    return str(sol.status), sol, cols_t


_SOLVED = ("Solved", "AlmostSolved")  # a relaxation that words a reason, not a proof


def solve_robust(real: Realisations, grasp_limit, manipulation_limit, min_normal=0.0, weights=None, headroom=0.0,
                 effort_map=None, effort_limit=None, diagnose: bool = True, friction=None) -> RobustPlan:
    """The min-Ψ robust plan of one scenario's realisations, with its certificate.

    ``friction`` (the nominal μ) only words the reason of an infeasible plan.
    """
    R, _, k3 = real.grasp.shape
    k = k3 // 3
    status, sol, cols_t = _solve(real, grasp_limit, manipulation_limit, min_normal, weights, headroom,
                                 effort_map, effort_limit)
    if status != "Solved":  # an inaccurate answer proves neither a plan's optimality nor its absence
        if status in ("AlmostSolved", "AlmostPrimalInfeasible"):
            return no_plan(real, "inaccurate", f"Clarabel answered only inaccurately ({status}): not proven")
        if status != "PrimalInfeasible":
            return no_plan(real, "error", f"Clarabel status {status}")
        return no_plan(real, "infeasible", infeasibility_reason(
            real, grasp_limit, manipulation_limit, min_normal, weights, headroom, effort_map, effort_limit, friction)
            if diagnose else "infeasible")
    x = np.asarray(sol.x)
    return plan_at(real, x[:k], x[cols_t].reshape(R, k, 2), weights, manipulation_limit, float(sol.obj_val_dual))


def no_plan(real: Realisations, status: str, reason: str) -> RobustPlan:
    """The :class:`RobustPlan` of a program without one (``"infeasible"``, ``"inaccurate"`` or ``"error"``):
    NaN forces."""
    R, _, k3 = real.grasp.shape
    k = k3 // 3
    return RobustPlan(status, np.full(k, np.nan), np.full((R, k, 2), np.nan), math.nan, math.nan, math.nan, math.nan,
                      reason)


def plan_at(real: Realisations, fz, t, weights, manipulation_limit, dual) -> RobustPlan:
    """The optimal :class:`RobustPlan` of a primal point ``(f_z (k,), t (R, k, 2))`` and its solver's dual
    bound, its residuals measured on the realisations as given; of many rows at once with a leading row axis
    on every argument (:func:`jaxgrasp.model.uncertainty.realisations_batch`), a plan of arrays."""
    fz, t = np.asarray(fz, float), np.asarray(t, float)
    R, k3 = real.grasp.shape[-3], real.grasp.shape[-1]
    k = k3 // 3
    f = np.concatenate([t, np.broadcast_to(fz[..., None, :, None], t.shape[:-1] + (1,))], -1).reshape(t.shape[:-3] + (R, k3))
    residual = np.max(np.abs(np.einsum("...rij,...rj->...ri", real.grasp, f) - real.wrench), axis=(-2, -1))
    tn = np.linalg.norm(t, axis=-1)
    mu = np.asarray(real.friction, float)[..., None, None]
    fm = np.asarray(manipulation_limit, float)[..., None, None]
    viol = np.maximum(np.max(tn - mu * fz[..., None, :], axis=(-2, -1)), np.max(tn - fm, axis=(-2, -1)))
    w = np.ones(k) if weights is None else np.asarray(weights, float)
    psi = np.sum(w * fz**2, axis=-1)
    if fz.ndim == 1:
        return RobustPlan("optimal", fz, t, float(psi), float(dual), float(residual), float(viol), "")
    n = fz.shape[0]
    return RobustPlan(np.full(n, "optimal"), fz, t, psi, np.asarray(dual, float), residual, viol, np.full(n, ""))


def _subset(real: Realisations, keep) -> Realisations:
    return Realisations(real.grasp[keep], real.wrench[keep], real.friction, real.lat[keep], real.lon[keep],
                        real.sampled[keep])


def infeasibility_reason(real, fg, fm, fmin, weights, headroom, emap, elim, friction) -> str:
    """Which part of the uncertainty makes the plan infeasible: relax it part by part."""
    def ok(r, h=headroom):
        return _solve(r, fg, fm, fmin, weights, h, emap, elim)[0] in _SOLVED

    nominal = _subset(real, np.flatnonzero(~real.sampled)[:1])
    mu_nom = real.friction if friction is None else float(friction)
    if not ok(nominal._replace(friction=mu_nom), 0.0):
        return "infeasible at the nominal friction and wrench (see the certificate's reason)"
    if not ok(nominal._replace(friction=mu_nom)):
        return f"force_headroom: f_z ≤ {fg * (1 - headroom):.4g} N leaves too little force to hold the stage"
    if not ok(nominal):
        return f"friction_rel_error: no normal forces within the limits hold the stage at μ = {real.friction:.4g}"
    if not ok(_subset(real, np.flatnonzero(~real.sampled))):
        return "wrench_margin: no normal forces within the limits hold every wrench of the disturbance box"
    return ("placement_error: no normal forces within the limits hold every sampled contact displacement "
            f"({int(real.sampled.sum())} samples)")
