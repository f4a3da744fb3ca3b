"""The conic engine: a batched primal-dual interior point for any cone program with its own operators.

A problem is ``minimise ½ xᵀ P x + cᵀ x  subject to  G x = w,  s = h − A x ∈ K`` with ``K`` = R₊^l ×
Q³ × … and a box ``B = [lo, hi]`` known to hold every feasible ``x`` (:class:`ConeProgram`). The method
touches ``A`` and ``G`` only through the problem's :class:`Operators` (products, and the factorisation
and solves of the reduced KKT system), so one engine serves the fixed-layout program (:class:`jaxgrasp.
solvers.ipm.Dense`: by contact blocks) and the robust one (:class:`jaxgrasp.solvers.robust_ipm.
RobustOps`: a block arrow).

Here: the cone algebra and Nesterov–Todd scaling; one predictor-corrector iteration (:func:`stepper`,
Mehrotra's correction, as CVXOPT's ``coneqp``, Vandenberghe 2010); the certificates every answer
carries (the box-Lagrangian lower bound :func:`lagrangian_bound`, exact whatever the dual residual,
and the Farkas margin of normalised multipliers :func:`normalised_farkas`) and the test that a bound
proves an objective (:func:`proves`); a primal point's residuals (:func:`primal_standing`); a batch
iterated in one loop or with its stragglers gathered (:func:`run_compacted`, :func:`iterate`) and float32 iterates
polished in float64 (:func:`polish`). All of it jit-compiled and vmapped; no host round trip.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp

from ..numerics import HIGHEST


class Operators(Protocol):
    """What the method needs of a problem's ``A`` and ``G``, whatever their structure.

    ``A(x) -> (A_l x, A_q x)``, ``AT(z_l, z_q) -> A_lᵀ z_l + Σ A_qᵀ z_q``, ``G(x)``, ``GT(y)``;
    ``factor(w_l, W_q⁻¹)``: the scaled reduced KKT system ``[[P + ÃᵀÃ, Gᵀ], [G, 0]]``, ``Ã = (A_l / w_l;
    W⁻¹ A_q)``, factorised once an iteration (any object the two below accept); ``scaled(fact, w_l,
    W_q⁻¹) -> (dx ↦ Ã dx, r ↦ Ãᵀ r)``; ``reduced(fact, r, r2) -> (dx, dy)``, its solve;
    ``refinement``: iterative-refinement passes (predictor, corrector) by dtype name.
    """

    refinement: dict

    def A(self, x): ...

    def AT(self, z_l, z_q): ...

    def G(self, x): ...

    def GT(self, y): ...

    def factor(self, wl, Wq_inv): ...

    def scaled(self, fact, wl, Wq_inv): ...

    def reduced(self, fact, r, r2): ...


class ConeProgram(Protocol):
    """A problem's data as the engine reads it (one scenario; a leading axis for a batch)."""

    P: jnp.ndarray  # (n,) the diagonal of P
    c: jnp.ndarray  # (n,)
    w: jnp.ndarray  # (p,)
    h_l: jnp.ndarray  # (l,)
    h_q: jnp.ndarray  # (q, 3)
    lo: jnp.ndarray  # (n,) the box holding every feasible x
    hi: jnp.ndarray  # (n,)

    def operators(self, rolled: bool = False) -> Operators: ...


ITERATIONS = 40
TOL = {"float64": 1e-9, "float32": 2e-6}  # the residual tolerance (relative to the data's scale)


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


def mv(A, x):
    """``A x`` over the trailing axes: ``A (..., m, n)``, ``x (..., n)``, in full precision (no TF32)."""
    return jnp.einsum("...mn,...n->...m", A, x, precision=HIGHEST)


def mtv(A, y):
    """``Aᵀ y`` for ``A (m, n)``, ``y (m,)``; summed over the cones for ``A (c, 3, n)``, ``y (c, 3)``."""
    return jnp.einsum("...n,...->n", A, y, precision=HIGHEST)


def mm(A, B):
    return jnp.matmul(A, B, precision=HIGHEST)


def vdot(a, b):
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


class State(NamedTuple):
    x: jnp.ndarray
    y: jnp.ndarray
    s_l: jnp.ndarray
    s_q: jnp.ndarray
    z_l: jnp.ndarray
    z_q: jnp.ndarray
    done: jnp.ndarray
    it: jnp.ndarray


def _kkt_solve(ops, fact, wl, Wq_inv, rx, ry, rs_l, rs_q, passes: int):
    """One Newton direction from ``ops.factor``'s factors, with ``passes`` of iterative refinement
    against the full, unreduced system (in ``dx, dy, dz̃ = W dz``), whose products are ``ops``'s
    (any structure)."""
    nl = wl.shape[0]
    P = ops.pr.P
    scaled, scaled_t = ops.scaled(fact, wl, Wq_inv)
    b3 = -jnp.concatenate([rs_l / wl, mv(Wq_inv, rs_q).reshape(-1)])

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
    dz_q = mv(Wq_inv, dzt[nl:].reshape(-1, 3))
    return dx, dy, dz_l, dz_q


def scaled_rows(ops, wl, Wq_inv):
    """``(Ã dx, Ãᵀ r)`` with ``Ã = (A_l / w_l; W⁻¹ A_q)`` from ``ops``'s products (W⁻¹ is symmetric)."""
    nl = wl.shape[0]

    def scaled(dx):
        al, aq = ops.A(dx)
        return jnp.concatenate([al / wl, mv(Wq_inv, aq).reshape(-1)])

    def scaled_t(r):
        return ops.AT(r[:nl] / wl, mv(Wq_inv, r[nl:].reshape(-1, 3)))

    return scaled, scaled_t


def start(pr: ConeProgram, x0: jnp.ndarray, skip=False) -> State:
    """The interior point's first iterate from ``x0`` (for :class:`jaxgrasp.solvers.ipm.Problem`, ``G⁺ w``; slacks shifted
    into the cones); ``skip``: frozen from the start (no iteration)."""
    al, aq = pr.operators().A(x0)
    s_l, s_q = _shift_into(pr.h_l - al, pr.h_q - aq)
    z_l, z_q = jnp.ones_like(s_l), jnp.zeros_like(s_q).at[..., 0].set(1.0)
    return State(x0, jnp.zeros(pr.w.shape[0], pr.w.dtype), s_l, s_q, z_l, z_q, jnp.asarray(skip), jnp.array(0))


def stepper(pr: ConeProgram, c: jnp.ndarray, tol: float, early=None, rolled: bool = False, proven: bool = False,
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
        gap = (vdot(st.s_l, st.z_l) + vdot(st.s_q, st.z_q)) / m_deg
        Wq, Wq_inv = _nt(st.s_q, st.z_q)
        lam_l = jnp.sqrt(st.s_l * st.z_l)
        lam_q = mv(Wq, st.z_q)

        wl = jnp.sqrt(st.s_l / st.z_l)
        fact = ops.factor(wl, Wq_inv)

        passes = ops.refinement["float64" if pr.w.dtype == jnp.float64 else "float32"]

        def direction(cl, cq, refine):
            # λ ∘ (W⁻¹ ds + W dz) = c, so with u = λ \ c: ds = W (u − W dz), and A dx + ds = −r_s gives
            # dz = W⁻² (A dx + r_s + W u); the KKT system then reads (P + Aᵀ W⁻² A) dx + Gᵀ dy = −r_d − Aᵀ W⁻² (r_s + W u).
            ul = cl / lam_l
            uq = _jdiv(lam_q, cq)
            rs_l = rl + wl * ul
            rs_q = rq + mv(Wq, uq)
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
        corr_q = _jdot(mv(Wq_inv, a_dir[3]), mv(Wq, a_dir[5]))
        e_q = jnp.zeros_like(lam_q).at[..., 0].set(1.0)
        d = direction(-lam_l * lam_l - corr_l + sigma * gap, -_jdot(lam_q, lam_q) - corr_q + sigma * gap * e_q,
                      passes[1])
        alpha = jnp.minimum(1.0, 0.99 * jnp.minimum(
            jnp.minimum(_max_step(st.s_l, d[2]), _max_step(st.s_q, d[3])),
            jnp.minimum(_max_step(st.z_l, d[4]), _max_step(st.z_q, d[5]))))
        new = State(st.x + alpha * d[0], st.y + alpha * d[1], st.s_l + alpha * d[2], st.s_q + alpha * d[3],
                     st.z_l + alpha * d[4], st.z_q + alpha * d[5], st.done, st.it + 1)
        rd, rp, rl, rq = residuals(new)
        gap_n = vdot(new.s_l, new.z_l) + vdot(new.s_q, new.z_q)
        pres = jnp.maximum(jnp.max(jnp.abs(rp)), jnp.maximum(jnp.max(jnp.abs(rl), initial=0.0), jnp.max(jnp.abs(rq))))
        conv = (pres <= tol * scale_p) & (jnp.max(jnp.abs(rd)) <= tol * scale_d) & (gap_n <= tol * scale_p * scale_d)
        if proven or farkas_margin is not None:  # the dual bound and the Farkas margin from one product
            bound, farkas = certificates(pr, new)
            if proven:  # converged once a primal-feasible iterate's objective is proven by the dual bound,
                # which holds whatever the dual residual (near the optimum the Newton systems' conditioning
                # makes the dual residual and complementarity stall before their tolerance)
                conv = (pres <= tol * scale_p) & proves(0.5 * jnp.sum(pr.P * new.x * new.x) + vdot(c, new.x),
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


def lagrangian_bound(pr: ConeProgram, y, z_l, z_q, quadratic: bool):
    """min over the box B of  [½xᵀPx + cᵀx] + yᵀ(Gx − w) + zᵀ(Ax − h), with z projected into K*."""
    z_l, z_q = _project_dual(z_l, z_q)
    ops = pr.operators()
    cvec = ops.GT(y) + ops.AT(z_l, z_q) + (pr.c if quadratic else 0.0)
    const = -vdot(pr.w, y) - vdot(pr.h_l, z_l) - vdot(pr.h_q, z_q)
    Pd = pr.P if quadratic else jnp.zeros_like(pr.P)
    return _box_min(Pd, cvec, pr.lo, pr.hi) + const, (z_l, z_q)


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
    bound on the objective (:func:`lagrangian_bound`) and the Farkas margin of the multipliers
    normalised to unit size (:func:`normalised_farkas`; the margin is positively homogeneous)."""
    z_l, z_q = _project_dual(st.z_l, st.z_q)
    ops = pr.operators()
    g = ops.GT(st.y) + ops.AT(z_l, z_q)
    const = -vdot(pr.w, st.y) - vdot(pr.h_l, z_l) - vdot(pr.h_q, z_q)
    bound = _box_min(pr.P, g + pr.c, pr.lo, pr.hi) + const
    return bound, (_box_min(jnp.zeros_like(pr.P), g, pr.lo, pr.hi) + const) / _size(st)


def normalised_farkas(pr, st):
    """The Farkas margin of an iterate's multipliers scaled to unit size (positively homogeneous, so any
    positive value proves infeasibility; the scale makes it comparable with a tolerance), and the ray
    ``(y, z_l, z_q)`` (z projected into K*)."""
    size = _size(st)
    margin, z = lagrangian_bound(pr, st.y / size, st.z_l / size, st.z_q / size, quadratic=False)
    return margin, (st.y / size,) + z


def primal_standing(pr, x):
    """``(objective, residual, violation, accurate)`` of a primal point of a problem of any structure:
    ``‖G x − w‖∞``, the largest violation of a cone or bound, and whether both are within the accuracy
    an optimum is reported at (float32 resolves forces of ~10 N to about 1e-6 N)."""
    ops = pr.operators()
    al, aq = ops.A(x)
    psi = 0.5 * jnp.sum(pr.P * x * x) + vdot(pr.c, x)
    res = jnp.max(jnp.abs(ops.G(x) - pr.w))
    sl, sq = pr.h_l - al, pr.h_q - aq
    viol = jnp.maximum(jnp.max(-sl, initial=0.0), jnp.max(jnp.linalg.norm(sq[..., 1:], axis=-1) - sq[..., 0]))
    acc = 1e-5 if x.dtype == jnp.float64 else 1e-4
    accurate = (res <= acc * (1 + jnp.max(jnp.abs(pr.w)))) & (viol <= acc * (1 + jnp.max(jnp.abs(pr.hi))))
    return psi, res, viol, accurate


def run_lane(lane, make_step, st, iterations):
    """Iterate one scenario until it converges (vmapped, the stop is batch-wide)."""
    return jax.lax.while_loop(lambda s: ~s.done & (s.it < iterations), make_step(lane), st)


COMPACT_AFTER = 2  # iterations the whole batch takes before the unfinished scenarios are gathered
COMPACT_SHARE = 16  # ... into a sub-batch of 1/COMPACT_SHARE of the batch (at least 8 scenarios),
COMPACT_ROUND = 2  # ... iterated this many times before the next gathering
# A smaller batch iterates in one loop: gathering saves it little, and doubles the program. On a CPU from 64 rows;
# on an accelerator from 1,024 (64 rows of 3 contacts on an H100: one loop compiled in 4.7 s against 8.1 s and ran
# 0.72 ms a row against 1.69 ms; 1,024 rows of 5 contacts on an H200: 1.17 ms against 0.97 ms; docs/performance.md).
COMPACT_MIN = {"cpu": 64}
COMPACT_MIN_ACCELERATOR = 1024


def compact_min(backend: str | None = None) -> int:
    """The least batch whose stragglers :func:`run_compacted` gathers on ``backend`` (this process's by default)."""
    return COMPACT_MIN.get(backend or jax.default_backend(), COMPACT_MIN_ACCELERATOR)


def run_compacted(lane, make_step, st, iterations, compact: bool = False):
    """Iterate a batch in one loop until no scenario is left running (a finished one is left as it is), or with
    ``compact=True``: :data:`COMPACT_AFTER` iterations of every scenario, then rounds, until none is left running,
    in which the first ``M = B / COMPACT_SHARE`` scenarios still running are gathered and take
    :data:`COMPACT_ROUND` iterations, so finished scenarios drop out of the work within two iterations and a
    straggler does not step the whole batch. Gathering puts a second copy of the step into the program (on a
    CPU about twice the compilation; docs/performance.md); a batch of fewer than :func:`compact_min` scenarios
    iterates in one loop either way. In the compiled program; the iterates of :func:`run_lane` up to rounding (each scenario's
    iteration depends on itself alone)."""
    running = lambda s: ~s.done & (s.it < iterations)  # noqa: E731
    step = jax.vmap(lambda ln, s: make_step(ln)(s))

    def vstep(ln, s):  # as a vmapped while_loop does: a scenario past its last iteration is left as it is
        new = step(ln, s)
        go = running(s)
        return jax.tree.map(lambda a, b: jnp.where(go.reshape(go.shape + (1,) * (a.ndim - 1)), a, b), new, s)

    B = st.done.shape[0]
    M = max(min(B, 8), B // COMPACT_SHARE)
    if not compact or M >= B or B < compact_min():  # one loop, one copy of the step in the program
        return jax.lax.while_loop(lambda s: jnp.any(running(s)), lambda s: vstep(lane, s), st)

    def first(carry):
        s, i = carry
        return vstep(lane, s), i + 1

    st, _ = jax.lax.while_loop(lambda c: jnp.any(running(c[0])) & (c[1] < COMPACT_AFTER), first, (st, 0))

    def round_(s):
        idx = jnp.argsort(~running(s), stable=True)[:M]  # the running ones first
        take = lambda a: a[idx]  # noqa: E731
        sub_lane = jax.tree.map(take, lane)
        sub = jax.lax.while_loop(lambda c: jnp.any(running(c[0])) & (c[1] < COMPACT_ROUND),
                                 lambda c: (vstep(sub_lane, c[0]), c[1] + 1), (jax.tree.map(take, s), 0))[0]
        return jax.tree.map(lambda a, b: a.at[idx].set(b), s, sub)

    return jax.lax.while_loop(lambda s: jnp.any(running(s)), round_, st)


def _phase_two(problems, st0, farkas_margin, iterations: int, tol: float, rolled: bool = False,
               compact: bool = False):
    return run_compacted((problems, farkas_margin),
                          lambda lane: stepper(lane[0], lane[0].c, tol, rolled=rolled, proven=True,
                                               farkas_margin=lane[1]), st0, iterations, compact)


def iterate(problems, x0, farkas_margin, iterations: int, tol: float | None = None, rolled: bool = False,
            compact: bool = False) -> State:
    """Phase II of a batch of problems of any structure (each with its ``operators()``; the leading axis
    is the batch) from ``x0``: each scenario stops once its iterate is primal feasible and proven by
    its dual bound, or once its normalised Farkas margin passes ``farkas_margin``; in one loop, or with the
    stragglers gathered (:func:`run_compacted`'s ``compact``). Returns the final states (``x, y, s, z, done, it``); their
    :func:`certificates` and :func:`proves` make the verdicts; ``rolled``: the operators' factorisations
    as loops (``operators(rolled=True)``). Call it inside ``jit``."""
    tol = TOL[str(jnp.dtype(problems.w.dtype))] if tol is None else tol
    return _phase_two(problems, jax.vmap(start)(problems, x0), farkas_margin, iterations, tol, rolled, compact)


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


def polish_start(st: State, skip) -> State:
    """A float32 iterate (one scenario) as the start of float64 iterations: cast, each cone's slack and
    multiplier pulled strictly inside (:data:`POLISH_INSET`), its counter reset; ``skip``: frozen."""
    st = to_float64(st)
    return st._replace(s_q=_inset(st.s_q), z_q=_inset(st.z_q), done=jnp.asarray(skip), it=jnp.zeros_like(st.it))


def polish(problems, st, farkas_margin, skip, iterations: int = POLISH_ITERATIONS, rolled: bool = False,
           compact: bool = False) -> State:
    """Phase II of a batch of float64 problems of any structure from their float32 iterates ``st``
    (:func:`iterate`'s, converged or not): the verdicts and optima of float64 at a fraction of its
    iterations (``rolled``: the operators' factorisations as loops). Needs ``jax_enable_x64``; call it
    inside ``jit``."""
    if st.x.dtype != jnp.float32 or not jax.config.jax_enable_x64:
        raise ValueError("polish: float32 iterates, and jax_enable_x64 on")
    st0 = jax.vmap(polish_start)(st, skip)
    return _phase_two(problems, st0, farkas_margin, iterations, TOL["float64"], rolled, compact)
