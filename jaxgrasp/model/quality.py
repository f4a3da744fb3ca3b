"""Grasp quality: σ_min(G), the Ferrari–Canny ε, and a force-closure test (SPEC §7).

Units: a grasp matrix mixes newtons and newton-metres, so its singular values
depend on the length unit. Both measures here divide the torque rows by a stated
length ``length_scale`` (default: the fruit radius, so the torque rows become
"force at the surface" and fruits of different size compare). ε is computed with
NumPy/SciPy (Qhull): it is an analysis tool, not something the solvers differentiate.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import programs
from ..numerics import thread_map
from .grasp import grasp_matrix
from .layout import surface_layout


def scale_torque_rows(G: jnp.ndarray, length_scale) -> jnp.ndarray:
    """Divide the torque rows (3:6) of ``G (*, 6, m)`` by ``length_scale (*)``."""
    L = jnp.asarray(length_scale)[..., None, None]
    return jnp.concatenate([G[..., :3, :], G[..., 3:, :] / L], axis=-2)


def sigma_min(G: jnp.ndarray, length_scale) -> jnp.ndarray:
    """δ = σ_min of the torque-scaled grasp matrix (seed 2): ``(*, 6, 3k) -> (*)``."""
    return jnp.linalg.svd(scale_torque_rows(G, length_scale), compute_uv=False)[..., -1]


def primitive_wrenches(G, friction, num_edges: int = 8, length_scale: float = 1.0) -> np.ndarray:
    """Wrenches of the linearised friction-cone edges with unit normal force.

    Args:
      G: ``(6, 3k)`` grasp matrix of one grasp.
      friction: μ ≥ 0 (μ = 0 gives the frictionless normals only).
      num_edges: edges per cone (m).
      length_scale: the torque rows are divided by it.

    Returns:
      ``(k·m, 6)`` (or ``(k, 6)`` when μ = 0) primitive wrenches.
    """
    dt = jax.dtypes.canonicalize_dtype(float)  # as JAX holds G: float32 unless x64 is on
    G = np.asarray(G, dt)
    G = np.concatenate([G[:3], G[3:] / np.asarray(length_scale, dt)])  # scale_torque_rows, on the host
    k = G.shape[1] // 3
    if friction == 0:
        edges = np.array([[0.0, 0.0, 1.0]])
    else:
        ang = 2 * np.pi * np.arange(num_edges) / num_edges
        edges = np.stack([friction * np.cos(ang), friction * np.sin(ang), np.ones_like(ang)], 1)
    out = [G[:, 3 * i : 3 * i + 3] @ edges.T for i in range(k)]  # NumPy on the host: no device call
    return np.concatenate(out, axis=1).T


def ferrari_canny(G, friction, num_edges: int = 8, length_scale: float = 1.0) -> float:
    """Ferrari–Canny ε (L1 metric): radius of the largest origin-centred ball in the
    convex hull of the primitive wrenches. 0 when the grasp is not force closure
    (origin outside or on the hull, or the wrenches do not span R⁶).
    """
    from scipy.spatial import ConvexHull, QhullError

    W = primitive_wrenches(G, friction, num_edges, length_scale)
    if W.shape[0] < 7 or np.linalg.matrix_rank(W, tol=1e-9) < 6:
        return 0.0
    try:
        hull = ConvexHull(W)
    except QhullError:
        return 0.0
    # Facet equations: normal·x + offset ≤ 0 inside; the origin's distance is -offset.
    dist = -hull.equations[:, -1]
    return float(max(dist.min(), 0.0))


def force_closure(G, friction, num_edges: int = 8, length_scale: float = 1.0, tol: float = 1e-9) -> bool:
    """True when the linearised cones' wrenches positively span R⁶ (ε > tol)."""
    return ferrari_canny(G, friction, num_edges, length_scale) > tol


MAX_HULLS = 2000  # Ferrari–Canny ε takes one Qhull per distinct layout and friction (8–20 ms each on a CPU core)


@programs.jit(static_argnames=("surface",))
def _layout_measures(radius, axis_scale, lat, lon, surface):
    """σ_min and the torque-scaled grasp matrix of every row's layout, in one compiled call."""
    pos, frame = surface_layout(radius, axis_scale, lat, lon, surface)
    G = grasp_matrix(pos, frame)
    return sigma_min(G, radius), scale_torque_rows(G, radius)


def layout_quality(radius, axis_scale, lat, lon, friction, surface="sphere", num_edges: int = 8,
                   max_hulls: int = MAX_HULLS):
    """σ_min(G) and the Ferrari–Canny ε of each row's layout, torque rows over the row's radius (seed 2's
    measures): ``(S,), (S,)`` NumPy. ε is computed once per distinct torque-scaled grasp matrix and friction
    (a sweep at a fixed layout has one per friction), and left NaN when there are more than ``max_hulls``
    of them (a random sweep of frictions): compute those with :func:`ferrari_canny`."""
    sig, Gs = (np.asarray(a, float) for a in _layout_measures(*jax.device_put((radius, axis_scale, lat, lon)),
                                                              surface=surface))
    mu = np.asarray(friction, float)
    # Rows with the same bytes of G (to 5 decimals: a sphere's torque-scaled G is the same at every radius but for
    # float32 rounding) and of μ (to 7) share one hull, computed at the first of them.
    key = np.concatenate([np.round(Gs, 5).reshape(len(mu), -1), np.round(mu, 7)[:, None]], 1)
    eps = np.full(len(mu), np.nan)
    if not len(mu):
        return sig, eps
    key = np.ascontiguousarray(key).view(np.dtype((np.void, key.shape[1] * key.itemsize)))[:, 0]  # a row's bytes
    _, first, which = np.unique(key, return_index=True, return_inverse=True)
    if len(first) <= max_hulls:
        # one per distinct, in threads (Qhull releases the GIL)
        hull = np.array(thread_map(lambda i: ferrari_canny(Gs[i], float(mu[i]), num_edges, 1.0), first, least=16))
        eps = hull[which.reshape(-1)]
    return sig, eps
