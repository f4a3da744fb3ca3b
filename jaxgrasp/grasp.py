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
    blocks = jnp.concatenate([R, skew(contact_pos) @ R], axis=-2)  # (*, k, 6, 3)
    k = blocks.shape[-3]
    return jnp.swapaxes(blocks, -3, -2).reshape(blocks.shape[:-3] + (6, 3 * k))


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
    coef = jnp.einsum("...ji,...j->...i", U, wrench) * inv
    particular = jnp.einsum("...ij,...j->...i", V[..., :, :6], coef)
    residual = jnp.linalg.norm(jnp.einsum("...ij,...j->...i", G, particular) - wrench, axis=-1)
    return Equilibrium(particular, V[..., :, r:], residual, s, degenerate)
