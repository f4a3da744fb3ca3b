"""The uncertainty a robust plan must hold under (SPEC §11): its realisations and the scenario guarantee.

A plan holds for a realisation (true friction, a disturbance wrench, displaced contacts) when tangential
forces exist that balance it inside the cones and the caps. The realisations are friction's low end
``μ (1 − δ)``, the vertices of the wrench box ``w + [−m, m]`` at the nominal layout, and sampled placements
(the fruit's centre off the aim point by ``c ~ N(0, σ² I)``, each finger moving along its planned axis
until it touches), each sample with a random vertex of the box. With N samples and d = k decision
variables, :func:`scenario_bound` is Campi & Garatti's (2008) bound on the probability that the plan's
violation probability exceeds ε.

This module builds the realisations (:func:`realisations`, NumPy float64, for the exact program of
:mod:`jaxgrasp.solvers.robust`) and the differentiable test of commanded normal forces against them
(:func:`robust_constraints`, for the evolutionary searches of :mod:`.problem`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..numerics import HIGHEST, bucket, solve_small
from .grasp import grasp_matrix, sphere_grasp_matrix
from .layout import displaced_layout, surface_layout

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
    """The realisations a plan must hold for (float64 NumPy): of one row, or of many (:func:`realisations_batch`,
    every array but ``sampled`` with a leading row axis ``S``).

    Attributes:
      grasp: ``(R, 6, 3k)`` grasp matrices (row 0 the nominal layout and stage wrench).
      wrench: ``(R, 6)`` wrenches the contacts must exert.
      friction: μ_low, the friction every realisation is held at (``(S,)`` for many rows).
      lat, lon: ``(R, k)`` contact coordinates of each realisation (rad).
      sampled: ``(R,)`` True for the placement samples (the rest: the nominal stage and the box's vertices).
    """

    grasp: np.ndarray
    wrench: np.ndarray
    friction: float
    lat: np.ndarray
    lon: np.ndarray
    sampled: np.ndarray

    def row(self, s) -> Realisations:
        """Row ``s`` of a batch's realisations."""
        return Realisations(self.grasp[s], self.wrench[s], float(self.friction[s]), self.lat[s], self.lon[s],
                            self.sampled)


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
    if any(isinstance(a, jax.Array) for a in arrays):
        return jnp
    return np


def displaced_normals(axes, centre, radius, pad_radius):
    """Outward normals where fingers moving along ``−axes (k, 3)`` touch a fruit centred at ``centre (*, 3)``
    (``axes``, ``centre`` and ``radius`` broadcast against each other: ``axes (S, 1, k, 3)``, ``radius (S, 1, 1)``
    for the samples of many rows).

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
        small = float(np.min(np.broadcast_to(radius, disc.shape)[disc <= 0]))
        raise ValueError(f"placement error too large for a {small:g} m fruit: a finger's axis misses it")
    s = b + xp.sqrt(xp.where(disc > 0, disc, np.nan))
    return (s[..., None] * a - c) / xp.asarray(rr)[..., None]


def placement_samples(spec: RobustSpec):
    """The sampled fruit-centre offsets ``(N, 3)`` (m) and the wrench-box vertex of each ``(N, 6)``."""
    box = box_vertices(spec.wrench_margin)
    if not (spec.placement_error > 0 and spec.samples > 0):
        return np.zeros((0, 3)), np.zeros((0, 6))
    rng = np.random.default_rng(spec.seed)
    centre = rng.normal(0.0, spec.placement_error, (spec.samples, 3))
    return centre, box[rng.integers(0, len(box), spec.samples)]


def realisation_layouts(radius, lat, lon, spec: RobustSpec, shape="sphere", axis_scale=(1.0, 1.0, 1.0)):
    """Contact coordinates ``(*, R, k)`` and wrench offsets ``(R, 6)`` of every realisation, and ``sampled (R,)``,
    of one row (``radius ()``, ``lat, lon (k,)``, ``axis_scale (3,)``) or of many (leading axes ``*`` on each).

    Row 0 is the nominal stage, then the wrench box's vertices at the nominal layout, then the
    placement samples: on the sphere of ``radius`` in closed form (:func:`displaced_normals`), on
    another ``shape`` (:func:`jaxgrasp.model.layout.surface_layout` of ``radius · axis_scale``) by
    :func:`jaxgrasp.model.contact.displaced_contacts`. NumPy in, NumPy out (a surface's samples
    in float64); JAX arrays in (traced included), JAX out.
    """
    xp = _xp(radius, lat, lon)
    lat, lon = xp.asarray(lat), xp.asarray(lon)
    batch, k = lat.shape[:-1], lat.shape[-1]
    box = box_vertices(spec.wrench_margin)
    nominal = np.zeros((1, 6)) if not np.any(box) else np.concatenate([np.zeros((1, 6)), box])
    centre, vert = placement_samples(spec)
    at_nominal = batch + (len(nominal), k)
    lats, lons = [xp.broadcast_to(lat[..., None, :], at_nominal)], [xp.broadcast_to(lon[..., None, :], at_nominal)]
    if len(centre) and not _is_sphere(shape):
        la, lo = _surface_samples(radius, axis_scale, lat, lon, centre, shape, spec.pad_radius, xp is np)
        lats.append(la)
        lons.append(lo)
    elif len(centre):
        axes = xp.stack([xp.cos(lat) * xp.cos(lon), xp.cos(lat) * xp.sin(lon), xp.sin(lat)], -1)
        r = xp.asarray(radius)[..., None, None]  # against the samples' (N, k)
        n = displaced_normals(axes[..., None, :, :], xp.asarray(centre, dtype=axes.dtype), r, spec.pad_radius)
        lats.append(xp.arcsin(xp.clip(n[..., 2], -1.0, 1.0)))
        lons.append(xp.arctan2(n[..., 1], n[..., 0]))
    sampled = np.arange(len(nominal) + len(centre)) >= len(nominal)
    return xp.concatenate(lats, -2), xp.concatenate(lons, -2), np.concatenate([nominal, vert]), sampled


def _is_sphere(shape) -> bool:
    return isinstance(shape, str) and shape == "sphere"


@functools.partial(jax.jit, static_argnames=("shape", "pad_radius"))
def _displaced_rows(radius, axis_scale, lat, lon, centre, shape, pad_radius):
    """:func:`jaxgrasp.model.layout.displaced_layout` of rows along one leading axis, in one compiled call."""
    return jax.vmap(lambda r, a, la, lo: displaced_layout(r, a, la, lo, centre, shape, pad_radius))(
        radius, axis_scale, lat, lon)


def _surface_samples(radius, axis_scale, lat, lon, centre, shape, pad_radius, host: bool):
    """The placement samples' contacts ``(*, N, k)`` on a surface (one row, or rows along one leading axis)."""
    fn = displaced_layout if lat.ndim == 1 else _displaced_rows
    if not host:
        la, lo, _, _ = fn(radius, jnp.broadcast_to(jnp.asarray(axis_scale, lat.dtype), lat.shape[:-1] + (3,)), lat,
                          lon, jnp.asarray(centre, dtype=lat.dtype), shape, pad_radius)
        return la, lo
    with jax.enable_x64(True):
        f64 = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
        la, lo, _, ok = (np.asarray(v) for v in fn(f64(radius), f64(np.broadcast_to(axis_scale, lat.shape[:-1] + (3,))),
                                                   f64(lat), f64(lon), f64(centre), shape, pad_radius))
    if not ok.all():
        raise ValueError("placement error too large for this fruit: a finger's axis misses it in "
                         f"{int(np.sum(~ok.all(-1)))} of {ok[..., 0].size} samples")
    return la, lo


def _layout_grasp(radius, LAT, LON, shape, axis_scale):
    """The realisations' grasp matrices ``(*, R, 6, 3k)`` on the fruit (SPEC §12), of ``radius (*)``,
    ``axis_scale (*, 3)`` and contacts ``LAT, LON (*, R, k)``."""
    radius = jnp.asarray(radius)[..., None]  # against the realisations
    if _is_sphere(shape):
        return sphere_grasp_matrix(radius[..., None], LAT, LON)
    return grasp_matrix(*surface_layout(radius, jnp.asarray(axis_scale)[..., None, :], LAT, LON, shape))


def realisations(radius, lat, lon, wrench, friction, spec: RobustSpec, shape="sphere",
                 axis_scale=(1.0, 1.0, 1.0)) -> Realisations:
    """Every realisation of ``spec`` for one fixed-layout scenario (NumPy float64, radians, SI) on the
    fruit of ``shape`` and ``axis_scale`` (:func:`jaxgrasp.model.layout.surface_layout`)."""
    return realisations_batch(float(radius), np.asarray(lat, float), np.asarray(lon, float), np.asarray(wrench, float),
                              float(friction), spec, shape, np.asarray(axis_scale, float))


_grasp_rows = jax.jit(_layout_grasp, static_argnames=("shape",))


def realisations_batch(radius, lat, lon, wrench, friction, spec: RobustSpec, shape="sphere",
                       axis_scale=None) -> Realisations:
    """:func:`realisations` of many rows at once (``radius (S,)``, ``lat, lon (S, k)``, ``wrench (S, 6)``,
    ``friction (S,)``, ``axis_scale (S, 3)``): every row's layouts in one call and its grasp matrices in
    another, a leading ``S`` on each array (:meth:`Realisations.row` gives one row's). The rows are computed
    padded to :func:`jaxgrasp.numerics.bucket`'s sizes, so that chunks of a sweep share compiled calls."""
    radius, friction = np.asarray(radius, float), np.asarray(friction, float)
    lat, lon = np.asarray(lat, float), np.asarray(lon, float)
    axis_scale = np.ones(radius.shape + (3,)) if axis_scale is None else np.asarray(axis_scale, float)
    n = radius.shape[0] if radius.ndim else None
    if n:
        pad = np.minimum(np.arange(bucket(n)), n - 1)
        radius, lat, lon, axis_scale = radius[pad], lat[pad], lon[pad], axis_scale[pad]
    LAT, LON, offsets, sampled = realisation_layouts(radius, lat, lon, spec, shape, axis_scale)
    with jax.enable_x64(True):
        # device_put, not jnp.asarray: a transfer, without a compiled copy per shape
        r, la, lo, ax = jax.device_put((radius, LAT, LON, np.asarray(axis_scale, np.float64)))
        G = np.asarray(_grasp_rows(r, la, lo, shape, ax), np.float64)
    if n:
        G, LAT, LON = G[:n], LAT[:n], LON[:n]
    w = np.asarray(wrench, float)[..., None, :] + offsets
    return Realisations(G, w, friction * (1.0 - spec.friction_rel_error), LAT, LON, sampled)


def _least_norm(G, w):
    """``G⁺ w`` for stacks ``G (..., 6, n)`` and ``w (..., 6, 1)``: ``Gᵀ (G Gᵀ)⁺ w``, the Gram matrices' pseudo-inverses
    from their eigenvalues (those below 1e-15 of the largest cut, as ``np.linalg.pinv`` cuts them)."""
    Gt = np.swapaxes(G, -1, -2)
    lam, V = np.linalg.eigh(G @ Gt)
    s = np.abs(lam)
    inv = np.divide(1.0, lam, out=np.zeros_like(lam), where=s > 1e-15 * s.max(-1, keepdims=True))
    return Gt @ (V @ (inv[..., None] * (np.swapaxes(V, -1, -2) @ w)))


def load_increase(real: Realisations):
    """The largest rise of a normal force (N) that a stage's load brings to a grasp whose fingers hold their
    positions once they have closed, over the realisations: with the fruit rigid and every contact equally
    compliant in every direction, the load ``w`` the contacts take changes their forces by the least-norm
    ``G⁺ w`` (to first order); its normal components, where positive, add to what each finger was
    commanded. 0 where no load presses a finger. A float for one row, ``(S,)`` for a batch. ``G⁺ w`` is
    ``Gᵀ (G Gᵀ)⁺ w`` (:func:`_least_norm`): the 6 × 6 Gram matrices' eigenvalues, not the 6 × 3k SVDs nor
    ``np.linalg.pinv`` (600 × 234 random 6 × 15 matrices, as many as ``experiments/peach_trial.toml``'s plans, on a
    CPU core: 0.53 s against 1.17 s with ``pinv(hermitian=True)``, within 9e-16). The Gram matrices square G's
    condition number: the rises are within 1e-10 of LAPACK's least squares at a condition number of 150."""
    G = np.asarray(real.grasp, float)
    dz = _least_norm(G, np.asarray(real.wrench, float)[..., None])[..., 0][..., 2::3]
    rise = np.maximum(dz.max(axis=(-2, -1)), 0.0)
    return float(rise) if rise.ndim == 0 else rise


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
    ``axis_scale``: the fruit (:func:`jaxgrasp.model.layout.surface_layout`).
    """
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
