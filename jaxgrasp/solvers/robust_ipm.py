"""The robust program (SPEC §11, :mod:`jaxgrasp.solvers.robust`) solved in batch by :mod:`.ipm`'s method.

Variables ``x = (f_z (k,), t_1 … t_R (R, k, 2))``: one shared normal force per contact and one set
of tangential forces per realisation. Constraints:

* ``G_t,j t_j + G_n,j f_z = w_j`` per realisation (6 rows each; torque rows divided by the fruit's
  size, as :func:`jaxgrasp.solvers.ipm.build` does);
* ``f_min ≤ f_z ≤ f_g (1 − h)``, and ``|E_i (t_ji, f_zi)| ≤ e_max`` per realisation where the
  actuators are limited;
* ``(μ_low f_zi, t_ji) ∈ Q³`` and ``(f_m, t_ji) ∈ Q³`` per realisation and contact.

The interior point is :mod:`.ipm`'s (the same predictor-corrector, stopping rules, dual bound and
Farkas test); only the products and the Newton system are this structure's
(:class:`RobustOps`). Every cone and bound row touches one realisation's contact, so the reduced
KKT matrix is a block arrow: per realisation a saddle block ``[[H_tt,j, G_t,jᵀ], [G_t,j, 0]]`` (its
tangential forces, 2 × 2 blocks per contact, and its 6 equilibrium multipliers, size 2k + 6),
coupled only through the shared ``f_z``. Eliminating every saddle block (side by side, by pivoted
LU) leaves a k × k Schur complement: the cost is linear in the realisations, where the program's
dense KKT matrix has (k + 2kR + 6R)² entries.

Phase II runs alone (each scenario stops at its proven optimum or at its first Farkas certificate);
scenarios it leaves unconverged go to Clarabel (:func:`jaxgrasp.solvers.robust.solve_robust`). An
infeasible plan's reason (which part of the uncertainty is to blame) comes from relaxations of the
program, every infeasible row's in one batch each (:func:`_reasons`), Clarabel only for a relaxation
the interior point leaves unconverged.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import programs
from ..model.uncertainty import Realisations
from ..numerics import HIGHEST, bucket, lu_rolled, lu_small, lu_solve_rolled, lu_solve_small
from . import conic, ipm
from .robust import RobustPlan, infeasibility_reason, no_plan, plan_at, solve_robust

ITERATIONS = 60
REGULARISATION = 1e-13  # the equilibrium block's −δ I, as in :mod:`.ipm`'s dense KKT factorisation


def _es(spec, *ops):
    return jnp.einsum(spec, *ops, precision=HIGHEST)


class RobustProblem(NamedTuple):
    """One scenario's robust program as cone-program data (add a leading axis for a batch)."""

    P: jnp.ndarray  # (n,) diagonal of P: 2 Q_i on f_z, 0 on t
    c: jnp.ndarray  # (n,) zero
    Gt: jnp.ndarray  # (R, 6, k, 2) equilibrium on the tangential forces (torque rows scaled)
    Gn: jnp.ndarray  # (R, 6, k) ... on the normal forces
    w: jnp.ndarray  # (6R,) the realisations' wrenches (torques scaled)
    E: jnp.ndarray  # (k, a, 3) actuator rows on (t_ji, f_zi); a = 0 without limits
    mu: jnp.ndarray  # () μ_low
    h_l: jnp.ndarray  # (2k + 2Rka,) f_g (1 − h), −f_min, then e_max twice
    h_q: jnp.ndarray  # (2Rk, 3) per realisation and contact: friction (0, 0, 0), cap (f_m, 0, 0)
    lo: jnp.ndarray  # (n,) the box holding every feasible point
    hi: jnp.ndarray  # (n,)

    def operators(self, rolled: bool = False) -> "RobustOps":
        return RobustOps(self, rolled)


class RobustOps:
    """The products with ``A`` and ``G`` of a :class:`RobustProblem`, and its block-arrow KKT solve;
    ``rolled``: its LU factorisations as loops (:func:`jaxgrasp.numerics.lu_rolled`)."""

    def __init__(self, pr: RobustProblem, rolled: bool = False):
        self.pr = pr
        if rolled:
            self._lu, self._solve = lu_rolled, lu_solve_rolled
            self._lus, self._solves = jax.vmap(lu_rolled), jax.vmap(lu_solve_rolled)  # one M_j a realisation
        else:
            self._lu = self._lus = lu_small
            self._solve = self._solves = lu_solve_small
        self.R, _, self.k = pr.Gn.shape
        self.a = pr.E.shape[1]

    def _split(self, x):
        k = self.k
        return x[:k], x[k:].reshape(self.R, k, 2)

    def _act(self, fz, t):  # e[j, i, a] = E_ia · (t_ji, f_zi)
        E = self.pr.E
        return _es("iac,jic->jia", E[..., :2], t) + (E[..., 2] * fz[:, None])[None]

    def A(self, x):
        fz, t = self._split(x)
        rows = [fz, -fz]
        if self.a:
            e = self._act(fz, t).reshape(-1)
            rows += [e, -e]
        fric = jnp.concatenate([jnp.broadcast_to(-self.pr.mu * fz[None, :, None], (self.R, self.k, 1)), -t], -1)
        cap = jnp.concatenate([jnp.zeros((self.R, self.k, 1), x.dtype), -t], -1)
        return jnp.concatenate(rows), jnp.stack([fric, cap], 2).reshape(-1, 3)

    def AT(self, z_l, z_q):
        k, R, a = self.k, self.R, self.a
        g_fz = z_l[:k] - z_l[k:2 * k]
        zq = z_q.reshape(R, k, 2, 3)
        g_fz = g_fz - self.pr.mu * jnp.sum(zq[:, :, 0, 0], 0)
        g_t = -(zq[:, :, 0, 1:] + zq[:, :, 1, 1:])
        if a:
            m = R * k * a
            d = (z_l[2 * k:2 * k + m] - z_l[2 * k + m:]).reshape(R, k, a)
            E = self.pr.E
            g_fz = g_fz + _es("jia,ia->i", d, E[..., 2])
            g_t = g_t + _es("jia,iac->jic", d, E[..., :2])
        return jnp.concatenate([g_fz, g_t.reshape(-1)])

    def G(self, x):
        fz, t = self._split(x)
        return (_es("rskc,rkc->rs", self.pr.Gt, t) + _es("rsk,k->rs", self.pr.Gn, fz)).reshape(-1)

    def GT(self, y):
        Y = y.reshape(self.R, 6)
        return jnp.concatenate([_es("rsk,rs->k", self.pr.Gn, Y), _es("rskc,rs->rkc", self.pr.Gt, Y).reshape(-1)])

    # The Schur complement on f_z sums a term per realisation: one refinement pass in the corrector
    # (none left 1 of 256 five-contact programs unconverged in benchmarks/robust_ipm.py).
    refinement = {"float64": (0, 1), "float32": ipm.REFINEMENT["float32"]}

    def factor(self, wl, Wq_inv):
        """Each realisation's saddle block ``M_j`` by pivoted LU (side by side), ``M_j⁻¹ C_j`` and the
        k × k Schur complement on ``f_z``.

        ``H = P + ÃᵀÃ`` is a 3 × 3 block ``B_ji`` per realisation and contact on ``(t_ji, f_zi)``
        (its friction cone, cap and actuator rows), plus the bounds on ``f_z``. A realisation whose
        cones are all slack has ``H_tt,j → 0``: its tangential forces are then fixed by equilibrium
        alone, which the pivoted saddle block resolves (eliminating ``H_tt,j`` first would not).
        """
        pr, k, R, a = self.pr, self.k, self.R, self.a
        dt = wl.dtype
        Wi = Wq_inv.reshape(R, k, 2, 3, 3)
        # Ã of the friction cone on (t0, t1, f_z): W⁻¹ [[0, 0, −μ], [−1, 0, 0], [0, −1, 0]]; of the cap on (t0, t1).
        Af = jnp.stack([-Wi[:, :, 0, :, 1], -Wi[:, :, 0, :, 2], -pr.mu * Wi[:, :, 0, :, 0]], -1)  # (R, k, 3, 3)
        Ac = -Wi[:, :, 1, :, 1:]  # (R, k, 3, 2)
        B = _es("jimc,jimd->jicd", Af, Af)
        B = B.at[..., :2, :2].add(_es("jimc,jimd->jicd", Ac, Ac))
        if a:
            m = R * k * a
            coef = (1.0 / wl[2 * k:2 * k + m] ** 2 + 1.0 / wl[2 * k + m:] ** 2).reshape(R, k, a)
            B = B + _es("jia,iac,iad->jicd", coef, pr.E, pr.E)
        Htt = B[..., :2, :2] + (pr.P[k:].reshape(R, k, 2) + 1e-13)[..., None] * jnp.eye(2, dtype=dt)
        Hzz = pr.P[:k] + 1.0 / wl[:k] ** 2 + 1.0 / wl[k:2 * k] ** 2 + jnp.sum(B[..., 2, 2], 0) + 1e-13
        eye_k = jnp.eye(k, dtype=dt)
        Mtt = (Htt[:, :, :, None, :] * eye_k[None, :, None, :, None]).reshape(R, 2 * k, 2 * k)  # block diagonal
        Gt = pr.Gt.reshape(R, 6, 2 * k)
        M = jnp.concatenate([jnp.concatenate([Mtt, jnp.swapaxes(Gt, 1, 2)], 2),
                             jnp.concatenate([Gt, jnp.broadcast_to(-REGULARISATION * jnp.eye(6, dtype=dt),
                                                                   (R, 6, 6))], 2)], 1)
        C = jnp.concatenate([(B[..., :2, 2][:, :, :, None] * eye_k[None, :, None, :]).reshape(R, 2 * k, k), pr.Gn], 1)
        mlu = self._lus(M)
        MiC = self._solves(*mlu, C)
        S = jnp.diag(Hzz) - _es("jmk,jml->kl", C, MiC)
        return mlu, C, MiC, self._lu(S)

    def reduced(self, fact, r, r2):
        """``[[H, Gᵀ], [G, −δ I]] (dx, dy) = (r, r2)`` by the block arrow: each ``M_j``, then ``S``."""
        (mlu, C, MiC, slu), k, R = fact, self.k, self.R
        a_ = self._solves(*mlu, jnp.concatenate([r[k:].reshape(R, 2 * k), r2.reshape(R, 6)], 1))
        u = self._solve(*slu, r[:k] - _es("jmk,jm->k", C, a_))
        sol = a_ - _es("jmk,k->jm", MiC, u)
        return jnp.concatenate([u, sol[:, :2 * k].reshape(-1)]), sol[:, 2 * k:].reshape(-1)

    def scaled(self, fact, wl, Wq_inv):
        return conic.scaled_rows(self, wl, Wq_inv)


def build(G, wrench, friction_low, grasp_limit, manipulation_limit, min_normal, weights, headroom,
          effort_map=None, effort_limit=None, scale=None) -> RobustProblem:
    """The :class:`RobustProblem` of one scenario's realisations (``G (R, 6, 3k)``, ``wrench (R, 6)``; JAX)."""
    G = jnp.asarray(G)
    dt = G.dtype
    R, _, k3 = G.shape
    k = k3 // 3
    scale = jnp.max(jnp.abs(G[:, 3:])) if scale is None else jnp.asarray(scale, dt)
    rows = jnp.concatenate([jnp.ones(3, dt), jnp.full(3, 1.0 / scale, dt)])
    Gs = (G * rows[None, :, None]).reshape(R, 6, k, 3)
    w = (jnp.asarray(wrench, dt) * rows).reshape(-1)
    n = k + 2 * k * R
    P = jnp.zeros(n, dt).at[:k].set(2.0 * jnp.asarray(weights, dt))
    ub = jnp.asarray(grasp_limit, dt) * (1.0 - jnp.asarray(headroom, dt))
    fm, fmin = jnp.asarray(manipulation_limit, dt), jnp.asarray(min_normal, dt)
    h = [jnp.full(k, ub), jnp.full(k, -fmin)]
    if effort_map is not None:
        E = jnp.asarray(effort_map, dt)
        lim = jnp.asarray(effort_limit, dt)
        live = jnp.isfinite(lim)
        E = jnp.where(live[..., None], E, 0.0)
        lim = jnp.broadcast_to(jnp.where(live, lim, 1.0)[None], (R,) + lim.shape).reshape(-1)  # padding: 0 ≤ 1
        h += [lim, lim]
    else:
        E = jnp.zeros((k, 0, 3), dt)
    h_q = jnp.zeros((R, k, 2, 3), dt).at[:, :, 1, 0].set(fm).reshape(-1, 3)
    lo = jnp.concatenate([jnp.full(k, fmin), jnp.full(2 * k * R, -fm)])
    hi = jnp.concatenate([jnp.full(k, ub), jnp.full(2 * k * R, fm)])
    return RobustProblem(P, jnp.zeros(n, dt), Gs[..., :2], Gs[..., 2], w, E, jnp.asarray(friction_low, dt),
                         jnp.concatenate(h), h_q, lo, hi)


def _start_point(pr: RobustProblem):
    """``f_z`` mid-box and each realisation's least-norm tangential forces for it."""
    ops = pr.operators()
    k, R = ops.k, ops.R
    fz = 0.5 * (pr.lo[:k] + pr.hi[:k])
    Gt = pr.Gt.reshape(R, 6, 2 * k)
    rhs = pr.w.reshape(R, 6) - _es("rsk,k->rs", pr.Gn, fz)
    GGt = _es("rsm,rqm->rsq", Gt, Gt) + 1e-9 * jnp.eye(6, dtype=fz.dtype)
    t = _es("rsm,rs->rm", Gt, lu_solve_small(*lu_small(GGt), rhs))
    return jnp.concatenate([fz, t.reshape(-1)])


class RobustSolution(NamedTuple):
    status: jnp.ndarray  # 0 optimal, 1 infeasible (Farkas certificate), 2 not converged
    x: jnp.ndarray  # (n,) the primal point: f_z, then every realisation's tangential forces
    psi: jnp.ndarray  # Σ Q_i f_zi² of the primal point
    bound: jnp.ndarray  # the dual lower bound on Ψ* (optimal) or the Farkas margin (infeasible)
    iterations: jnp.ndarray


def _margin_tol(pr, tol):
    return tol * (1.0 + jnp.max(jnp.abs(pr.w)) + jnp.max(jnp.abs(pr.h_l)))


def _finish(pr: RobustProblem, st, margin):
    bound, farkas = conic.certificates(pr, st)
    psi, _, _, accurate = conic.primal_standing(pr, st.x)
    infeasible = farkas > margin
    optimal = ~infeasible & st.done & accurate & conic.proves(psi, bound, pr.w.dtype)
    status = jnp.where(infeasible, 1, jnp.where(optimal, 0, 2))
    return RobustSolution(status, st.x, psi, jnp.where(infeasible, farkas, bound), st.it)


@programs.jit(static_argnames=("iterations", "polish", "rolled", "compact"))
def solve_batch(problems: RobustProblem, iterations: int = ITERATIONS, polish: bool = False,
                rolled: bool = True, compact: bool = True) -> RobustSolution:
    """Solve and certify a batch of robust programs (leading axis), compiled once per shape and dtype,
    the stragglers gathered (``compact``, :func:`jaxgrasp.solvers.conic.run_compacted`: 1,024 rows of 5 contacts
    ran in 0.97 ms a row against one loop's 1.17 ms on an H200, 2026-12-24, docs/performance.md). ``polish`` (float32
    problems, ``jax_enable_x64`` on): the float32 iterates continued in float64
    (:func:`jaxgrasp.solvers.conic.polish`), the answer in float64. ``rolled`` (the
    default): the LU factorisations as loops, which about halves the compilation (2026-12-24: the main job's
    certificate phase 71.3 s → 34.5 s cold on an H200; the 12 rows of tests/test_robust.py on 2 CPU cores,
    float64 13.5 s → 9.3 s, answers within 2e-13) for up to a third more run time on a CPU."""
    tol = conic.TOL[str(jnp.dtype(problems.w.dtype))]
    margin = jax.vmap(lambda p: _margin_tol(p, tol))(problems)
    st = conic.iterate(problems, jax.vmap(_start_point)(problems), margin, iterations, tol, rolled=rolled,
                       compact=compact)
    if polish:
        problems = conic.to_float64(problems)
        margin = jax.vmap(lambda p: _margin_tol(p, conic.TOL["float64"]))(problems)
        it = st.it
        st = conic.polish(problems, st, margin, jnp.zeros_like(st.done), rolled=rolled, compact=compact)
        st = st._replace(it=it + st.it)
    return jax.vmap(_finish)(problems, st, margin)


@functools.partial(jax.jit, static_argnames=("actuators",))
def _build_rows(G, wrench, mu, fg, fm, fmin, weights, headroom, effort_map, effort_limit, actuators: bool):
    one = lambda *a: build(*a[:8], *((a[8], a[9]) if actuators else (None, None)))  # noqa: E731
    return jax.vmap(one)(G, wrench, mu, fg, fm, fmin, weights, headroom, effort_map, effort_limit)


def _rows_of(reals, members) -> Realisations:
    """Rows ``members`` of a batch of realisations, or of a list of one row's each (stacked), as one batch."""
    if isinstance(reals, Realisations):
        m = np.asarray(members)
        return Realisations(reals.grasp[m], reals.wrench[m], np.asarray(reals.friction, float)[m], reals.lat[m],
                            reals.lon[m], reals.sampled)
    rows = [reals[s] for s in members]
    grasp, wrench, mu, lat, lon = (np.stack(f) if i != 2 else np.asarray(f, float) for i, f in enumerate(list(zip(*rows))[:5]))
    return Realisations(grasp, wrench, mu, lat, lon, rows[0].sampled)


def _reasons(group: Realisations, sampled, bad, mu_nominal, limits, actuators: bool, dt, precision, compact=True):
    """Why the robust programs of rows ``bad`` (of the padded batch ``group``, its rows' masks ``sampled (B, R)``)
    are infeasible, as :func:`jaxgrasp.solvers.robust.infeasibility_reason` words it: the first of its relaxations
    (the nominal realisation alone at the nominal μ without and with the headroom, at the lowered μ, the
    disturbance box's corners; else the sampled placements) that is still infeasible, each relaxation of every
    row packed into batches of the padded batch's size. A relaxation keeps the program's shape: the realisations
    it drops are copies of the nominal one (the same program, fewer distinct constraints), so the compiled
    program is reused. Returns ``(reasons, unresolved)``: ``unresolved`` where the interior point left a
    relaxation unconverged (the caller asks Clarabel)."""
    B, R = sampled.shape
    j = np.asarray(bad)
    nominal = np.argmax(~sampled, axis=1)  # each row's first unsampled realisation
    keep_nominal = np.repeat(nominal[:, None], R, axis=1)
    keep_box = np.where(sampled, nominal[:, None], np.arange(R)[None, :])
    fg, fm, fmin, qg, hr, emap, elim = limits
    # (realisations kept, μ, headroom) of each relaxation, in the chain's order
    chain = [(keep_nominal, mu_nominal, np.zeros(B)), (keep_nominal, mu_nominal, hr),
             (keep_nominal, group.friction, hr), (keep_box, group.friction, hr)]
    # Every (relaxation, row) pair packed into batches of the program's own size B (the compiled program
    # again): ceil(4 · len(bad) / B) calls, not 4.
    row = np.tile(j, len(chain))
    rel = np.repeat(np.arange(len(chain)), len(j))
    keep = np.concatenate([c[0][j] for c in chain])
    mu = np.concatenate([np.asarray(c[1], float)[j] for c in chain])
    head = np.concatenate([np.asarray(c[2], float)[j] for c in chain])
    st = np.empty(len(row), np.int64)
    for c0 in range(0, len(row), B):
        sel = np.minimum(np.arange(c0, c0 + B), len(row) - 1)
        r = row[sel]
        cols = [np.take_along_axis(group.grasp[r], keep[sel][:, :, None, None], 1),
                np.take_along_axis(group.wrench[r], keep[sel][:, :, None], 1), mu[sel], fg[r], fm[r], fmin[r], qg[r],
                head[sel], emap[r], elim[r]]
        with jax.enable_x64(True):
            pr = _build_rows(*jax.device_put([np.asarray(c, dt) for c in cols]), actuators=actuators)
            st[c0:c0 + B] = np.asarray(solve_batch(pr, polish=precision == "float32",
                                                   compact=compact).status)[:len(row) - c0]
    tests = [st[rel == i] for i in range(len(chain))]
    words = [np.full(len(j), "infeasible at the nominal friction and wrench (see the certificate's reason)"),
             np.char.add(np.char.add("force_headroom: f_z ≤ ", np.char.mod("%.4g", fg[j] * (1 - hr[j]))),
                         " N leaves too little force to hold the stage"),
             np.char.add("friction_rel_error: no normal forces within the limits hold the stage at μ = ",
                         np.char.mod("%.4g", np.asarray(group.friction, float)[j])),
             np.full(len(j), "wrench_margin: no normal forces within the limits hold every wrench of the disturbance box")]
    out = np.char.add(np.char.add("placement_error: no normal forces within the limits hold every sampled contact "
                                  "displacement (", np.sum(sampled[j], axis=1).astype(str)), " samples)").astype(object)
    decided, unresolved = np.zeros(len(j), bool), np.zeros(len(j), bool)
    for st, w in zip(tests, words):  # the chain's order: the first relaxation still infeasible names the reason
        out = np.where(~decided & (st == 1), w, out)
        unresolved |= ~decided & (st == 2)
        decided |= st != 0
    return out, unresolved


def _padded_rows(reals, members, fg, fm, fmin, weights, hr, effort_map, effort_limit, batch: int, precision: str):
    """Rows ``members`` of ``reals`` padded to ``B = max(bucket(len(members)), batch)`` rows (the last repeated), and
    their robust programs: ``(B, sel, qg, actuators, emap, elim, group, cols, problems)``."""
    S = len(fg)
    k = reals.grasp.shape[-1] // 3 if isinstance(reals, Realisations) else reals[members[0]].grasp.shape[-1] // 3
    B = max(bucket(len(members)), batch)
    sel = np.asarray(members)[np.minimum(np.arange(B), len(members) - 1)]
    qg = np.ones((S, k)) if weights is None else np.broadcast_to(np.asarray(weights, float), (S, k))
    actuators = effort_map is not None and bool(np.isfinite(np.asarray(effort_limit, float)[sel]).any())
    emap = np.asarray(effort_map, float)[sel] if actuators else np.zeros((B, k, 1, 3))
    elim = np.asarray(effort_limit, float)[sel] if actuators else np.full((B, k, 1), np.inf)
    group = _rows_of(reals, sel)
    with jax.enable_x64(True):
        dt = jnp.float64 if precision == "float64" else jnp.float32
        cols = [group.grasp, group.wrench, group.friction, fg[sel], fm[sel], fmin[sel], qg[sel], hr[sel], emap, elim]
        pr = _build_rows(*jax.device_put([np.asarray(c, dt) for c in cols]), actuators=actuators)
    return B, sel, qg, actuators, emap, elim, group, cols, pr


def precompile(reals: Realisations, grasp_limit, manipulation_limit, min_normal, weights, headroom, effort_map=None,
               effort_limit=None, batch: int = 0, compact: bool = True) -> None:
    """Compile (or load from the compilation cache) the program :func:`solve_robust_rows` runs on the batch of rows
    ``reals`` padded to ``batch`` (the same arguments, float64), without solving: a caller overlaps it with other
    work (a sweep or a trial, with its solver's compilation)."""
    S = len(reals.grasp)
    fg, fm, fmin, hr = (np.broadcast_to(np.asarray(a, float), (S,))
                        for a in (grasp_limit, manipulation_limit, min_normal, headroom))
    *_, pr = _padded_rows(reals, list(range(S)), fg, fm, fmin, weights, hr, effort_map, effort_limit, batch, "float64")
    with jax.enable_x64(True):
        solve_batch.compile(pr, compact=compact)


def solve_robust_rows(reals, grasp_limit, manipulation_limit, min_normal, weights, headroom,
                      effort_map=None, effort_limit=None, friction=None, precision: str = "float64",
                      diagnose: bool = True, fallback: bool = True, batch: int = 0, compact: bool = True):
    """The robust plans of a batch of rows (:func:`jaxgrasp.model.uncertainty.realisations_batch`, or a list of
    one :class:`Realisations` each; NumPy per-row arrays for the rest; ``effort_map (S, k, a, 3)`` /
    ``effort_limit (S, k, a)`` or None), as :func:`jaxgrasp.solvers.robust.solve_robust` gives them one by one:
    the interior point in one compiled call per realisation count, the plans measured on their realisations in
    one pass, an infeasible row's reason from its relaxations in batch (``diagnose``, :func:`_reasons`), Clarabel
    for the rows (and relaxations) it leaves unconverged.
    ``dual`` is the interior point's bound. ``fallback=False``: an unconverged row is returned as ``"error"``
    instead. ``precision="float32"``: float32 iterations polished in float64 (:func:`solve_batch`'s ``polish``).
    Returns the plans as one :class:`~jaxgrasp.solvers.robust.RobustPlan` of arrays (a leading row axis) for a
    batch of realisations, a list of plans for a list. ``batch``: the least size the rows are padded to (a caller's
    batches of different row counts then share one compiled program), else :func:`bucket` of their count.
    ``compact``: :func:`solve_batch`'s, for the rows and their relaxations."""
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision = {precision!r}: allowed 'float32', 'float64'")
    batched = isinstance(reals, Realisations)
    S = len(reals.grasp) if batched else len(reals)
    plans: list[RobustPlan | None] = [None] * S
    fg, fm, fmin = (np.broadcast_to(np.asarray(a, float), (S,)) for a in (grasp_limit, manipulation_limit, min_normal))
    hr = np.broadcast_to(np.asarray(headroom, float), (S,))
    mu_nom = [None] * S if friction is None else list(np.broadcast_to(np.asarray(friction, float), (S,)))
    groups: dict[tuple, list[int]] = {}
    if batched:
        groups[reals.grasp.shape[1:]] = list(range(S))
    else:
        for s, r in enumerate(reals):
            groups.setdefault(r.grasp.shape, []).append(s)
    for shape, members in groups.items():
        R, _, k3 = shape
        k = k3 // 3
        B, sel, qg, actuators, emap, elim, group, cols, pr = _padded_rows(
            reals, members, fg, fm, fmin, weights, hr, effort_map, effort_limit, batch, precision)
        with jax.enable_x64(True):
            dt = jnp.float64 if precision == "float64" else jnp.float32
            sol = jax.tree.map(np.asarray, solve_batch(pr, polish=precision == "float32", compact=compact))
        n = len(members)
        x = sol.x[:n].astype(float)
        found = plan_at(_rows_of(group, np.arange(n)), x[:, :k], x[:, k:].reshape(n, R, k, 2), qg[sel[:n]], fm[sel[:n]],
                        sol.bound[:n])  # every row's plan measured at once; kept where the point is an optimum
        code = sol.status[:n]
        status = np.select([code == 0, code == 1], ["optimal", "infeasible"], "error").astype(object)
        reason = np.select([code == 0, code == 1], ["", "infeasible"],
                           f"the interior point did not converge in {ITERATIONS} iterations").astype(object)
        ask = (code == 2) if fallback else np.zeros(n, bool)  # the rows Clarabel answers
        bad = np.flatnonzero(code == 1)
        if diagnose and len(bad):  # every infeasible row's relaxations, packed in batches (same compiled program)
            sampled = (np.broadcast_to(reals.sampled, (B, R)) if batched
                       else np.stack([np.asarray(reals[s].sampled, bool) for s in sel]))
            mu = group.friction if friction is None else np.asarray(friction, float)[sel]
            reason[bad], unresolved = _reasons(group, sampled, bad, mu, cols[3:], actuators, dt, precision, compact)
            ask[bad[unresolved]] = True
        lost = code != 0  # no plan: NaN forces and measures
        nan = lambda a: np.where(lost.reshape((-1,) + (1,) * (np.ndim(a) - 1)), np.nan, a)  # noqa: E731
        plan = RobustPlan(status, nan(found.fz), nan(found.tangential), nan(found.psi), nan(found.dual),
                          nan(found.residual), nan(found.cone_violation), reason)
        for j in np.flatnonzero(ask):  # Clarabel, for what the interior point left unconverged
            s = members[j]
            real = group.row(j)
            args = (fg[s], fm[s], fmin[s], None if weights is None else qg[s], hr[s],
                    emap[j] if actuators else None, elim[j] if actuators else None)
            one = (no_plan(real, "infeasible", infeasibility_reason(real, *args, mu_nom[s])) if code[j] == 1
                   else solve_robust(real, *args, diagnose=diagnose, friction=mu_nom[s]))
            for field, v in zip(plan, one):
                field[j] = v
        if batched:
            return plan
        for j, s in enumerate(members):
            plans[s] = plan.row(j)
    return plans
