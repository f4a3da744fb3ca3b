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
(:func:`scenario_bound`); :func:`scenario_epsilon` gives the ε a sample count and confidence buy.

The program is solved with Clarabel's interior point directly (no modelling layer), in float64;
each plan carries Clarabel's primal and dual objectives and its own primal residuals, so its
optimality is certified by the duality gap, not by comparison with another program.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

DEFAULT_CONFIDENCE = 0.99
DEFAULT_EPSILON = 0.05  # the violation probability the default sample count guarantees


@dataclass(frozen=True)
class RobustSpec:
    """The uncertainty a plan is made for (the ``[robust]`` config section; SI units inside).

    Attributes:
      friction_rel_error: δ, the plan holds for every true μ ≥ μ (1 − δ).
      placement_error: σ (m) of the fruit centre's offset from the aim point, per axis.
      wrench_margin: ``(6,)`` half-widths of the disturbance box around every stage wrench (N, N·m).
      force_headroom: h, the fraction of f_g kept free: ``f_z ≤ f_g (1 − h)``.
      closing_speed: the hand's closing speed the plan is made for (RH56 SPEED_SET, 1..1000); the
        default headroom is what its overshoot needs (:func:`jaxgrasp_hand.closing.headroom`).
      load_headroom: the hand stops each finger at its threshold before the stage's load comes and then
        holds it where it is, so the load adds to the normal forces: each row's cap is lowered by the
        largest increase :func:`load_increase` gives.
      samples: N sampled placements (0 when ``placement_error`` is 0).
      confidence: 1 − β of the scenario guarantee.
      pad_radius: fingertip pad radius (m): where a displaced finger touches.
      seed: the placement samples' seed (the same samples for every row).
    """

    friction_rel_error: float = 0.0
    placement_error: float = 0.0
    wrench_margin: tuple = (0.0,) * 6
    force_headroom: float = 0.0
    samples: int = 0
    confidence: float = DEFAULT_CONFIDENCE
    pad_radius: float = 0.005
    seed: int = 0
    closing_speed: int = 25
    load_headroom: bool = True

    def epsilon(self, num_contacts: int) -> float:
        """The violation probability the samples guarantee at ``confidence`` (nan without samples)."""
        return scenario_epsilon(self.samples, num_contacts, self.confidence) if self.samples else math.nan


def scenario_bound(samples: int, dims: int, epsilon: float) -> float:
    """Campi & Garatti (2008), Thm 1: ``P[violation > ε] ≤ Σ_{i<d} C(N, i) ε^i (1 − ε)^{N − i}``."""
    if samples < dims:
        return 1.0
    logs = [math.lgamma(samples + 1) - math.lgamma(i + 1) - math.lgamma(samples - i + 1) + i * math.log(epsilon)
            + (samples - i) * math.log1p(-epsilon) for i in range(dims)]
    return float(min(1.0, sum(math.exp(v) for v in logs)))


def scenario_epsilon(samples: int, dims: int, confidence: float) -> float:
    """Smallest ε with :func:`scenario_bound` ≤ 1 − confidence (bisection; 1.0 if none)."""
    beta = 1.0 - confidence
    if scenario_bound(samples, dims, 1.0 - 1e-12) > beta:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if scenario_bound(samples, dims, mid) > beta else (lo, mid)
    return hi


def default_samples(dims: int, epsilon: float = DEFAULT_EPSILON, confidence: float = DEFAULT_CONFIDENCE) -> int:
    """Fewest samples N with ``P[violation > ε] ≤ 1 − confidence`` for d = ``dims``."""
    n = dims
    while scenario_bound(n, dims, epsilon) > 1.0 - confidence:
        n += 1
    return n


class Realisations(NamedTuple):
    """The realisations a plan must hold for (float64 NumPy).

    Attributes:
      grasp: ``(R, 6, 3k)`` grasp matrices (row 0 the nominal layout and stage wrench).
      wrench: ``(R, 6)`` wrenches the contacts must exert.
      friction: μ_low, the friction every realisation is held at.
      lat, lon: ``(R, k)`` contact coordinates of each realisation (rad).
      sampled: ``(R,)`` True for the placement samples (the rest: the nominal stage and the box's vertices).
    """

    grasp: np.ndarray
    wrench: np.ndarray
    friction: float
    lat: np.ndarray
    lon: np.ndarray
    sampled: np.ndarray


def box_vertices(margin) -> np.ndarray:
    """The vertices of the box ``[−m, m]`` over its non-zero components: ``(2^p, 6)`` (one zero row if none)."""
    m = np.asarray(margin, float)
    live = np.flatnonzero(m > 0)
    if not len(live):
        return np.zeros((1, 6))
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * len(live), indexing="ij")).reshape(len(live), -1).T
    out = np.zeros((len(signs), 6))
    out[:, live] = signs * m[live]
    return out


def _xp(*arrays):
    """NumPy for NumPy inputs, jax.numpy for JAX arrays and tracers (one geometry for both paths)."""
    import jax

    if any(isinstance(a, jax.Array) for a in arrays):
        import jax.numpy as jnp

        return jnp
    return np


def displaced_normals(axes, centre, radius, pad_radius):
    """Outward normals where fingers moving along ``−axes (k, 3)`` touch a fruit centred at ``centre (*, 3)``.

    Finger i's pad centre travels the line ``s aᵢ`` (aimed at the origin) and stops at distance
    ``r + pad`` from the fruit's centre c, at ``s = b + √(b² − |c|² + (r + pad)²)``, ``b = aᵢ·c``;
    the contact normal is ``(s aᵢ − c)/(r + pad)``. ``(*, 3) -> (*, k, 3)``. A finger whose axis
    misses the fruit gets NaN (NumPy inputs: a ``ValueError``).
    """
    xp = _xp(axes, centre, radius)
    a = xp.asarray(axes)
    c = xp.asarray(centre)[..., None, :]
    rr = radius + pad_radius
    b = xp.sum(a * c, -1)
    disc = b * b - xp.sum(c * c, -1) + rr * rr
    if xp is np and np.any(disc <= 0):
        raise ValueError(f"placement error too large for a {radius} m fruit: a finger's axis misses it")
    s = b + xp.sqrt(xp.where(disc > 0, disc, np.nan))
    return (s[..., None] * a - c) / rr


def placement_samples(spec: RobustSpec):
    """The sampled fruit-centre offsets ``(N, 3)`` (m) and the wrench-box vertex of each ``(N, 6)``."""
    box = box_vertices(spec.wrench_margin)
    if not (spec.placement_error > 0 and spec.samples > 0):
        return np.zeros((0, 3)), np.zeros((0, 6))
    rng = np.random.default_rng(spec.seed)
    centre = rng.normal(0.0, spec.placement_error, (spec.samples, 3))
    return centre, box[rng.integers(0, len(box), spec.samples)]


def realisation_layouts(radius, lat, lon, spec: RobustSpec, shape="sphere", axis_scale=(1.0, 1.0, 1.0)):
    """Contact coordinates ``(R, k)`` and wrench offsets ``(R, 6)`` of every realisation, and ``sampled (R,)``.

    Row 0 is the nominal stage, then the wrench box's vertices at the nominal layout, then the
    placement samples: on the sphere of ``radius`` in closed form (:func:`displaced_normals`), on
    another ``shape`` (:func:`jaxgrasp.model.problem.surface_layout` of ``radius · axis_scale``) by
    :func:`jaxgrasp.model.contact.displaced_contacts`. NumPy in, NumPy out (a surface's samples
    in float64); JAX arrays in (traced included), JAX out.
    """
    xp = _xp(radius, lat, lon)
    lat, lon = xp.asarray(lat), xp.asarray(lon)
    k = lat.shape[-1]
    box = box_vertices(spec.wrench_margin)
    nominal = np.zeros((1, 6)) if not np.any(box) else np.concatenate([np.zeros((1, 6)), box])
    centre, vert = placement_samples(spec)
    lats, lons = [xp.broadcast_to(lat, (len(nominal), k))], [xp.broadcast_to(lon, (len(nominal), k))]
    if len(centre) and not _is_sphere(shape):
        la, lo = _surface_samples(radius, axis_scale, lat, lon, centre, shape, spec.pad_radius, xp is np)
        lats.append(la)
        lons.append(lo)
    elif len(centre):
        axes = xp.stack([xp.cos(lat) * xp.cos(lon), xp.cos(lat) * xp.sin(lon), xp.sin(lat)], -1)
        n = displaced_normals(axes, xp.asarray(centre, dtype=axes.dtype), radius, spec.pad_radius)
        lats.append(xp.arcsin(xp.clip(n[..., 2], -1.0, 1.0)))
        lons.append(xp.arctan2(n[..., 1], n[..., 0]))
    sampled = np.arange(len(nominal) + len(centre)) >= len(nominal)
    return xp.concatenate(lats), xp.concatenate(lons), np.concatenate([nominal, vert]), sampled


def _is_sphere(shape) -> bool:
    return isinstance(shape, str) and shape == "sphere"


def _surface_samples(radius, axis_scale, lat, lon, centre, shape, pad_radius, host: bool):
    import jax
    import jax.numpy as jnp

    from ..model.problem import displaced_layout

    if not host:
        la, lo, _, _ = displaced_layout(radius, jnp.asarray(axis_scale, lat.dtype), lat, lon,
                                        jnp.asarray(centre, dtype=lat.dtype), shape, pad_radius)
        return la, lo
    with jax.enable_x64(True):
        f64 = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
        la, lo, _, ok = (np.asarray(v) for v in displaced_layout(f64(radius), f64(axis_scale), f64(lat), f64(lon),
                                                                 f64(centre), shape, pad_radius))
    if not ok.all():
        raise ValueError("placement error too large for this fruit: a finger's axis misses it in "
                         f"{int(np.sum(~ok.all(-1)))} of {len(ok)} samples")
    return la, lo


def _layout_grasp(radius, LAT, LON, shape, axis_scale):
    """The realisations' grasp matrices ``(R, 6, 3k)`` on the fruit (SPEC §12)."""
    from ..model.grasp import grasp_matrix, sphere_grasp_matrix
    from ..model.problem import surface_layout

    if _is_sphere(shape):
        return sphere_grasp_matrix(radius, LAT, LON)
    return grasp_matrix(*surface_layout(radius, axis_scale, LAT, LON, shape))


def realisations(radius, lat, lon, wrench, friction, spec: RobustSpec, shape="sphere",
                 axis_scale=(1.0, 1.0, 1.0)) -> Realisations:
    """Every realisation of ``spec`` for one fixed-layout scenario (NumPy float64, radians, SI) on the
    fruit of ``shape`` and ``axis_scale`` (:func:`jaxgrasp.model.problem.surface_layout`)."""
    import jax
    import jax.numpy as jnp

    LAT, LON, offsets, sampled = realisation_layouts(float(radius), np.asarray(lat, float), np.asarray(lon, float), spec,
                                                     shape, np.asarray(axis_scale, float))
    with jax.enable_x64(True):
        G = np.asarray(_layout_grasp(jnp.asarray(float(radius)), jnp.asarray(LAT), jnp.asarray(LON), shape,
                                     jnp.asarray(axis_scale, jnp.float64)), np.float64)
    w = np.asarray(wrench, float) + offsets
    return Realisations(G, w, float(friction) * (1.0 - spec.friction_rel_error), LAT, LON, sampled)


def load_increase(real: Realisations) -> float:
    """The largest rise of a normal force (N) that a stage's load brings to a grasp whose fingers hold their
    positions once they have closed, over the realisations: with the fruit rigid and every contact equally
    compliant in every direction, the load ``w`` the contacts take changes their forces by the least-norm
    ``G⁺ w`` (to first order); its normal components, where positive, add to what each finger was
    commanded. 0 where no load presses a finger."""
    dz = np.einsum("rij,rj->ri", np.linalg.pinv(real.grasp), real.wrench)[:, 2::3]
    return float(max(dz.max(), 0.0))


SEARCH_SAMPLES = 32  # placement samples the layout search tests each individual against


def robust_constraints(fz, radius, lat, lon, wrench, friction, manipulation_limit, grasp_limit, spec: RobustSpec,
                       range_tol: float = 1e-4, max_samples: int | None = None, shape="sphere",
                       axis_scale=(1.0, 1.0, 1.0)):
    """The robust program's constraints on commanded normal forces, for the evolutionary solvers (JAX).

    Per realisation j the tangential forces are the least-norm solution of
    ``G_t,j t = w_j − G_n,j f_z``: with three contacts ``G_t`` is square and ``t`` is the only one,
    so the test is exact; with more contacts it is a sufficient test (a plan that passes holds;
    one that fails may still hold with other tangential forces, which the exact program finds).
    Returns ``g (3k + 1,)``, ``g ≤ 0`` when the plan holds: per contact the worst
    ``‖t‖ − μ_low f_z`` and ``‖t‖ − f_m`` over the realisations, the worst equilibrium residual
    over its tolerance, and per contact ``f_z − f_g (1 − h)``. Differentiable, batched by vmap;
    the realisations depend only on the layout, so for a fixed layout XLA computes them once.
    ``max_samples``: test only the first placement samples (the layout search uses
    :data:`SEARCH_SAMPLES`; its final plan is the exact program on every sample). ``shape``,
    ``axis_scale``: the fruit (:func:`jaxgrasp.model.problem.surface_layout`).
    """
    import dataclasses

    import jax.numpy as jnp

    from ..numerics import HIGHEST, solve_small

    k = fz.shape[-1]
    if max_samples is not None and spec.samples > max_samples:
        spec = dataclasses.replace(spec, samples=max_samples)
    LAT, LON, offsets, _ = realisation_layouts(jnp.asarray(radius), jnp.asarray(lat), jnp.asarray(lon), spec, shape,
                                               axis_scale)
    G = _layout_grasp(radius, LAT, LON, shape, axis_scale).reshape(LAT.shape[0], 6, k, 3)
    Gt, Gn = G[..., :2].reshape(LAT.shape[0], 6, 2 * k), G[..., 2]
    W = wrench + jnp.asarray(offsets, dtype=fz.dtype)
    rhs = W - jnp.einsum("rik,k->ri", Gn, fz, precision=HIGHEST)
    GGt = jnp.einsum("rik,rjk->rij", Gt, Gt, precision=HIGHEST)  # (R, 6, 6), invertible for a generic layout
    t = jnp.einsum("rji,rj->ri", Gt, solve_small(GGt, rhs), precision=HIGHEST)
    res = jnp.linalg.norm(jnp.einsum("rij,rj->ri", Gt, t, precision=HIGHEST) - rhs, axis=-1)
    tn = jnp.linalg.norm(t.reshape(-1, k, 2), axis=-1)
    mu_low = friction * (1.0 - spec.friction_rel_error)
    scale = 1.0 + jnp.linalg.norm(W, axis=-1)
    return jnp.concatenate([jnp.max(tn - mu_low * fz, 0), jnp.max(tn - manipulation_limit, 0),
                            jnp.max(res - range_tol * scale)[None], fz - grasp_limit * (1.0 - spec.force_headroom)])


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


def plan_at(real: Realisations, fz, t, weights, manipulation_limit, dual: float) -> RobustPlan:
    """The optimal :class:`RobustPlan` of a primal point ``(f_z (k,), t (R, k, 2))`` and its solver's dual
    bound, its residuals measured on the realisations as given."""
    R, _, k3 = real.grasp.shape
    k = k3 // 3
    f = np.concatenate([t, np.broadcast_to(fz[None, :, None], (R, k, 1))], -1).reshape(R, k3)
    residual = float(np.max(np.abs(np.einsum("rij,rj->ri", real.grasp, f) - real.wrench)))
    tn = np.linalg.norm(t, axis=-1)
    viol = float(max(np.max(tn - real.friction * fz[None]), np.max(tn - float(manipulation_limit))))
    w = np.ones(k) if weights is None else np.asarray(weights, float)
    return RobustPlan("optimal", fz, t, float(np.sum(w * fz**2)), dual, residual, viol, "")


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
