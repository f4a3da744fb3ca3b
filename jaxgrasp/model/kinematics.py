"""Lie-group and screw kinematics: the one module that owns jaxgrasp's conventions.

Conventions (SPEC §2), stated once here and tested by identities in
``tests/test_kinematics.py``:

* A **twist** is ``(ω, v)``, angular part first (Modern Robotics / MuJoCo order).
* A **wrench** is ``(f, τ)``, force first (the grasp-matrix order of the seeds).
* ``adjoint(T)`` for ``T = (R, p)`` is ``[[R, 0], [[p]R, R]]``. The same matrix maps a
  twist ``(ω, v)`` expressed in frame B to frame A, *and* a wrench ``(f, τ)`` applied
  at B's origin to the equivalent wrench at A's origin (force unchanged in direction,
  moment picking up ``p × f``). One function serves both uses.
* The screw axis of a revolute joint is ``S = (ω, −ω × q)``, ω its unit axis and q any
  point on it, both in the space (finger base) frame at the zero configuration.
* POE forward kinematics ``T(θ) = exp([S₁]θ₁)···exp([Sₙ]θₙ) M`` and the space Jacobian
  ``J_s = [S₁, Ad(e^{[S₁]θ₁}) S₂, …]`` (6 × n, rows ω then v) agree with Modern
  Robotics' ``FKinSpace`` / ``JacobianSpace``.
* Joint torques that hold a fingertip force f (applied *by* the finger, in the base
  frame, at fingertip point p): ``τ = J_sᵀ (p × f, f)``, the wrench written
  moment-first to match J_s's row order. Coupled joints ``θ_j = c_j θ_a + offset``
  give the actuator effort ``e_a = Σ_j c_j τ_j`` (virtual work).

All functions take leading batch axes, documented as ``(*, …)``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..numerics import HIGHEST, mm, safe_norm, sinc_coefficients


def skew(v: jnp.ndarray) -> jnp.ndarray:
    """Skew-symmetric matrix ``[v]`` with ``[v] u = v × u``: ``(*, 3) -> (*, 3, 3)``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def make_transform(rot: jnp.ndarray, pos: jnp.ndarray) -> jnp.ndarray:
    """Homogeneous transform from ``rot (*, 3, 3)`` and ``pos (*, 3)``: ``-> (*, 4, 4)``."""
    batch = jnp.broadcast_shapes(rot.shape[:-2], pos.shape[:-1])
    rot = jnp.broadcast_to(rot, batch + (3, 3))
    pos = jnp.broadcast_to(pos, batch + (3,))
    top = jnp.concatenate([rot, pos[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), batch + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def inverse_transform(T: jnp.ndarray) -> jnp.ndarray:
    """Inverse of a rigid transform ``(*, 4, 4) -> (*, 4, 4)``."""
    R = T[..., :3, :3]
    p = T[..., :3, 3]
    Rt = jnp.swapaxes(R, -1, -2)
    return make_transform(Rt, -jnp.einsum("...ij,...j->...i", Rt, p, precision=HIGHEST))


def adjoint(T: jnp.ndarray) -> jnp.ndarray:
    """Adjoint ``Ad(T) = [[R, 0], [[p]R, R]]``: ``(*, 4, 4) -> (*, 6, 6)``.

    Maps a twist ``(ω, v)`` in frame B to frame A, and equally a wrench ``(f, τ)``
    applied at B's origin to the equivalent wrench about A's origin, where
    ``T = T_AB``.
    """
    R = T[..., :3, :3]
    p = T[..., :3, 3]
    pR = mm(skew(p), R)
    zero = jnp.zeros_like(R)
    top = jnp.concatenate([R, zero], axis=-1)
    bottom = jnp.concatenate([pR, R], axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)


def revolute_screw(axis: jnp.ndarray, point: jnp.ndarray) -> jnp.ndarray:
    """Screw axis ``S = (ω, −ω × q)`` of a revolute joint: ``(*, 3), (*, 3) -> (*, 6)``."""
    return jnp.concatenate([axis, -jnp.cross(axis, point)], axis=-1)


def exp_twist(screw: jnp.ndarray, theta: jnp.ndarray) -> jnp.ndarray:
    """Matrix exponential ``exp([S] θ)``: screw ``(*, 6)``, theta ``(*)`` -> ``(*, 4, 4)``.

    General SE(3) exponential (revolute and prismatic screws alike). Near zero
    rotation the coefficients switch to Taylor series, so values and gradients are
    finite at θ = 0 and for pure translations.
    """
    theta = jnp.asarray(theta)
    w = screw[..., :3] * theta[..., None]
    v = screw[..., 3:] * theta[..., None]
    phi = safe_norm(w)
    a, b, c = sinc_coefficients(phi)
    W = skew(w)
    W2 = mm(W, W)
    eye = jnp.eye(3, dtype=W.dtype)
    R = eye + a[..., None, None] * W + b[..., None, None] * W2
    V = eye + b[..., None, None] * W + c[..., None, None] * W2
    p = jnp.einsum("...ij,...j->...i", V, v, precision=HIGHEST)
    return make_transform(R, p)


def _joint_exponentials(screws: jnp.ndarray, theta: jnp.ndarray) -> list[jnp.ndarray]:
    n = screws.shape[-2]
    return [exp_twist(screws[..., i, :], theta[..., i]) for i in range(n)]


def fk_space(screws: jnp.ndarray, M: jnp.ndarray, theta: jnp.ndarray) -> jnp.ndarray:
    """POE forward kinematics in the space frame.

    Args:
      screws: ``(*, n, 6)`` space-frame screw axes as (ω, v).
      M: ``(*, 4, 4)`` end-effector pose at θ = 0.
      theta: ``(*, n)`` joint angles (rad) or displacements (m).

    Returns:
      ``(*, 4, 4)`` pose ``exp([S₁]θ₁)···exp([Sₙ]θₙ) M``.
    """
    T = M
    for E in reversed(_joint_exponentials(screws, theta)):
        T = mm(E, T)
    return T


def space_jacobian(screws: jnp.ndarray, theta: jnp.ndarray) -> jnp.ndarray:
    """Space Jacobian ``J_s = [S₁, Ad(e^{[S₁]θ₁}) S₂, …]``: ``-> (*, 6, n)`` rows (ω, v)."""
    exps = _joint_exponentials(screws, theta)
    cols = [screws[..., 0, :]]
    T = exps[0]
    for i in range(1, screws.shape[-2]):
        cols.append(jnp.einsum("...ij,...j->...i", adjoint(T), screws[..., i, :], precision=HIGHEST))
        T = mm(T, exps[i])
    return jnp.stack(cols, axis=-1)


def point_jacobian(jac_space: jnp.ndarray, point: jnp.ndarray) -> jnp.ndarray:
    """Linear-velocity Jacobian of a point ``p`` moving with the last link.

    ``ṗ = ω × p + v = (J_v − [p] J_ω) θ̇``: ``(*, 6, n), (*, 3) -> (*, 3, n)``.
    """
    return jac_space[..., 3:, :] - mm(skew(point), jac_space[..., :3, :])


def joint_torques(jac_space: jnp.ndarray, point: jnp.ndarray, force: jnp.ndarray) -> jnp.ndarray:
    """Joint torques that apply fingertip ``force`` at ``point``: ``τ = J_sᵀ (p × f, f)``.

    Args:
      jac_space: ``(*, 6, n)`` space Jacobian at the posture.
      point: ``(*, 3)`` fingertip (contact) point in the space frame.
      force: ``(*, 3)`` force the finger applies, in the space frame.

    Returns:
      ``(*, n)`` joint torques (N·m for revolute joints).
    """
    wrench_moment_first = jnp.concatenate([jnp.cross(point, force), force], axis=-1)
    return jnp.einsum("...ji,...j->...i", jac_space, wrench_moment_first, precision=HIGHEST)


def actuator_efforts(torques: jnp.ndarray, coupling: jnp.ndarray) -> jnp.ndarray:
    """Actuator efforts by virtual work, ``e_a = Σ_j c_aj τ_j``.

    Args:
      torques: ``(*, n)`` joint torques.
      coupling: ``(*, a, n)`` coefficients ``c_aj = ∂θ_j/∂θ_a``.
    """
    return jnp.einsum("...aj,...j->...a", coupling, torques, precision=HIGHEST)


def rpy_matrix(rpy):
    """Rotation ``R_z(yaw) R_y(pitch) R_x(roll)`` of ``rpy = (roll, pitch, yaw)`` (rad), NumPy ``(3, 3)``."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx
