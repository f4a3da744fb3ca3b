"""Objectives (SPEC §5) and the constraint violation vector (SPEC §4).

All written for one scenario's ``(k, 3)`` contact forces in their contact frames and
broadcast over leading axes.

* Grasping force ``Ψ = f_zᵀ Q f_z`` (Q diagonal, positive).
* Stability ``Φ = (1/k) Σ (β_i − α)/(β_i + α)``, ``α = atan μ``,
  ``β_i = atan2(f_t, f_z)``. Inside the cone Φ ∈ [−1, 0]: −1 when every force lies
  along its normal, 0 on the cone's edge (about to slip). Minimising Φ is right;
  seed 1's sentence that values near 0 mean "aligned with the normal" is inverted.
* Constraints ``g ≤ 0`` per contact, in newtons:
  friction ``f_t − μ f_z``, manipulation ``f_t − f_m``, grasp ``f_z − f_g``,
  minimum normal ``f_min − f_z``.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..numerics import safe_atan2, safe_norm

CONTACT_CONSTRAINTS = ("friction", "manipulation_limit", "grasp_limit", "min_normal")


def tangential(force_contact: jnp.ndarray) -> jnp.ndarray:
    """Tangential magnitude ``f_t = ‖(f_x, f_y)‖``: ``(*, 3) -> (*)``, 0-gradient safe."""
    return safe_norm(force_contact[..., :2])


def grasping_force(force_contact: jnp.ndarray, weights: jnp.ndarray) -> jnp.ndarray:
    """Ψ = Σ_i Q_ii f_zi²: ``(*, k, 3), (*, k) -> (*)`` in N²."""
    fz = force_contact[..., 2]
    return jnp.sum(weights * fz * fz, axis=-1)


def stability(force_contact: jnp.ndarray, friction: jnp.ndarray) -> jnp.ndarray:
    """Φ = mean_i (β_i − α)/(β_i + α): ``(*, k, 3), (*) -> (*)``, dimensionless.

    NaN-free, also in gradients, at f_t = 0 and at f = 0 (where β is taken as 0).
    """
    alpha = jnp.arctan(jnp.asarray(friction))[..., None]
    beta = safe_atan2(tangential(force_contact), force_contact[..., 2])
    return jnp.mean((beta - alpha) / (beta + alpha), axis=-1)


def contact_violations(
    force_contact: jnp.ndarray,
    friction: jnp.ndarray,
    manipulation_limit: jnp.ndarray,
    grasp_limit: jnp.ndarray,
    min_normal: jnp.ndarray,
) -> jnp.ndarray:
    """Per-contact constraint values g (≤ 0 is satisfied): ``(*, k, 3) -> (*, k, 4)``.

    Order: :data:`CONTACT_CONSTRAINTS`. Scalars broadcast per scenario.
    """
    ft = tangential(force_contact)
    fz = force_contact[..., 2]
    mu = jnp.asarray(friction)[..., None]
    fm = jnp.asarray(manipulation_limit)[..., None]
    fg = jnp.asarray(grasp_limit)[..., None]
    fmin = jnp.asarray(min_normal)[..., None]
    return jnp.stack([ft - mu * fz, ft - fm, fz - fg, fmin - fz], axis=-1)


def total_violation(g: jnp.ndarray, axes: int = 1) -> jnp.ndarray:
    """CV = Σ max(0, g) over the last ``axes`` axes."""
    return jnp.sum(jnp.maximum(g, 0.0), axis=tuple(range(-axes, 0)))
