"""The fixed-layout force problem solved and certified in JAX, batched: a primal-dual interior point.

For a fixed layout, minimising ``Ψ = Σ Q_i f_zi²`` subject to ``G f = w``, the friction cones
``‖f_t‖ ≤ μ f_z``, the caps ``‖f_t‖ ≤ f_m``, ``f_min ≤ f_z ≤ f_g`` and the actuator limits
``|E_i f_i| ≤ e_max`` is a small second-order-cone program (SPEC §6). Written as

    minimise ½ xᵀ P x   subject to   G x = w,   s = h − A x ∈ K,

with ``K`` = R₊^l (the bounds and actuator rows) × Q³ × … (a friction cone and a cap per contact),
it is solved by a primal-dual path-following method with Nesterov–Todd scaling and Mehrotra's
predictor-corrector (as in CVXOPT's ``coneqp``, Vandenberghe 2010), one reduced KKT system per
iteration (:func:`_kkt_factor`: by contact blocks in float64, whole in float32): jit-compiled,
vmapped over scenarios, at most :data:`ITERATIONS` iterations, no host round trip. A batch
(:func:`solve_batch`) takes two iterations in lockstep, then rounds of two iterations on the
scenarios still running, gathered into a sub-batch (converged ones are frozen); it runs phase II
alone, each scenario stopping at its proven optimum or its first Farkas certificate, and
:func:`~.ipm_rows.certify_rows` solves the few left unconverged again with phase I first. A scenario converges
once its iterate is primal feasible and its dual bound proves its objective to :data:`GAP_TOL`. The
dtype follows the inputs (float64 needs ``jax_enable_x64``); float32 iterates are polished in float64
(:func:`polish`, a few float64 iterations from each), since where many constraints are active a
float32 point can meet every cone to 1e-5 N yet lie 1e-3 N from the optimum.

The method itself is :mod:`.conic`'s, which reads a problem through its ``operators()``
(:class:`~.conic.Operators`: :class:`Dense` here, the robust program's block arrow in
:mod:`.robust_ipm`); this module holds the fixed-layout program (:class:`Problem`, :func:`build`), its
KKT factorisations (:class:`BlockKKT`, :class:`WholeKKT`), its two phases and the range test.
Rows of NumPy inputs are certified by :mod:`.ipm_rows`.

Every answer carries its own proof, not a comparison with another program:

* a primal point and its residuals (equilibrium, cones, bounds);
* a **lower bound** from its dual point: for any ``z ∈ K*`` and any ``y``, the minimum of the
  Lagrangian over the box ``B = {|f_x|, |f_y| ≤ f_m, f_min ≤ f_z ≤ f_g}`` (which holds every
  feasible force) is at most Ψ*; the minimum over a box of a separable quadratic is closed form, so
  the bound is exact whatever the dual residual. ``gap = Ψ − bound``;
* for an infeasible scenario, a **Farkas certificate** ``(y, z)``, ``z ∈ K*``, with
  ``min_{x ∈ B} yᵀ(G x − w) + zᵀ(A x − h) > 0``: no feasible force can exist (for one,
  the bracket would be ≤ 0). It comes from the phase-I program (minimise t with every cone and
  bound relaxed by t), solved by the same method; a wrench outside range(G) gets
  ``y = w − G G⁺ w``. The reason names the constraint groups the certificate's multipliers load.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import programs
from ..numerics import HIGHEST, lu_rolled, lu_small, lu_solve_rolled, lu_solve_small
from .conic import (
    ITERATIONS,
    TOL,
    lagrangian_bound,
    mm,
    mtv,
    mv,
    normalised_farkas,
    polish,
    primal_standing,
    proves,
    run_compacted,
    run_lane,
    start,
    stepper,
    to_float64,
)

# Iterative-refinement passes of a Newton direction, (predictor, corrector), of the fixed-layout
# program (:class:`Dense`; each problem's operators carry theirs as ``refinement``). In float64 its factorisation by
# contact blocks is accurate enough alone: with (0, 0), benchmarks/ipm_certificates.py's 10⁴ scenarios
# of 3 and of 5 contacts get Clarabel's verdicts, none unconverged; on 1,024 of 5 contacts, the
# iteration counts of (2, 2) and Ψ* to 1e-11, 1.45× faster.
REFINEMENT = {"float64": (0, 0), "float32": (3, 3)}
GROUPS = ("bruise limits", "min_normal", "actuator limits", "friction", "bruise limits")  # nonneg rows, then cones


class Problem(NamedTuple):
    """One fixed-layout scenario as cone-program data (add a leading axis for a batch)."""

    P: jnp.ndarray  # (n,) diagonal of P
    G: jnp.ndarray  # (6, n) equilibrium, torque rows divided by the radius
    w: jnp.ndarray  # (6,)
    A_l: jnp.ndarray  # (l, n) nonnegative rows: s_l = h_l − A_l x ≥ 0
    h_l: jnp.ndarray  # (l,)
    A_q: jnp.ndarray  # (c, 3, n) second-order cones: s_q = h_q − A_q x ∈ Q³
    h_q: jnp.ndarray  # (c, 3)
    lo: jnp.ndarray  # (n,) the box B holding every feasible force
    hi: jnp.ndarray  # (n,)
    group_l: jnp.ndarray  # (l,) int: which constraint group each row belongs to (index into GROUPS)
    c: jnp.ndarray  # (n,) linear objective (the objective is ½ xᵀPx + cᵀx)

    def operators(self, rolled: bool = False) -> "Dense":
        """The products with ``A``, ``G`` and the KKT solves the method needs (:class:`Dense`)."""
        return Dense(self, rolled)


class Solution(NamedTuple):
    """A batch of answers (leading axis = scenarios); every field is a JAX array."""

    status: jnp.ndarray  # int: 0 optimal, 1 infeasible, 2 not converged
    psi: jnp.ndarray  # primal objective: Σ Q f_z², or max f_z (nan unless optimal)
    bound: jnp.ndarray  # the dual lower bound on Ψ* (optimal) or the Farkas margin (> 0: infeasible)
    force: jnp.ndarray  # (k, 3) the primal forces in contact frames
    residual: jnp.ndarray  # ‖G f − w‖∞ of the primal point (N, and N·m / r)
    cone_violation: jnp.ndarray  # largest violation of a cone or bound by the primal point (N)
    groups: jnp.ndarray  # (len(GROUPS),) share of an infeasibility certificate's multipliers per group
    range_residual: jnp.ndarray  # ‖G G⁺ w − w‖ (> tolerance: the wrench is outside range(G))
    iterations: jnp.ndarray  # phase I and phase II together
    # The certificate itself, in the Lagrangian ``½xᵀPx + cᵀx + yᵀ(Gx − w) + zᵀ(Ax − h)`` of the problem as
    # :func:`build` writes it (z in K*, projected): the dual point when optimal, the Farkas ray (y, z)
    # when infeasible (a wrench outside range(G): y = G G⁺ w − w, z = 0), zeros otherwise.
    x: jnp.ndarray  # (n,) the primal point
    y: jnp.ndarray  # (6,)
    z_l: jnp.ndarray  # (l,)
    z_q: jnp.ndarray  # (c, 3)


def build(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal=0.0, weights=None,
          effort_map=None, effort_limit=None, objective: str = "psi") -> Problem:
    """The cone-program data of one scenario (JAX, batched by vmap); ``G (6, 3k)`` in contact frames.

    ``objective``: ``"psi"`` (Σ Q_i f_zi², the default) or ``"max_normal"`` (the largest normal force,
    seed 2's objective and ``grasp.mod``'s: one more variable t ≥ f_zi, minimised).
    """
    if objective not in ("psi", "max_normal"):
        raise ValueError(f"objective = {objective!r}: allowed 'psi', 'max_normal'")
    G = jnp.asarray(G)
    dt = G.dtype
    n = G.shape[-1]
    k = n // 3
    scale = jnp.concatenate([jnp.ones(3, dt), jnp.full(3, 1.0 / radius, dt)])
    Gs, ws = G * scale[:, None], jnp.asarray(wrench, dt) * scale
    w_q = jnp.ones(k, dt) if weights is None else jnp.asarray(weights, dt)
    P = jnp.zeros(n, dt).at[2::3].set(2.0 * w_q)
    ez = jnp.eye(n, dtype=dt)[2::3]  # (k, n)
    ex, ey = jnp.eye(n, dtype=dt)[0::3], jnp.eye(n, dtype=dt)[1::3]
    rows = [ez, -ez]
    h = [jnp.full(k, grasp_limit, dt), jnp.full(k, -min_normal, dt)]
    grp = [np.zeros(k, int), np.ones(k, int)]
    if effort_map is not None:
        E = jnp.asarray(effort_map, dt)  # (k, a, 3)
        a = E.shape[1]
        lim = jnp.asarray(effort_limit, dt)
        live = jnp.isfinite(lim)
        blk = jnp.zeros((k, a, n), dt)
        for i in range(k):
            blk = blk.at[i, :, 3 * i:3 * i + 3].set(E[i])
        blk = jnp.where(live[..., None], blk, 0.0).reshape(k * a, n)
        lim = jnp.where(live, lim, 1.0).reshape(k * a)  # a padding row: 0 ≤ 1, always slack
        rows += [blk, -blk]
        h += [lim, lim]
        grp += [np.full(2 * k * a, 2)]
    A_l = jnp.concatenate(rows)
    h_l = jnp.concatenate(h)
    mu = jnp.asarray(friction, dt)
    fric = -jnp.stack([mu * ez, ex, ey], axis=1)  # (k, 3, n): s = (μ f_z, f_x, f_y)
    cap = -jnp.stack([jnp.zeros_like(ez), ex, ey], axis=1)  # s = (f_m, f_x, f_y)
    A_q = jnp.concatenate([fric, cap])
    h_q = jnp.concatenate([jnp.zeros((k, 3), dt), jnp.zeros((k, 3), dt).at[:, 0].set(manipulation_limit)])
    fm, fg = jnp.asarray(manipulation_limit, dt), jnp.asarray(grasp_limit, dt)
    lo = jnp.stack([-fm * jnp.ones(k, dt), -fm * jnp.ones(k, dt), jnp.full(k, min_normal, dt)], 1).reshape(n)
    hi = jnp.stack([fm * jnp.ones(k, dt), fm * jnp.ones(k, dt), fg * jnp.ones(k, dt)], 1).reshape(n)
    group = jnp.asarray(np.concatenate(grp))
    if objective == "psi":
        return Problem(P, Gs, ws, A_l, h_l, A_q, h_q, lo, hi, group, jnp.zeros(n, dt))
    # max_normal: x = (f, t), rows f_zi − t ≤ 0, minimise t over min_normal ≤ t ≤ f_g.
    pad = lambda A: jnp.concatenate([A, jnp.zeros(A.shape[:-1] + (1,), dt)], -1)  # noqa: E731
    top = jnp.concatenate([ez, -jnp.ones((k, 1), dt)], -1)
    return Problem(jnp.zeros(n + 1, dt), pad(Gs), ws, jnp.concatenate([pad(A_l), top]),
                   jnp.concatenate([h_l, jnp.zeros(k, dt)]), pad(A_q), h_q,
                   jnp.concatenate([lo, jnp.asarray(min_normal, dt)[None]]), jnp.concatenate([hi, fg[None]]),
                   jnp.concatenate([group, jnp.zeros(k, group.dtype)]), jnp.zeros(n + 1, dt).at[n].set(1.0))


class WholeKKT(NamedTuple):
    """The reduced KKT matrix factorised whole (float32): ``Ã`` dense, its pivoted LU."""

    At: jnp.ndarray  # (l + 3c, n) Ã = (A_l / w_l; W⁻¹ A_q)
    LU: jnp.ndarray
    perm: jnp.ndarray
    rolled: bool  # factorised as a loop (lu_rolled)

    def scaled(self):
        return (lambda dx: mv(self.At, dx)), (lambda r: mtv(self.At, r))

    def solve(self, r, r2):
        n = self.At.shape[1]
        sol = (lu_solve_rolled if self.rolled else lu_solve_small)(self.LU, self.perm, jnp.concatenate([r, r2]))
        return sol[:n], sol[n:]


class BlockKKT(NamedTuple):
    """The reduced KKT matrix by contact blocks (float64): ``Ã`` with the cones compact, the blocks' LU,
    their couplings ``C`` to the global unknowns, ``H_ff⁻¹ C`` and the Schur complement's LU."""

    At_l: jnp.ndarray  # (l, n)
    At_c: jnp.ndarray  # (c, 3, 3) each cone's scaled rows on its contact
    At_g: jnp.ndarray  # (c, 3, n − 3k) ... and on the variables after the forces
    blu: tuple
    C: jnp.ndarray
    HiC: jnp.ndarray
    slu: tuple

    def scaled(self):
        nl = self.At_l.shape[0]
        return (lambda dx: jnp.concatenate([mv(self.At_l, dx), _cone_mv(self.At_c, self.At_g, dx).reshape(-1)]),
                lambda r: mtv(self.At_l, r[:nl]) + _cone_mtv(self.At_c, self.At_g, r[nl:].reshape(-1, 3)))

    def solve(self, r, r2):
        nf = self.HiC.shape[0]
        n = nf + self.At_g.shape[-1]
        a = lu_solve_small(*self.blu, r[:nf].reshape(-1, 3)).reshape(nf)  # H_ff⁻¹ r_f
        u = lu_solve_small(*self.slu, jnp.concatenate([r[nf:], r2]) - mtv(self.C, a))
        return jnp.concatenate([a - mv(self.HiC, u), u[: n - nf]]), u[n - nf:]


def _kkt_factor(Pd, G, A_l, A_q, wl, Wq_inv, rolled: bool = False) -> WholeKKT | BlockKKT:
    """The scaled reduced KKT matrix of one iteration, factorised once for all its solves.

    Unknowns ``dx, dy`` and ``dz̃ = W dz``:  P dx + Gᵀ dy + (W⁻¹A)ᵀ dz̃ = rx,  G dx = ry,
    W⁻¹A dx − dz̃ = −W⁻¹ rs  (i.e. W² dz = A dx + rs). Scaling by W keeps the system's entries
    moderate where forming ``P + Aᵀ W⁻² A`` would span many orders of magnitude near the optimum.
    Eliminating dz̃ leaves ``[[H, Gᵀ], [G, 0]]`` with ``H = P + ÃᵀÃ``.

    float64: every cone and bound row touches one contact's three forces (and the variables after
    the 3k forces: phase I's t, the max-normal bound), so ``H``'s force block is block-diagonal,
    one 3 × 3 block per contact (Boyd & Wegbreit 2007): the blocks are factorised side by side and
    the rest is a Schur complement over the global unknowns ``u = (dx after the forces, dy)``,
    ``S = D − Cᵀ H_ff⁻¹ C``, of size 6 + (n − 3k): the cost is linear in the contacts.
    float32: near the optimum a block's conditioning passes float32's reach, so the whole matrix is
    factorised, pivoted:
    unrolled (:func:`lu_small`, the faster program) or, with ``rolled``, as a loop (:func:`lu_rolled`,
    a third of the compilation, for programs that hold the interior point several times). Neither
    calls LAPACK (see :mod:`jaxgrasp.numerics`).
    """
    n, p = Pd.shape[0], G.shape[0]
    At_l = A_l / wl[:, None]
    if Pd.dtype != jnp.float64:
        At = jnp.concatenate([At_l, mm(Wq_inv, A_q).reshape(-1, n)])
        H = jnp.diag(Pd + 1e-13) + mm(At.T, At)
        K = jnp.block([[H, G.T], [G, -1e-13 * jnp.eye(p, dtype=Pd.dtype)]])
        return WholeKKT(At, *(lu_rolled(K) if rolled else lu_small(K)), rolled)
    Aq_c, Aq_g = _cone_blocks(A_q)
    k = Aq_c.shape[0] // 2
    nf = 3 * k
    At_c, At_g = mm(Wq_inv, Aq_c), mm(Wq_inv, Aq_g)  # the cones' scaled rows, compact
    # Only H's contact blocks, their couplings to the variables after the forces and that corner.
    Af, Ag = At_l[:, :nf].reshape(-1, k, 3), At_l[:, nf:]
    es = functools.partial(jnp.einsum, precision=HIGHEST)
    blocks = es("rki,rkj->kij", Af, Af) + es("cmi,cmj->cij", At_c, At_c).reshape(2, k, 3, 3).sum(0) + \
        (Pd[:nf] + 1e-13).reshape(k, 3)[..., None] * jnp.eye(3, dtype=Pd.dtype)  # (k, 3, 3)
    H_fg = (es("rki,rg->kig", Af, Ag) + es("cmi,cmg->cig", At_c, At_g).reshape(2, k, 3, -1).sum(0)).reshape(nf, n - nf)
    H_gg = jnp.diag(Pd[nf:] + 1e-13) + mm(Ag.T, Ag) + es("cmg,cmh->gh", At_g, At_g)
    C = jnp.concatenate([H_fg, G[:, :nf].T], 1)  # (3k, m) couplings to the global unknowns
    m = C.shape[1]
    D = jnp.block([[H_gg, G[:, nf:].T], [G[:, nf:], -1e-13 * jnp.eye(p, dtype=Pd.dtype)]])
    blu = lu_small(blocks)
    HiC = lu_solve_small(*blu, C.reshape(k, 3, m)).reshape(nf, m)
    return BlockKKT(At_l, At_c, At_g, blu, C, HiC, lu_small(D - mm(C.T, HiC)))


def _cone_blocks(A_q):
    """``A_q (c, 3, n)`` compact: cone j touches contact ``j mod k``'s three forces (the friction cones,
    then the caps, as :func:`build` orders them) and the variables after the 3k forces, so it is
    ``(c, 3, 3)`` on its contact and ``(c, 3, n − 3k)`` on those."""
    c, _, n = A_q.shape
    k = c // 2
    j = np.arange(c)
    return A_q[:, :, :3 * k].reshape(c, 3, k, 3)[j, :, j % k, :], A_q[:, :, 3 * k:]


def _cone_mv(Aq_c, Aq_g, x):
    """``A_q x`` from :func:`_cone_blocks`'s compact form."""
    k = Aq_c.shape[0] // 2
    xf = x[:3 * k].reshape(k, 3)
    return jnp.einsum("cmi,ci->cm", Aq_c, jnp.concatenate([xf, xf]), precision=HIGHEST) + mv(Aq_g, x[3 * k:])


def _cone_mtv(Aq_c, Aq_g, z):
    """``A_qᵀ z`` (summed over the cones) from :func:`_cone_blocks`'s compact form."""
    k = Aq_c.shape[0] // 2
    f = jnp.einsum("cmi,cm->ci", Aq_c, z, precision=HIGHEST).reshape(2, k * 3).sum(0)
    return jnp.concatenate([f, jnp.einsum("cmg,cm->g", Aq_g, z, precision=HIGHEST)])


class Dense:
    """A :class:`Problem`'s products and KKT solves: dense ``A`` and ``G``, the force block by contacts."""

    refinement = REFINEMENT

    def __init__(self, pr: Problem, rolled: bool = False):
        self.pr, self.rolled = pr, rolled
        self.cones = _cone_blocks(pr.A_q)

    def A(self, x):
        return mv(self.pr.A_l, x), _cone_mv(*self.cones, x)

    def AT(self, z_l, z_q):
        return mtv(self.pr.A_l, z_l) + _cone_mtv(*self.cones, z_q)

    def G(self, x):
        return mv(self.pr.G, x)

    def GT(self, y):
        return mtv(self.pr.G, y)

    def factor(self, wl, Wq_inv):
        pr = self.pr
        return _kkt_factor(pr.P, pr.G, pr.A_l, pr.A_q, wl, Wq_inv, self.rolled)

    def scaled(self, fact, wl, Wq_inv):
        """``(Ã dx, Ãᵀ r)`` with ``Ã = (A_l / w_l; W⁻¹ A_q)``, from the factorisation's ``Ã``."""
        return fact.scaled()

    def reduced(self, fact, r, r2):
        return fact.solve(r, r2)


def _least_norm(G, w, rolled: bool = False):
    """``x = G⁺ w`` for ``G (p, n)``, p ≤ n, by iterated Tikhonov on ``G Gᵀ`` (no LAPACK call).

    Each pass shrinks the error of the part of ``w`` in range(G) by ``ε / (σ² + ε)``; the part
    outside range(G) stays in the residual ``w − G x``, which is what the range test reads.
    """
    GGt = mm(G, G.T)
    eps = (1e-12 if G.dtype == jnp.float64 else 1e-7) * jnp.trace(GGt) / G.shape[0]
    A = GGt + eps * jnp.eye(G.shape[0], dtype=G.dtype)
    lu, lu_solve = (lu_rolled, lu_solve_rolled) if rolled else (lu_small, lu_solve_small)
    fact = lu(A)
    x = jnp.zeros(G.shape[1], G.dtype)
    for _ in range(3):
        x = x + mtv(G, lu_solve(*fact, w - mv(G, x)))
    return x


def _phase_one(pr: Problem) -> Problem:
    """Every cone and bound relaxed by t ≥ …, objective t: always strictly feasible when w ∈ range(G)."""
    n = pr.G.shape[1]
    dt = pr.G.dtype
    pad = lambda A: jnp.concatenate([A, jnp.zeros(A.shape[:-1] + (1,), dt)], -1)  # noqa: E731
    A_l = jnp.concatenate([pad(pr.A_l).at[:, n].set(-1.0), jnp.zeros((1, n + 1), dt).at[0, n].set(-1.0)])
    h_l = jnp.concatenate([pr.h_l, jnp.array([1e3], dt)])  # t ≥ −1000: keeps t bounded below
    A_q = pad(pr.A_q).at[:, 0, n].set(-1.0)  # s₀ = h₀ − a₀x + t
    big = 1e3 + jnp.max(jnp.abs(pr.hi))
    return Problem(jnp.zeros(n + 1, dt), pad(pr.G), pr.w, A_l, h_l, A_q, pr.h_q,
                   jnp.concatenate([pr.lo - big, jnp.array([-1e3], dt)]),
                   jnp.concatenate([pr.hi + big, jnp.array([1e3], dt)]),
                   jnp.concatenate([pr.group_l, jnp.array([0])]), jnp.zeros(n + 1, dt))


class _Pre(NamedTuple):
    """Per scenario, what the phases share: the least-norm start and the range test."""

    x_ls: jnp.ndarray
    ray: jnp.ndarray  # G G⁺ w − w: the Farkas ray y of a wrench outside range(G) (with z = 0)
    outside: jnp.ndarray
    range_res: jnp.ndarray
    ray_margin: jnp.ndarray
    margin_tol: jnp.ndarray


def _prelude(pr: Problem, tol: float, rolled: bool) -> _Pre:
    """Range test: a wrench outside range(G) has the Farkas ray y = w − G G⁺ w. It is declared infeasible only
    when the ray checks: its margin ``min_{x ∈ B} yᵀ(w − G x) = yᵀw − Σ_i max(c_i lo_i, c_i hi_i)``, ``c = Gᵀy``
    (exact over the box B that holds every feasible force), is above the margin tolerance; otherwise the
    phases decide."""
    dt = pr.G.dtype
    x_ls = _least_norm(pr.G, pr.w, rolled)
    y_ray = pr.w - mv(pr.G, x_ls)
    range_res = jnp.linalg.norm(y_ray)
    c = mtv(pr.G, y_ray)
    ray_margin = jnp.dot(y_ray, pr.w) - jnp.sum(jnp.maximum(c * pr.lo, c * pr.hi))
    margin_tol = tol * (1.0 + jnp.max(jnp.abs(pr.w)) + jnp.max(jnp.abs(pr.h_l), initial=0.0))
    outside = (range_res > (1e-6 if dt == jnp.float64 else 1e-4) * (1.0 + jnp.linalg.norm(pr.w))) & (ray_margin > margin_tol)
    return _Pre(x_ls, -y_ray, outside, range_res, ray_margin, margin_tol)


def _phase_one_farkas(pr: Problem, st):
    """The Farkas margin of a phase-I iterate's multipliers for the original problem, and the ray."""
    margin, z = lagrangian_bound(pr, st.y, st.z_l[:-1], st.z_q, quadratic=False)
    return margin, (st.y,) + z


def _phase_one_step(pr: Problem, pre: _Pre, tol: float, rolled: bool):
    """Phase I: min t, with the relaxed cones; t* > 0 proves infeasibility. It stops at the first
    equilibrium-feasible iterate with t < 0 (a strictly feasible force exists: the scenario is
    feasible), or at the first whose multipliers already make a Farkas certificate of the original
    problem (min over B of yᵀ(Gx − w) + zᵀ(Ax − h) > 0 with z ∈ K*: no force can be feasible)."""
    n = pr.G.shape[1]

    def settled(st, primal_ok):
        return (primal_ok & (st.x[n] < 0)) | (_phase_one_farkas(pr, st)[0] > pre.margin_tol)

    return stepper(_phase_one(pr), jnp.zeros(n + 1, pr.G.dtype).at[n].set(1.0), tol, early=settled, rolled=rolled)


def _phase_two_step(pr: Problem, pre: _Pre, tol: float, rolled: bool, phase_one: bool):
    """Phase II, converged once the dual bound proves the objective; without phase I, also stopped at
    the first iterate whose normalised multipliers make a Farkas certificate."""
    return stepper(pr, pr.c, tol, rolled=rolled, proven=True, farkas_margin=None if phase_one else pre.margin_tol)


def _epilogue(pr: Problem, pre: _Pre, it1, s2, farkas, ray) -> Solution:
    dt = pr.G.dtype
    k = pr.G.shape[1] // 3
    fy, fz_l, fz_q = ray
    infeasible = pre.outside | (farkas > pre.margin_tol)
    bound, (dz_l, dz_q) = lagrangian_bound(pr, s2.y, s2.z_l, s2.z_q, quadratic=True)
    x = s2.x
    psi, res, viol, accurate = primal_standing(pr, x)
    optimal = ~infeasible & s2.done & accurate & proves(psi, bound, dt)
    status = jnp.where(infeasible, 1, jnp.where(optimal, 0, 2))
    # Which groups the certificate's multipliers load (nonneg rows by group; cones: friction, then caps).
    share_l = jnp.zeros(len(GROUPS), dt).at[pr.group_l].add(fz_l)
    share_q = jnp.stack([jnp.sum(fz_q[:k, 0]), jnp.sum(fz_q[k:, 0])])
    shares = share_l.at[3].add(share_q[0]).at[4].add(share_q[1])
    shares = shares / jnp.maximum(jnp.sum(shares), 1e-30)
    pick = lambda outside, farkas_, dual: jnp.where(  # noqa: E731
        infeasible, jnp.where(pre.outside, outside, farkas_), jnp.where(optimal, dual, 0.0))
    return Solution(status, jnp.where(optimal, psi, jnp.nan),
                    jnp.where(infeasible, jnp.where(pre.outside, pre.ray_margin, farkas),
                              jnp.where(optimal, bound, jnp.nan)),
                    x[:3 * k].reshape(k, 3), res, viol, shares, pre.range_res, it1 + s2.it,
                    x, pick(pre.ray, fy, s2.y), pick(0.0, fz_l, dz_l), pick(0.0, fz_q, dz_q))


def _solve(pr: Problem, iterations: int, tol, phase_one: bool, rolled: bool, vm, run,
           polished: bool = False, compact: bool = False) -> Solution:
    """The two phases on one scenario (``vm`` the identity, ``run`` :func:`run_lane`) or on a batch
    (``vm = jax.vmap``, ``run`` :func:`run_compacted`): one program for both. ``polished``: phase II's
    float32 iterates continued in float64 (:func:`polish`, its stragglers gathered with ``compact``); the answer
    is float64's."""
    dt = pr.G.dtype
    tol = TOL[str(jnp.dtype(dt))] if tol is None else tol
    pre = vm(lambda p: _prelude(p, tol, rolled))(pr)
    if phase_one:
        st0 = vm(lambda p, q: start(_phase_one(p), jnp.append(q.x_ls, 0.0), q.outside))(pr, pre)
        s1 = run((pr, pre), lambda lane: _phase_one_step(*lane, tol, rolled), st0, iterations)
        farkas, ray = vm(_phase_one_farkas)(pr, s1)
        skip = pre.outside | (farkas > pre.margin_tol)
        it1 = s1.it
    else:
        skip, it1 = pre.outside, jnp.zeros_like(pre.outside, dtype=jnp.int32)
    st0 = vm(start)(pr, pre.x_ls, skip)
    s2 = run((pr, pre), lambda lane: _phase_two_step(*lane, tol, rolled, phase_one), st0, iterations)
    if polished:  # a batch only (solve_batch)
        if phase_one:
            raise ValueError("polish: phase II alone")
        it1, pr = s2.it, to_float64(pr)
        pre = vm(lambda p: _prelude(p, TOL["float64"], rolled))(pr)
        s2 = polish(pr, s2, pre.margin_tol, pre.outside, rolled=rolled, compact=compact)
    if not phase_one:
        farkas, ray = vm(normalised_farkas)(pr, s2)
    return vm(_epilogue)(pr, pre, it1, s2, farkas, ray)


def solve(pr: Problem, iterations: int = ITERATIONS, tol: float | None = None, phase_one: bool = True,
          rolled: bool = False) -> Solution:
    """Solve and certify one scenario's problem (vmap it over a batch; see :func:`solve_batch`).

    ``phase_one=False``: no phase I; phase II from its infeasible start stops at the optimum or at the
    first iterate whose normalised multipliers make a Farkas certificate. Half the compiled program,
    for a caller that needs the optimum and a proven verdict but not the phase-I certificate's reason
    (the bilevel layout search, whose unconverged layouts simply count as infeasible). ``rolled``: the
    float32 KKT factorisation as a loop (:func:`_kkt_factor`).
    """
    return _solve(pr, iterations, tol, phase_one, rolled, lambda f: f, run_lane)


@programs.jit(static_argnames=("iterations", "phase_one", "polish", "rolled", "compact"))
def solve_batch(problems: Problem, iterations: int = ITERATIONS, phase_one: bool = False,
                polish: bool = False, rolled: bool = False, compact: bool = False) -> Solution:
    """:func:`solve` over a batch of problems (leading axis), compiled once per shape and dtype, each loop
    in one (``compact=True``: its stragglers gathered into sub-batches, :func:`run_compacted`; the pipeline's
    certificates run one loop, whose 16,464-row certificate phase compiled in about half the time on a CPU and
    ran as fast, docs/performance.md).

    By default phase II alone (``phase_one=False``: each scenario stopped at its proven optimum or at
    its first Farkas certificate); :func:`certify_rows` solves the few it leaves unconverged again
    with ``phase_one=True``. ``polish`` (float32 problems, ``jax_enable_x64`` on): each scenario's
    float32 iterate continued in float64 for at most :data:`POLISH_ITERATIONS` (:func:`polish`), the
    answer in float64. Every product is in full precision (no TF32 on GPUs:
    :data:`jaxgrasp.numerics.HIGHEST`). ``rolled``: the KKT matrix's LU as a loop
    (:func:`_kkt_factor`), in the iterations and the polish: half the compilation, a slower run.
    """
    return _solve(problems, iterations, None, phase_one, rolled, jax.vmap,
                  functools.partial(run_compacted, compact=compact), polish, compact)


def reason(sol_groups, outside: bool) -> str:
    """The reason of an infeasible scenario, from its certificate's multipliers."""
    if outside:
        return "wrench outside range(G): no contact forces at this layout can produce it"
    names = [GROUPS[i] for i in np.argsort(-np.asarray(sol_groups)) if sol_groups[i] > 0.02]
    names = list(dict.fromkeys(names))
    return "infeasible (certificate loads: " + ", ".join(names or ["friction"]) + ")"
