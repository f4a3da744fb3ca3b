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
:func:`certify_rows` solves the few left unconverged again with phase I first. A scenario converges
once its iterate is primal feasible and its dual bound proves its objective to :data:`GAP_TOL`. The
dtype follows the inputs (float64 needs ``jax_enable_x64``); float32 iterates are polished in float64
(:func:`polish`, a few float64 iterations from each), since where many constraints are active a
float32 point can meet every cone to 1e-5 N yet lie 1e-3 N from the optimum. The method's products
with ``A`` and ``G`` and its KKT solves are a problem's ``operators()`` (:class:`Dense` here; the
robust program's block-arrow form in :mod:`.robust_ipm`).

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

from ..numerics import HIGHEST, lu_rolled, lu_small, lu_solve_rolled, lu_solve_small

ITERATIONS = 40
TOL = {"float64": 1e-9, "float32": 2e-6}  # the residual tolerance (relative to the data's scale)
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


# ---------------------------------------------------------------- cone algebra (l nonneg, c cones of Q³)

def _jdot(u, v):
    """Jordan product u ∘ v per cone: (u₀v₀ + u₁ᵀv₁, u₀v₁ + v₀u₁)."""
    return jnp.concatenate([jnp.sum(u * v, -1, keepdims=True), u[..., :1] * v[..., 1:] + v[..., :1] * u[..., 1:]], -1)


def _jdiv(lam, r):
    """x with lam ∘ x = r per cone."""
    l0, l1 = lam[..., 0], lam[..., 1:]
    det = l0**2 - jnp.sum(l1**2, -1)
    x0 = (l0 * r[..., 0] - jnp.sum(l1 * r[..., 1:], -1)) / det
    x1 = (r[..., 1:] - x0[..., None] * l1) / l0[..., None]
    return jnp.concatenate([x0[..., None], x1], -1)


def _det(u):
    return u[..., 0] ** 2 - jnp.sum(u[..., 1:] ** 2, -1)


def _mv(A, x):
    """``A x`` over the trailing axes: ``A (..., m, n)``, ``x (..., n)``, in full precision (no TF32)."""
    return jnp.einsum("...mn,...n->...m", A, x, precision=HIGHEST)


def _mtv(A, y):
    """``Aᵀ y`` for ``A (m, n)``, ``y (m,)``; summed over the cones for ``A (c, 3, n)``, ``y (c, 3)``."""
    return jnp.einsum("...n,...->n", A, y, precision=HIGHEST)


def _mm(A, B):
    return jnp.matmul(A, B, precision=HIGHEST)


def _vdot(a, b):
    return jnp.sum(a * b)


_J = (1.0, -1.0, -1.0)  # the cone's reflection diag(1, −1, −1)


def _nt(s, z):
    """Nesterov–Todd scaling per cone: ``W`` (c, 3, 3) symmetric with ``W z = W⁻¹ s = λ``."""
    ds, dz = jnp.sqrt(_det(s)), jnp.sqrt(_det(z))
    sb, zb = s / ds[..., None], z / dz[..., None]
    gamma = jnp.sqrt((1.0 + jnp.sum(sb * zb, -1)) / 2.0)
    j = jnp.array(_J, s.dtype)
    J = jnp.diag(j)
    wb = (sb + zb * j) / (2.0 * gamma[..., None])  # the NT point w, normalised to det w̄ = 1
    v = wb.at[..., 0].add(1.0) / jnp.sqrt(2.0 * (wb[..., 0] + 1.0))[..., None]  # v = w̄^{1/2}
    eta = jnp.sqrt(ds / dz)
    W = eta[..., None, None] * (2.0 * v[..., :, None] * v[..., None, :] - J)
    Winv = (2.0 * (v * j)[..., :, None] * (v * j)[..., None, :] - J) / eta[..., None, None]
    return W, Winv


def _max_step(u, du):
    """Largest α ≤ 1 keeping u + α du inside (nonneg: (l,), cones: (c, 3)), u strictly inside."""
    big = jnp.asarray(1e30, u.dtype)
    if u.ndim == 1:
        return jnp.min(jnp.where(du < 0, -u / jnp.where(du < 0, du, -1.0), big), initial=big)
    a = _det(du)
    b = 2.0 * (u[..., 0] * du[..., 0] - jnp.sum(u[..., 1:] * du[..., 1:], -1))
    c = _det(u)
    disc = b * b - 4.0 * a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    # The first positive root of a α² + b α + c (c > 0): it exists when a < 0, or a ≥ 0 with b < 0 and disc ≥ 0.
    q = -0.5 * (b + jnp.sign(b + (b == 0)) * sq)  # stable roots q / a and c / q
    r1 = jnp.where(a != 0, q / jnp.where(a != 0, a, 1.0), big)
    r2 = jnp.where(q != 0, c / jnp.where(q != 0, q, 1.0), big)
    roots = jnp.stack([r1, r2], -1)
    pos = jnp.where(roots > 0, roots, big)
    first = jnp.min(pos, -1)
    has = (a < 0) | ((b < 0) & (disc >= 0))
    lin = jnp.where(du[..., 0] < 0, -u[..., 0] / jnp.where(du[..., 0] < 0, du[..., 0], -1.0), big)
    return jnp.min(jnp.minimum(jnp.where(has, first, big), lin), initial=big)


def _shift_into(u_l, u_q):
    """Move (u_l, u_q) into the cone interior by a multiple of the identity e (as CVXOPT's initial point)."""
    worst = jnp.minimum(jnp.min(u_l, initial=jnp.inf), jnp.min(u_q[..., 0] - jnp.linalg.norm(u_q[..., 1:], axis=-1),
                                                               initial=jnp.inf))
    t = jnp.where(worst < 1e-3, 1.0 - worst, 0.0)
    return u_l + t, u_q.at[..., 0].add(t)


# ---------------------------------------------------------------- the interior point

class _State(NamedTuple):
    x: jnp.ndarray
    y: jnp.ndarray
    s_l: jnp.ndarray
    s_q: jnp.ndarray
    z_l: jnp.ndarray
    z_q: jnp.ndarray
    done: jnp.ndarray
    it: jnp.ndarray


def _kkt_factor(Pd, G, A_l, A_q, wl, Wq_inv, rolled: bool = False):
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
        At = jnp.concatenate([At_l, _mm(Wq_inv, A_q).reshape(-1, n)])
        H = jnp.diag(Pd + 1e-13) + _mm(At.T, At)
        K = jnp.block([[H, G.T], [G, -1e-13 * jnp.eye(p, dtype=Pd.dtype)]])
        return At, (rolled,) + (lu_rolled(K) if rolled else lu_small(K))
    Aq_c, Aq_g = _cone_blocks(A_q)
    k = Aq_c.shape[0] // 2
    nf = 3 * k
    At_c, At_g = _mm(Wq_inv, Aq_c), _mm(Wq_inv, Aq_g)  # the cones' scaled rows, compact
    # Only H's contact blocks, their couplings to the variables after the forces and that corner.
    Af, Ag = At_l[:, :nf].reshape(-1, k, 3), At_l[:, nf:]
    es = functools.partial(jnp.einsum, precision=HIGHEST)
    blocks = es("rki,rkj->kij", Af, Af) + es("cmi,cmj->cij", At_c, At_c).reshape(2, k, 3, 3).sum(0) + \
        (Pd[:nf] + 1e-13).reshape(k, 3)[..., None] * jnp.eye(3, dtype=Pd.dtype)  # (k, 3, 3)
    H_fg = (es("rki,rg->kig", Af, Ag) + es("cmi,cmg->cig", At_c, At_g).reshape(2, k, 3, -1).sum(0)).reshape(nf, n - nf)
    H_gg = jnp.diag(Pd[nf:] + 1e-13) + _mm(Ag.T, Ag) + es("cmg,cmh->gh", At_g, At_g)
    C = jnp.concatenate([H_fg, G[:, :nf].T], 1)  # (3k, m) couplings to the global unknowns
    m = C.shape[1]
    D = jnp.block([[H_gg, G[:, nf:].T], [G[:, nf:], -1e-13 * jnp.eye(p, dtype=Pd.dtype)]])
    blu = lu_small(blocks)
    HiC = lu_solve_small(*blu, C.reshape(k, 3, m)).reshape(nf, m)
    return (At_l, At_c, At_g), (blu, C, HiC, lu_small(D - _mm(C.T, HiC)))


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
    return jnp.einsum("cmi,ci->cm", Aq_c, jnp.concatenate([xf, xf]), precision=HIGHEST) + _mv(Aq_g, x[3 * k:])


def _cone_mtv(Aq_c, Aq_g, z):
    """``A_qᵀ z`` (summed over the cones) from :func:`_cone_blocks`'s compact form."""
    k = Aq_c.shape[0] // 2
    f = jnp.einsum("cmi,cm->ci", Aq_c, z, precision=HIGHEST).reshape(2, k * 3).sum(0)
    return jnp.concatenate([f, jnp.einsum("cmg,cm->g", Aq_g, z, precision=HIGHEST)])


def _reduced_solve(pr: Problem, fact, r, r2):
    """``[[H, Gᵀ], [G, 0]] (dx, dy) = (r, r2)`` from :func:`_kkt_factor`'s factors."""
    n = pr.P.shape[0]
    if len(fact) == 3:  # the whole matrix
        rolled, LU, perm = fact
        sol = (lu_solve_rolled if rolled else lu_solve_small)(LU, perm, jnp.concatenate([r, r2]))
        return sol[:n], sol[n:]
    blu, C, HiC, slu = fact  # contact blocks and the Schur complement
    nf = HiC.shape[0]
    a = lu_solve_small(*blu, r[:nf].reshape(-1, 3)).reshape(nf)  # H_ff⁻¹ r_f
    u = lu_solve_small(*slu, jnp.concatenate([r[nf:], r2]) - _mtv(C, a))
    return jnp.concatenate([a - _mv(HiC, u), u[: n - nf]]), u[n - nf:]


def _kkt_solve(ops, fact, wl, Wq_inv, rx, ry, rs_l, rs_q, passes: int):
    """One Newton direction from ``ops.factor``'s factors, with ``passes`` of iterative refinement
    against the full, unreduced system (in ``dx, dy, dz̃ = W dz``), whose products are ``ops``'s
    (any structure)."""
    nl = wl.shape[0]
    P = ops.pr.P
    scaled, scaled_t = ops.scaled(fact, wl, Wq_inv)
    b3 = -jnp.concatenate([rs_l / wl, _mv(Wq_inv, rs_q).reshape(-1)])

    def reduced(r1, r2, r3):  # dz̃ = Ã dx − r3 eliminated: H dx + Gᵀ dy = r1 + Ãᵀ r3, G dx = r2
        dx, dy = ops.reduced(fact, r1 + scaled_t(r3), r2)
        return dx, dy, scaled(dx) - r3

    dx, dy, dzt = reduced(rx, ry, b3)
    for _ in range(passes):
        e1 = rx - (P * dx + ops.GT(dy) + scaled_t(dzt))
        e2 = ry - ops.G(dx)
        e3 = b3 - (scaled(dx) - dzt)
        cx, cy, cz = reduced(e1, e2, e3)
        dx, dy, dzt = dx + cx, dy + cy, dzt + cz
    dz_l = dzt[:nl] / wl
    dz_q = _mv(Wq_inv, dzt[nl:].reshape(-1, 3))
    return dx, dy, dz_l, dz_q


def scaled_rows(ops, wl, Wq_inv):
    """``(Ã dx, Ãᵀ r)`` with ``Ã = (A_l / w_l; W⁻¹ A_q)`` from ``ops``'s products (W⁻¹ is symmetric)."""
    nl = wl.shape[0]

    def scaled(dx):
        al, aq = ops.A(dx)
        return jnp.concatenate([al / wl, _mv(Wq_inv, aq).reshape(-1)])

    def scaled_t(r):
        return ops.AT(r[:nl] / wl, _mv(Wq_inv, r[nl:].reshape(-1, 3)))

    return scaled, scaled_t


class Dense:
    """A :class:`Problem`'s products and KKT solves: dense ``A`` and ``G``, the force block by contacts."""

    refinement = REFINEMENT

    def __init__(self, pr: Problem, rolled: bool = False):
        self.pr, self.rolled = pr, rolled
        self.cones = _cone_blocks(pr.A_q)

    def A(self, x):
        return _mv(self.pr.A_l, x), _cone_mv(*self.cones, x)

    def AT(self, z_l, z_q):
        return _mtv(self.pr.A_l, z_l) + _cone_mtv(*self.cones, z_q)

    def G(self, x):
        return _mv(self.pr.G, x)

    def GT(self, y):
        return _mtv(self.pr.G, y)

    def factor(self, wl, Wq_inv):
        pr = self.pr
        return _kkt_factor(pr.P, pr.G, pr.A_l, pr.A_q, wl, Wq_inv, self.rolled)

    def scaled(self, fact, wl, Wq_inv):
        """``(Ã dx, Ãᵀ r)`` with ``Ã = (A_l / w_l; W⁻¹ A_q)``, from the factorisation's ``Ã`` (dense in
        float32, the cones compact in float64)."""
        if not isinstance(fact[0], tuple):
            At = fact[0]
            return (lambda dx: _mv(At, dx)), (lambda r: _mtv(At, r))
        At_l, At_c, At_g = fact[0]
        nl = At_l.shape[0]
        return (lambda dx: jnp.concatenate([_mv(At_l, dx), _cone_mv(At_c, At_g, dx).reshape(-1)]),
                lambda r: _mtv(At_l, r[:nl]) + _cone_mtv(At_c, At_g, r[nl:].reshape(-1, 3)))

    def reduced(self, fact, r, r2):
        return _reduced_solve(self.pr, fact[1], r, r2)


def _least_norm(G, w, rolled: bool = False):
    """``x = G⁺ w`` for ``G (p, n)``, p ≤ n, by iterated Tikhonov on ``G Gᵀ`` (no LAPACK call).

    Each pass shrinks the error of the part of ``w`` in range(G) by ``ε / (σ² + ε)``; the part
    outside range(G) stays in the residual ``w − G x``, which is what the range test reads.
    """
    GGt = _mm(G, G.T)
    eps = (1e-12 if G.dtype == jnp.float64 else 1e-7) * jnp.trace(GGt) / G.shape[0]
    A = GGt + eps * jnp.eye(G.shape[0], dtype=G.dtype)
    lu, lu_solve = (lu_rolled, lu_solve_rolled) if rolled else (lu_small, lu_solve_small)
    fact = lu(A)
    x = jnp.zeros(G.shape[1], G.dtype)
    for _ in range(3):
        x = x + _mtv(G, lu_solve(*fact, w - _mv(G, x)))
    return x


def _start(pr: Problem, x0: jnp.ndarray, skip=False) -> _State:
    """The interior point's first iterate from ``x0`` (for a :class:`Problem`, ``G⁺ w``; slacks shifted
    into the cones); ``skip``: frozen from the start (no iteration)."""
    al, aq = pr.operators().A(x0)
    s_l, s_q = _shift_into(pr.h_l - al, pr.h_q - aq)
    z_l, z_q = jnp.ones_like(s_l), jnp.zeros_like(s_q).at[..., 0].set(1.0)
    return _State(x0, jnp.zeros(pr.w.shape[0], pr.w.dtype), s_l, s_q, z_l, z_q, jnp.asarray(skip), jnp.array(0))


def _stepper(pr: Problem, c: jnp.ndarray, tol: float, early=None, rolled: bool = False, proven: bool = False,
             farkas_margin=None):
    """One predictor-corrector iteration ``state -> state`` for min ½ xᵀPx + cᵀx s.t. Gx = w, h − Ax ∈ K
    (one scenario; finished states are frozen, and so are states whose step is not finite).

    A state converges when its residuals and complementarity are within ``tol``; with ``proven``,
    when its primal residuals are within ``tol`` and its objective within :data:`GAP_TOL` of its dual
    bound. It also stops where its normalised
    multipliers' Farkas margin passes ``farkas_margin`` (infeasible), or where ``early(state,
    primal_ok)`` holds (``primal_ok``: the residuals are within tolerance).
    """
    ops = pr.operators(rolled)
    m_deg = pr.h_l.shape[0] + pr.h_q.shape[0]
    scale_p = 1.0 + jnp.max(jnp.abs(pr.w)) + jnp.max(jnp.abs(pr.h_l), initial=0.0)
    scale_d = 1.0 + jnp.max(jnp.abs(c)) + jnp.max(pr.P)

    def residuals(st):
        rd = pr.P * st.x + c + ops.GT(st.y) + ops.AT(st.z_l, st.z_q)
        rp = ops.G(st.x) - pr.w
        al, aq = ops.A(st.x)
        return rd, rp, st.s_l + al - pr.h_l, st.s_q + aq - pr.h_q

    def step(st):
        rd, rp, rl, rq = residuals(st)
        gap = (_vdot(st.s_l, st.z_l) + _vdot(st.s_q, st.z_q)) / m_deg
        Wq, Wq_inv = _nt(st.s_q, st.z_q)
        lam_l = jnp.sqrt(st.s_l * st.z_l)
        lam_q = _mv(Wq, st.z_q)

        wl = jnp.sqrt(st.s_l / st.z_l)
        fact = ops.factor(wl, Wq_inv)

        passes = ops.refinement["float64" if pr.w.dtype == jnp.float64 else "float32"]

        def direction(cl, cq, refine):
            # λ ∘ (W⁻¹ ds + W dz) = c, so with u = λ \ c: ds = W (u − W dz), and A dx + ds = −r_s gives
            # dz = W⁻² (A dx + r_s + W u); the KKT system then reads (P + Aᵀ W⁻² A) dx + Gᵀ dy = −r_d − Aᵀ W⁻² (r_s + W u).
            ul = cl / lam_l
            uq = _jdiv(lam_q, cq)
            rs_l = rl + wl * ul
            rs_q = rq + _mv(Wq, uq)
            dx, dy, dz_l, dz_q = _kkt_solve(ops, fact, wl, Wq_inv, -rd, -rp, rs_l, rs_q, refine)
            # ds from the linearised constraint A dx + ds = −r_s rather than from W (u − W dz): where a
            # cone's s and z both reach its boundary, W's entries grow without bound and the latter
            # loses the primal residual (from 1e-8 to order 1 within four steps: tests/test_ipm.py's example).
            al, aq = ops.A(dx)
            ds_l, ds_q = -rl - al, -rq - aq
            return dx, dy, ds_l, ds_q, dz_l, dz_q

        # Predictor (affine scaling), then the combined step with Mehrotra's correction.
        a_dir = direction(-lam_l * lam_l, -_jdot(lam_q, lam_q), passes[0])
        alpha_a = jnp.minimum(1.0, jnp.minimum(
            jnp.minimum(_max_step(st.s_l, a_dir[2]), _max_step(st.s_q, a_dir[3])),
            jnp.minimum(_max_step(st.z_l, a_dir[4]), _max_step(st.z_q, a_dir[5]))))
        sigma = (1.0 - alpha_a) ** 3
        corr_l = a_dir[2] * a_dir[4]  # (W⁻¹ ds) ∘ (W dz) for the nonnegative rows
        corr_q = _jdot(_mv(Wq_inv, a_dir[3]), _mv(Wq, a_dir[5]))
        e_q = jnp.zeros_like(lam_q).at[..., 0].set(1.0)
        d = direction(-lam_l * lam_l - corr_l + sigma * gap, -_jdot(lam_q, lam_q) - corr_q + sigma * gap * e_q,
                      passes[1])
        alpha = jnp.minimum(1.0, 0.99 * jnp.minimum(
            jnp.minimum(_max_step(st.s_l, d[2]), _max_step(st.s_q, d[3])),
            jnp.minimum(_max_step(st.z_l, d[4]), _max_step(st.z_q, d[5]))))
        new = _State(st.x + alpha * d[0], st.y + alpha * d[1], st.s_l + alpha * d[2], st.s_q + alpha * d[3],
                     st.z_l + alpha * d[4], st.z_q + alpha * d[5], st.done, st.it + 1)
        rd, rp, rl, rq = residuals(new)
        gap_n = _vdot(new.s_l, new.z_l) + _vdot(new.s_q, new.z_q)
        pres = jnp.maximum(jnp.max(jnp.abs(rp)), jnp.maximum(jnp.max(jnp.abs(rl), initial=0.0), jnp.max(jnp.abs(rq))))
        conv = (pres <= tol * scale_p) & (jnp.max(jnp.abs(rd)) <= tol * scale_d) & (gap_n <= tol * scale_p * scale_d)
        if proven or farkas_margin is not None:  # the dual bound and the Farkas margin from one product
            bound, farkas = certificates(pr, new)
            if proven:  # converged once a primal-feasible iterate's objective is proven by the dual bound,
                # which holds whatever the dual residual (near the optimum the Newton systems' conditioning
                # makes the dual residual and complementarity stall before their tolerance)
                conv = (pres <= tol * scale_p) & proves(0.5 * jnp.sum(pr.P * new.x * new.x) + _vdot(c, new.x),
                                                         bound, pr.w.dtype)
            if farkas_margin is not None:
                conv = conv | (farkas > farkas_margin)
        if early is not None:
            conv = conv | early(new, pres <= tol * scale_p)
        ok = jnp.all(jnp.isfinite(new.x)) & jnp.all(jnp.isfinite(new.z_q)) & jnp.all(jnp.isfinite(new.z_l))
        keep = st.done | ~ok
        out = jax.tree.map(lambda a, b: jnp.where(keep, a, b), st, new)
        return out._replace(done=st.done | conv | ~ok, it=jnp.where(keep, st.it, new.it))

    return step


def _box_min(Pd, cvec, lo, hi):
    """min over lo ≤ x ≤ hi of Σ ½ P_j x_j² + c_j x_j (separable, closed form)."""
    safe = jnp.where(Pd > 0, Pd, 1.0)
    xq = jnp.clip(-cvec / safe, lo, hi)
    xl = jnp.where(cvec >= 0, lo, hi)
    xs = jnp.where(Pd > 0, xq, xl)
    return jnp.sum(0.5 * Pd * xs**2 + cvec * xs)


def _project_dual(z_l, z_q):
    """The nearest point of K* (= K): nonneg rows clipped, cones shrunk onto their boundary when outside."""
    z_l = jnp.maximum(z_l, 0.0)
    nrm = jnp.linalg.norm(z_q[..., 1:], axis=-1)
    t = z_q[..., 0]
    inside = nrm <= t
    below = nrm <= -t
    a = (t + nrm) / 2.0
    proj = jnp.concatenate([a[..., None], a[..., None] * z_q[..., 1:] / jnp.where(nrm > 0, nrm, 1.0)[..., None]], -1)
    z_q = jnp.where(inside[..., None], z_q, jnp.where(below[..., None], 0.0, proj))
    return z_l, z_q


def _lagrangian_bound(pr: Problem, y, z_l, z_q, quadratic: bool):
    """min over the box B of  [½xᵀPx + cᵀx] + yᵀ(Gx − w) + zᵀ(Ax − h), with z projected into K*."""
    z_l, z_q = _project_dual(z_l, z_q)
    ops = pr.operators()
    cvec = ops.GT(y) + ops.AT(z_l, z_q) + (pr.c if quadratic else 0.0)
    const = -_vdot(pr.w, y) - _vdot(pr.h_l, z_l) - _vdot(pr.h_q, z_q)
    Pd = pr.P if quadratic else jnp.zeros_like(pr.P)
    return _box_min(Pd, cvec, pr.lo, pr.hi) + const, (z_l, z_q)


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


# Relative: an optimum counts as proven within this of its bound. Float32's is half its goal of 1e-4
# against Clarabel, since a float32 primal point's Ψ also moves with its cone violations (about 1e-5 N).
GAP_TOL = {"float64": 1e-6, "float32": 5e-5}
GAP_FLOOR = {"float64": 1.0, "float32": 1e-3}  # N²: ... and within GAP_TOL × GAP_FLOOR absolute below it


def proves(psi, bound, dt):
    """The dual bound proves ``psi`` optimal to :data:`GAP_TOL` (relative, and absolute below
    :data:`GAP_FLOOR`), from both sides: a bound above ``psi`` by more says the primal point is not
    feasible enough to stand for the optimum. A batch member frozen before convergence (a non-finite
    step) fails this and is reported unconverged."""
    key = "float64" if dt == jnp.float64 else "float32"
    return jnp.abs(psi - bound) <= GAP_TOL[key] * jnp.maximum(GAP_FLOOR[key], jnp.abs(psi))


def _size(st):
    size = jnp.sum(jnp.abs(st.y)) + jnp.sum(jnp.abs(st.z_l)) + jnp.sum(jnp.abs(st.z_q[..., 0]))
    return jnp.maximum(size, jnp.finfo(st.y.dtype).tiny)


def certificates(pr, st):
    """``(bound, farkas)`` of an iterate from one product with its multipliers: the box-Lagrangian
    bound on the objective (:func:`_lagrangian_bound`) and the Farkas margin of the multipliers
    normalised to unit size (:func:`_normalised_farkas`; the margin is positively homogeneous)."""
    z_l, z_q = _project_dual(st.z_l, st.z_q)
    ops = pr.operators()
    g = ops.GT(st.y) + ops.AT(z_l, z_q)
    const = -_vdot(pr.w, st.y) - _vdot(pr.h_l, z_l) - _vdot(pr.h_q, z_q)
    bound = _box_min(pr.P, g + pr.c, pr.lo, pr.hi) + const
    return bound, (_box_min(jnp.zeros_like(pr.P), g, pr.lo, pr.hi) + const) / _size(st)


def _normalised_farkas(pr, st):
    """The Farkas margin of an iterate's multipliers scaled to unit size (positively homogeneous, so any
    positive value proves infeasibility; the scale makes it comparable with a tolerance), and the ray
    ``(y, z_l, z_q)`` (z projected into K*)."""
    size = _size(st)
    margin, z = _lagrangian_bound(pr, st.y / size, st.z_l / size, st.z_q / size, quadratic=False)
    return margin, (st.y / size,) + z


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
    y_ray = pr.w - _mv(pr.G, x_ls)
    range_res = jnp.linalg.norm(y_ray)
    c = _mtv(pr.G, y_ray)
    ray_margin = jnp.dot(y_ray, pr.w) - jnp.sum(jnp.maximum(c * pr.lo, c * pr.hi))
    margin_tol = tol * (1.0 + jnp.max(jnp.abs(pr.w)) + jnp.max(jnp.abs(pr.h_l), initial=0.0))
    outside = (range_res > (1e-6 if dt == jnp.float64 else 1e-4) * (1.0 + jnp.linalg.norm(pr.w))) & (ray_margin > margin_tol)
    return _Pre(x_ls, -y_ray, outside, range_res, ray_margin, margin_tol)


def _phase_one_farkas(pr: Problem, st):
    """The Farkas margin of a phase-I iterate's multipliers for the original problem, and the ray."""
    margin, z = _lagrangian_bound(pr, st.y, st.z_l[:-1], st.z_q, quadratic=False)
    return margin, (st.y,) + z


def _phase_one_step(pr: Problem, pre: _Pre, tol: float, rolled: bool):
    """Phase I: min t, with the relaxed cones; t* > 0 proves infeasibility. It stops at the first
    equilibrium-feasible iterate with t < 0 (a strictly feasible force exists: the scenario is
    feasible), or at the first whose multipliers already make a Farkas certificate of the original
    problem (min over B of yᵀ(Gx − w) + zᵀ(Ax − h) > 0 with z ∈ K*: no force can be feasible)."""
    n = pr.G.shape[1]

    def settled(st, primal_ok):
        return (primal_ok & (st.x[n] < 0)) | (_phase_one_farkas(pr, st)[0] > pre.margin_tol)

    return _stepper(_phase_one(pr), jnp.zeros(n + 1, pr.G.dtype).at[n].set(1.0), tol, early=settled, rolled=rolled)


def _phase_two_step(pr: Problem, pre: _Pre, tol: float, rolled: bool, phase_one: bool):
    """Phase II, converged once the dual bound proves the objective; without phase I, also stopped at
    the first iterate whose normalised multipliers make a Farkas certificate."""
    return _stepper(pr, pr.c, tol, rolled=rolled, proven=True, farkas_margin=None if phase_one else pre.margin_tol)


def primal_standing(pr, x):
    """``(objective, residual, violation, accurate)`` of a primal point of a problem of any structure:
    ``‖G x − w‖∞``, the largest violation of a cone or bound, and whether both are within the accuracy
    an optimum is reported at (float32 resolves forces of ~10 N to about 1e-6 N)."""
    ops = pr.operators()
    al, aq = ops.A(x)
    psi = 0.5 * jnp.sum(pr.P * x * x) + _vdot(pr.c, x)
    res = jnp.max(jnp.abs(ops.G(x) - pr.w))
    sl, sq = pr.h_l - al, pr.h_q - aq
    viol = jnp.maximum(jnp.max(-sl, initial=0.0), jnp.max(jnp.linalg.norm(sq[..., 1:], axis=-1) - sq[..., 0]))
    acc = 1e-5 if x.dtype == jnp.float64 else 1e-4
    accurate = (res <= acc * (1 + jnp.max(jnp.abs(pr.w)))) & (viol <= acc * (1 + jnp.max(jnp.abs(pr.hi))))
    return psi, res, viol, accurate


def _epilogue(pr: Problem, pre: _Pre, it1, s2, farkas, ray) -> Solution:
    dt = pr.G.dtype
    k = pr.G.shape[1] // 3
    fy, fz_l, fz_q = ray
    infeasible = pre.outside | (farkas > pre.margin_tol)
    bound, (dz_l, dz_q) = _lagrangian_bound(pr, s2.y, s2.z_l, s2.z_q, quadratic=True)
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
           polished: bool = False) -> Solution:
    """The two phases on one scenario (``vm`` the identity, ``run`` :func:`_run_lane`) or on a batch
    (``vm = jax.vmap``, ``run`` :func:`_run_compacted`): one program for both. ``polished``: phase II's
    float32 iterates continued in float64 (:func:`polish`); the answer is float64's."""
    dt = pr.G.dtype
    tol = TOL[str(jnp.dtype(dt))] if tol is None else tol
    pre = vm(lambda p: _prelude(p, tol, rolled))(pr)
    if phase_one:
        st0 = vm(lambda p, q: _start(_phase_one(p), jnp.append(q.x_ls, 0.0), q.outside))(pr, pre)
        s1 = run((pr, pre), lambda lane: _phase_one_step(*lane, tol, rolled), st0, iterations)
        farkas, ray = vm(_phase_one_farkas)(pr, s1)
        skip = pre.outside | (farkas > pre.margin_tol)
        it1 = s1.it
    else:
        skip, it1 = pre.outside, jnp.zeros_like(pre.outside, dtype=jnp.int32)
    st0 = vm(_start)(pr, pre.x_ls, skip)
    s2 = run((pr, pre), lambda lane: _phase_two_step(*lane, tol, rolled, phase_one), st0, iterations)
    if polished:  # a batch only (solve_batch)
        if phase_one:
            raise ValueError("polish: phase II alone")
        it1, pr = s2.it, to_float64(pr)
        pre = vm(lambda p: _prelude(p, TOL["float64"], rolled))(pr)
        s2 = polish(pr, s2, pre.margin_tol, pre.outside)
    if not phase_one:
        farkas, ray = vm(_normalised_farkas)(pr, s2)
    return vm(_epilogue)(pr, pre, it1, s2, farkas, ray)


def _run_lane(lane, make_step, st, iterations):
    """Iterate one scenario until it converges (vmapped, the stop is batch-wide)."""
    return jax.lax.while_loop(lambda s: ~s.done & (s.it < iterations), make_step(lane), st)


COMPACT_AFTER = 2  # iterations the whole batch takes before the unfinished scenarios are gathered
COMPACT_SHARE = 16  # ... into a sub-batch of 1/COMPACT_SHARE of the batch (at least 8 scenarios),
COMPACT_ROUND = 2  # ... iterated this many times before the next gathering


def _run_compacted(lane, make_step, st, iterations):
    """Iterate a batch: :data:`COMPACT_AFTER` iterations of every scenario, then rounds, until none is
    left running, in which the first ``M = B / COMPACT_SHARE`` scenarios still running are gathered and
    take :data:`COMPACT_ROUND` iterations, so finished scenarios drop out of the work within two
    iterations and a straggler does not step the whole batch. In the compiled program; the
    iterates of :func:`_run_lane` up to rounding (each scenario's iteration depends on itself alone)."""
    running = lambda s: ~s.done & (s.it < iterations)  # noqa: E731
    step = jax.vmap(lambda ln, s: make_step(ln)(s))

    def vstep(ln, s):  # as a vmapped while_loop does: a scenario past its last iteration is left as it is
        new = step(ln, s)
        go = running(s)
        return jax.tree.map(lambda a, b: jnp.where(go.reshape(go.shape + (1,) * (a.ndim - 1)), a, b), new, s)

    B = st.done.shape[0]
    M = max(min(B, 8), B // COMPACT_SHARE)

    def first(carry):
        s, i = carry
        return vstep(lane, s), i + 1

    st, _ = jax.lax.while_loop(lambda c: jnp.any(running(c[0])) & (c[1] < COMPACT_AFTER), first, (st, 0))
    if M >= B:
        return jax.lax.while_loop(lambda s: jnp.any(running(s)), lambda s: vstep(lane, s), st)

    def round_(s):
        idx = jnp.argsort(~running(s), stable=True)[:M]  # the running ones first
        take = lambda a: a[idx]  # noqa: E731
        sub_lane = jax.tree.map(take, lane)
        sub = jax.lax.while_loop(lambda c: jnp.any(running(c[0])) & (c[1] < COMPACT_ROUND),
                                 lambda c: (vstep(sub_lane, c[0]), c[1] + 1), (jax.tree.map(take, s), 0))[0]
        return jax.tree.map(lambda a, b: a.at[idx].set(b), s, sub)

    return jax.lax.while_loop(lambda s: jnp.any(running(s)), round_, st)


def _phase_two(problems, st0, farkas_margin, iterations: int, tol: float):
    return _run_compacted((problems, farkas_margin),
                          lambda lane: _stepper(lane[0], lane[0].c, tol, proven=True, farkas_margin=lane[1]), st0,
                          iterations)


def iterate(problems, x0, farkas_margin, iterations: int, tol: float | None = None) -> _State:
    """Phase II of a batch of problems of any structure (each with its ``operators()``; the leading axis
    is the batch) from ``x0``: each scenario stops once its iterate is primal feasible and proven by
    its dual bound, or once its normalised Farkas margin passes ``farkas_margin``; the stragglers
    compacted (:func:`_run_compacted`). Returns the final states (``x, y, s, z, done, it``); their
    :func:`certificates` and :func:`proves` make the verdicts. Call it inside ``jit``."""
    tol = TOL[str(jnp.dtype(problems.w.dtype))] if tol is None else tol
    return _phase_two(problems, jax.vmap(_start)(problems, x0), farkas_margin, iterations, tol)


# The float64 polish of float32 iterates: at most this many float64 iterations (on the first 1,024
# scenarios of benchmarks/ipm_certificates.py, 1.2 on average with 3 contacts, 1.8 with 5, 5 at most) ...
POLISH_ITERATIONS = 10
# ... from each cone's s and z pulled inside to det(u) ≥ (POLISH_INSET u₀)², since a float32 point at a
# cone's boundary can lie just outside it in exact arithmetic (the Nesterov–Todd scaling needs det > 0).
POLISH_INSET = 1e-3


def to_float64(tree):
    """A problem or state with its floating arrays in float64 (needs ``jax_enable_x64``)."""
    return jax.tree.map(lambda a: a.astype(jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def _inset(u_q):
    n1 = jnp.linalg.norm(u_q[..., 1:], axis=-1)
    return u_q.at[..., 0].set(jnp.maximum(u_q[..., 0], jnp.sqrt(n1 * n1 + (POLISH_INSET * u_q[..., 0]) ** 2)))


def polish_start(st: _State, skip) -> _State:
    """A float32 iterate (one scenario) as the start of float64 iterations: cast, each cone's slack and
    multiplier pulled strictly inside (:data:`POLISH_INSET`), its counter reset; ``skip``: frozen."""
    st = to_float64(st)
    return st._replace(s_q=_inset(st.s_q), z_q=_inset(st.z_q), done=jnp.asarray(skip), it=jnp.zeros_like(st.it))


def polish(problems, st, farkas_margin, skip, iterations: int = POLISH_ITERATIONS) -> _State:
    """Phase II of a batch of float64 problems of any structure from their float32 iterates ``st``
    (:func:`iterate`'s, converged or not): the verdicts and optima of float64 at a fraction of its
    iterations. Needs ``jax_enable_x64``; call it inside ``jit``."""
    if st.x.dtype != jnp.float32 or not jax.config.jax_enable_x64:
        raise ValueError("polish: float32 iterates, and jax_enable_x64 on")
    st0 = jax.vmap(polish_start)(st, skip)
    return _phase_two(problems, st0, farkas_margin, iterations, TOL["float64"])



def solve(pr: Problem, iterations: int = ITERATIONS, tol: float | None = None, phase_one: bool = True,
          rolled: bool = False) -> Solution:
    """Solve and certify one scenario's problem (vmap it over a batch; see :func:`solve_batch`).

    ``phase_one=False``: no phase I; phase II from its infeasible start stops at the optimum or at the
    first iterate whose normalised multipliers make a Farkas certificate. Half the compiled program,
    for a caller that needs the optimum and a proven verdict but not the phase-I certificate's reason
    (the bilevel layout search, whose unconverged layouts simply count as infeasible). ``rolled``: the
    float32 KKT factorisation as a loop (:func:`_kkt_factor`).
    """
    return _solve(pr, iterations, tol, phase_one, rolled, lambda f: f, _run_lane)


@functools.partial(jax.jit, static_argnames=("iterations", "phase_one", "polish"))
def solve_batch(problems: Problem, iterations: int = ITERATIONS, phase_one: bool = False,
                polish: bool = False) -> Solution:
    """:func:`solve` over a batch of problems (leading axis), compiled once per shape and dtype, every
    loop's stragglers compacted (:func:`_run_compacted`).

    By default phase II alone (``phase_one=False``: each scenario stopped at its proven optimum or at
    its first Farkas certificate); :func:`certify_rows` solves the few it leaves unconverged again
    with ``phase_one=True``. ``polish`` (float32 problems, ``jax_enable_x64`` on): each scenario's
    float32 iterate continued in float64 for at most :data:`POLISH_ITERATIONS` (:func:`polish`), the
    answer in float64. Every product is in full precision (no TF32 on GPUs:
    :data:`jaxgrasp.numerics.HIGHEST`).
    """
    return _solve(problems, iterations, None, phase_one, False, jax.vmap, _run_compacted, polish)


def reason(sol_groups, outside: bool) -> str:
    """The reason of an infeasible scenario, from its certificate's multipliers."""
    if outside:
        return "wrench outside range(G): no contact forces at this layout can produce it"
    names = [GROUPS[i] for i in np.argsort(-np.asarray(sol_groups)) if sol_groups[i] > 0.02]
    names = list(dict.fromkeys(names))
    return "infeasible (certificate loads: " + ", ".join(names or ["friction"]) + ")"


# ---------------------------------------------------------------- a batch of scenario rows, certified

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


def bucket(n: int) -> int:
    """The batch size ``n`` rows are padded to: a power of two up to 1,024 (at least 8), above it a
    multiple of 1/16 of the power of two above ``n`` (eight sizes an octave, at most 12.5 % padding:
    16,464 rows run as 18,432, not 32,768). Few shapes, few compilations."""
    p = max(8, 1 << (max(n, 1) - 1).bit_length())
    return p if p <= 1024 else -(-n // (p // 16)) * (p // 16)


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
