"""Grasp matrix and exact equilibrium through the null space (SPEC §3).

``G_i = Ad(T_OCᵢ) [I; 0] = [R_i; [p_i] R_i]`` (6 × 3) maps a contact force in {Cᵢ}
to the wrench ``(f, τ)`` it exerts on the fruit about the fruit centre, in {O}.
Equilibrium is ``G f = w`` with ``w`` the net wrench the contacts must exert.

Every solution is ``f = G⁺ w + N λ``; N is an orthonormal basis of null(G) (the
internal forces). Searching λ keeps equilibrium exact to rounding. Shapes stay fixed
under jit: the null-space dimension is ``3k − r`` with ``r`` the *generic* rank of a
k-contact grasp on a sphere (6 for k ≥ 3; 5 for k = 2, since two point contacts
cannot resist a torque about the line joining them). A layout whose rank falls
below that (coincident contacts) is flagged ``degenerate``; a wrench outside
range(G) leaves a residual ``‖G G⁺ w − w‖`` that makes the scenario infeasible.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..numerics import HIGHEST, mm
from .contact import frame_axes
from .kinematics import skew


def generic_rank(num_contacts: int) -> int:
    """Rank of the grasp matrix of ``num_contacts`` distinct point contacts on a sphere."""
    if num_contacts < 2:
        raise ValueError(f"contacts.count = {num_contacts}: must be >= 2")
    return 5 if num_contacts == 2 else 6


def grasp_matrix(contact_pos: jnp.ndarray, contact_frame: jnp.ndarray) -> jnp.ndarray:
    """Grasp matrix ``G = [G_1 … G_k]``: ``(*, k, 3), (*, k, 3, 3) -> (*, 6, 3k)``.

    Rows are wrench components (f, τ) in the fruit frame; column block i takes the
    contact force of contact i in its contact frame {Cᵢ}.
    """
    R = contact_frame
    blocks = jnp.concatenate([R, mm(skew(contact_pos), R)], axis=-2)  # (*, k, 6, 3)
    k = blocks.shape[-3]
    return jnp.swapaxes(blocks, -3, -2).reshape(blocks.shape[:-3] + (6, 3 * k))


def _sphere_rows(r, axes):
    """The six rows of a sphere grasp matrix, each the (f_x, f_y, f_z) coefficients of every
    contact, from the contact frame's axes (:func:`jaxgrasp.model.contact.frame_axes`)."""
    x, y, z = axes
    zero = x[2]
    return [(x[a], y[a], z[a]) for a in range(3)] + [(-r * y[a], r * x[a], zero) for a in range(3)]


def sphere_grasp_matrix(radius, lat, lon) -> jnp.ndarray:
    """:func:`grasp_matrix` of contacts on a sphere, in closed form: ``(*, k) -> (*, 6, 3k)``
    (``radius`` broadcasts against ``(*, k)``).

    With {C}'s axes x (east), y, z = −n (contact.py) and p = r n: ``[p] x = −r y``,
    ``[p] y = r x`` and ``[p] z = 0``, so ``G_i = [x y z; −r y  r x  0]``. One stack of
    trigonometric terms, no product and no skew matrix: the searched-layout evaluation
    builds a G per individual.
    """
    lat, lon = jnp.broadcast_arrays(jnp.asarray(lat), jnp.asarray(lon))
    r = jnp.asarray(radius)  # broadcasts against lat's shape, as in contact_pos
    rows = _sphere_rows(r, frame_axes(lat, lon))
    G = jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-3)  # (*, 6, k, 3)
    return G.reshape(G.shape[:-2] + (3 * lat.shape[-1],))


def _internal_forces(axes):
    """:func:`sphere_internal_forces` from the three contacts' frame axes, batch-last."""
    x, y, z = axes
    n = [-zc for zc in z]  # outward normals
    zero = jnp.zeros_like(x[0][0])
    cols = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        d = [n[c][i] - n[c][j] for c in range(3)]
        local = {m: [sign * sum(axis[c][m] * d[c] for c in range(3)) for axis in (x, y, z)] for m, sign in ((i, 1), (j, -1))}
        cols.append(jnp.stack([v for m in range(3) for v in local.get(m, [zero] * 3)]))
    return jnp.stack(cols, 1)


def sphere_internal_forces(lat, lon) -> jnp.ndarray:
    """A basis of null(G) for three contacts on a sphere, in closed form: the equal and
    opposite squeeze forces along the lines joining each pair of contacts.

    Column ``(i, j)`` is ``nᵢ − nⱼ`` at contact i and its opposite at contact j (zero at the
    third), each in its contact's frame: no net force, and no net torque since
    ``(pᵢ − pⱼ) × (nᵢ − nⱼ) = 0`` with ``p = r n``. Three distinct points of a sphere are never
    collinear, and for three non-collinear contacts these three span the whole 3-dimensional null
    space (out-of-plane forces at three points cannot balance); coincident contacts are flagged
    ``degenerate`` by :func:`continuous_equilibrium` either way. Not orthonormal;
    :func:`continuous_equilibrium` turns them into its canonical basis.
    Batch-last: ``lat, lon (3, *) -> (9, 3, *)``.
    """
    lat, lon = jnp.broadcast_arrays(jnp.asarray(lat), jnp.asarray(lon))
    if lat.shape[0] != 3:
        raise ValueError(f"sphere_internal_forces is for 3 contacts (leading axis); got {lat.shape[0]}")
    return _internal_forces(frame_axes(lat, lon))


def internal_forces(pos: jnp.ndarray, frame: jnp.ndarray) -> jnp.ndarray:
    """:func:`sphere_internal_forces` for three contacts on any surface: column ``(i, j)`` is
    ``d = pᵢ − pⱼ`` at contact i and ``−d`` at j, each in its contact's frame (no net force, and no
    net torque since ``(pᵢ − pⱼ) × d = 0``). ``pos (*, 3, 3), frame (*, 3, 3, 3) -> (*, 9, 3)``."""
    cols = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        d = pos[..., i, :] - pos[..., j, :]
        local = {i: jnp.einsum("...ba,...b->...a", frame[..., i, :, :], d, precision=HIGHEST),
                 j: -jnp.einsum("...ba,...b->...a", frame[..., j, :, :], d, precision=HIGHEST)}
        zero = jnp.zeros_like(d)
        cols.append(jnp.concatenate([local.get(c, zero) for c in range(3)], -1))
    return jnp.stack(cols, -1)


def sphere_layouts_batch_last(radius, lat, lon):
    """A population's grasp matrices and, for three contacts, their internal forces, batch-last
    and from one table of sines and cosines: ``lat, lon (k, *)`` and a scalar ``radius`` ->
    ``G (6, 3k, *)`` (:func:`sphere_grasp_matrix`) and ``(9, 3, *)``
    (:func:`sphere_internal_forces`) or None for k ≠ 3: the layout
    :func:`continuous_equilibrium` takes with ``batch_last``, built there without a transpose.
    """
    lat, lon = jnp.broadcast_arrays(jnp.asarray(lat), jnp.asarray(lon))
    k = lat.shape[0]
    axes = frame_axes(lat, lon)
    G = jnp.stack([jnp.stack(row, axis=1) for row in _sphere_rows(jnp.asarray(radius), axes)])  # (6, k, 3, *)
    return G.reshape((6, 3 * k) + G.shape[3:]), (_internal_forces(axes) if k == 3 else None)


class Equilibrium(NamedTuple):
    """Exact-equilibrium parameterisation ``f = particular + basis @ λ``.

    Attributes:
      particular: ``(*, 3k)`` minimum-norm solution ``G⁺ w``.
      basis: ``(*, 3k, 3k − r)`` orthonormal null-space basis N.
      residual: ``(*)`` ``‖G G⁺ w − w‖`` (N, with torques in N·m); > 0 means w is
        outside range(G).
      sigma: ``(*, 6)`` singular values of G, descending.
      degenerate: ``(*)`` True where rank(G) < the generic rank.
    """

    particular: jnp.ndarray
    basis: jnp.ndarray
    residual: jnp.ndarray
    sigma: jnp.ndarray
    degenerate: jnp.ndarray


def equilibrium(G: jnp.ndarray, wrench: jnp.ndarray, rank_tol: float = 1e-7) -> Equilibrium:
    """Particular solution and null-space basis of ``G f = w``: ``(*, 6, 3k), (*, 6)``.

    ``rank_tol`` is relative to the largest singular value.
    """
    k3 = G.shape[-1]
    r = generic_rank(k3 // 3)
    U, s, Vt = jnp.linalg.svd(G, full_matrices=True)
    V = jnp.swapaxes(Vt, -1, -2)
    degenerate = s[..., r - 1] <= rank_tol * s[..., 0]
    inv = jnp.where(jnp.arange(6) < r, 1.0 / jnp.where(s > 0, s, 1.0), 0.0)
    coef = jnp.einsum("...ji,...j->...i", U, wrench, precision=HIGHEST) * inv
    particular = jnp.einsum("...ij,...j->...i", V[..., :, :6], coef, precision=HIGHEST)
    residual = jnp.linalg.norm(jnp.einsum("...ij,...j->...i", G, particular, precision=HIGHEST) - wrench, axis=-1)
    return Equilibrium(particular, V[..., :, r:], residual, s, degenerate)


def fixed_directions(n: int, d: int) -> np.ndarray:
    """The fixed generic orthonormal ``E (n, d)`` that makes a null basis continuous (seeded)."""
    return np.linalg.qr(np.random.default_rng(12345).normal(size=(n, d)))[0]


def _orthonormalise(v, cols):
    """``v`` made orthogonal to the unit vectors ``cols`` (classical Gram–Schmidt, done twice:
    "twice is enough" in float32), then its norm and direction. Components lie along the
    *leading* axis, ``(n, *batch) -> (norm (*batch), unit (n, *batch))``, so that every
    operation is elementwise across the batch, which XLA vectorises well."""
    for _ in range(2):
        for q in cols:
            v = v - jnp.sum(q * v, 0, keepdims=True) * q
    nrm = jnp.sqrt(jnp.sum(v * v, 0))
    return nrm, v / jnp.maximum(nrm, jnp.finfo(v.dtype).tiny)


def continuous_equilibrium(G: jnp.ndarray, wrench: jnp.ndarray, rank_tol: float = 1e-6, batch_last: bool = False,
                           null_span: jnp.ndarray | None = None):
    """``G⁺ w`` and a null basis continuous in G, for k ≥ 3 contacts, without an SVD.

    With a searched layout the grasp matrix changes with every individual, and an SVD
    plus a QR per individual dominated the cost on CPU (LAPACK factors one small matrix
    at a time). Here everything is small vector operations across the batch, and in
    float32 it is about a thousand times more accurate than the SVD path
    (``tests/test_grasp_model.py``):

    1. the rows of G are equilibrated, ``G' = D G``, ``w' = D w`` (same solutions, hence
       the same minimum-norm one; torques in N·m on a fruit of a few mm or cm otherwise
       scale the rows by the radius);
    2. Gram–Schmidt (twice) on the six columns of ``G'ᵀ`` gives ``G'ᵀ = Q R``; then
       ``G⁺ w = Q R⁻ᵀ w'`` by forward substitution;
    3. continuing Gram–Schmidt on the columns of a fixed generic E gives the null basis
       ``N``, the unique positive-diagonal QR factor of ``(I − Q Qᵀ) E``: the same basis as
       :func:`jaxgrasp.model.problem.continuous_null_basis` builds from the SVD.

    A layout is ``degenerate`` when a diagonal entry of R falls below ``rank_tol`` times the
    largest (the rows of G' are unit vectors, so R's diagonal says how far each lies from
    the span of the previous ones).

    ``null_span`` ``(*, 3k, 3k − 6)`` (batch-last: ``(3k, 3k − 6, *)``), any basis of null(G)
    known in closed form (:func:`sphere_internal_forces`), replaces step 3 by a cheaper route
    to the same N: with U its orthonormalised columns, ``(I − Q Qᵀ) E = U (Uᵀ E)``, whose
    positive-diagonal QR factor is ``U Q_C`` for ``Uᵀ E = Q_C R_C``, a QR of a
    (3k − 6)-square matrix: about 8 % off a seed-2 JADE run (docs/performance.md).

    Shapes: ``(*, 6, 3k), (*, 6) -> (particular (*, 3k), basis (*, 3k, 3k − 6), residual (*),
    degenerate (*))``; with ``batch_last`` every batch axis is trailing instead,
    ``(6, 3k, *), (6, *) -> ((3k, *), (3k, 3k − 6, *), (*), (*))``, the layout in which a
    population's vectors are contiguous (what :func:`jaxgrasp.model.problem.evaluate_population` uses).
    """
    if not batch_last:
        nb = G.ndim - 2
        wrench = jnp.broadcast_to(wrench, G.shape[:-2] + (6,))
        span = None if null_span is None else jnp.moveaxis(null_span, (-2, -1), (0, 1))
        p, N, res, deg = continuous_equilibrium(jnp.moveaxis(G, (-2, -1), (0, 1)), jnp.moveaxis(wrench, -1, 0),
                                                rank_tol, batch_last=True, null_span=span)
        return jnp.moveaxis(p, 0, -1), jnp.moveaxis(N, (0, 1), (nb, nb + 1)), res, deg
    k3 = G.shape[1]
    if generic_rank(k3 // 3) != 6:
        raise ValueError(f"continuous_equilibrium needs >= 3 contacts (full row rank); got {k3 // 3}")
    tiny = jnp.finfo(G.dtype).tiny
    Q, diag, y = [], [], []
    for i in range(6):
        row = G[i]
        s = 1.0 / jnp.maximum(jnp.sqrt(jnp.sum(row * row, 0)), tiny)  # equilibrate: unit rows
        a = row * s
        nrm, q = _orthonormalise(a, Q)
        # Forward substitution on Rᵀ y = w', R_mi = q_m · a_i (m < i), R_ii = nrm.
        y.append((wrench[i] * s - sum(jnp.sum(Q[m] * a, 0) * y[m] for m in range(i))) / jnp.maximum(nrm, tiny))
        Q.append(q)
        diag.append(nrm)
    diag = jnp.stack(diag)
    degenerate = jnp.min(diag, 0) <= rank_tol * jnp.max(diag, 0)
    particular = sum(Q[i] * y[i] for i in range(6))
    E = fixed_directions(k3, k3 - 6)
    m = k3 - 6
    if null_span is None:
        cols = list(Q)
        zero = jnp.zeros_like(diag[0])
        E = jnp.asarray(E, G.dtype)
        for j in range(m):
            cols.append(_orthonormalise(E[:, j].reshape((k3,) + (1,) * zero.ndim) + zero, cols)[1])
        basis = jnp.stack(cols[6:], 1)
    else:
        if null_span.shape[:2] != (k3, m):
            raise ValueError(f"null_span must hold {m} null vectors of length {k3} (batch-last shape ({k3}, {m}, *)); "
                             f"got shape {null_span.shape}")
        U = []
        for j in range(m):
            U.append(_orthonormalise(null_span[:, j], U)[1])
        # Uᵀ E by columns, (m, *) each, E's entries as constants; sums of products rather than
        # einsums, which XLA:CPU ran as slower dots (a seed-2 JADE run 16.3–17.9 against 15.7–16.6 ms).
        E = E.astype(np.dtype(G.dtype))
        C = [jnp.stack([sum(u[r] * E[r, j] for r in range(k3)) for u in U]) for j in range(m)]
        QC = []
        for c in C:
            QC.append(_orthonormalise(c, QC)[1])
        basis = jnp.stack([sum(U[a] * qc[a] for a in range(m)) for qc in QC], 1)
    residual = jnp.sqrt(jnp.sum((jnp.einsum("ij...,j...->i...", G, particular, precision=HIGHEST) - wrench) ** 2, 0))
    return particular, basis, residual, degenerate
