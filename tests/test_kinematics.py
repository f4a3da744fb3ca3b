"""Kinematics against Modern Robotics and by defining identities, in float64."""

import jax
import jax.numpy as jnp
import modern_robotics as mr
import numpy as np
import pytest

from jaxgrasp.model import kinematics as K

pytestmark = pytest.mark.usefixtures("x64")


def random_chain(rng, n):
    w = rng.normal(size=(n, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    q = rng.normal(size=(n, 3)) * 0.1
    S = np.asarray(K.revolute_screw(jnp.asarray(w), jnp.asarray(q)))
    R = mr.MatrixExp3(mr.VecToso3(rng.normal(size=3)))
    M = mr.RpToTrans(R, rng.normal(size=3) * 0.1)
    return S, M


def random_transform(rng):
    return mr.RpToTrans(mr.MatrixExp3(mr.VecToso3(rng.normal(size=3))), rng.normal(size=3))


@pytest.mark.parametrize("n", [1, 2, 4, 6])
def test_fk_and_jacobian_match_modern_robotics(n):
    rng = np.random.default_rng(n)
    for _ in range(5):
        S, M = random_chain(rng, n)
        th = rng.uniform(-np.pi, np.pi, n)
        T = np.asarray(K.fk_space(jnp.asarray(S), jnp.asarray(M), jnp.asarray(th)))
        J = np.asarray(K.space_jacobian(jnp.asarray(S), jnp.asarray(th)))
        assert np.abs(T - mr.FKinSpace(M, S.T, th)).max() <= 1e-9
        assert np.abs(J - mr.JacobianSpace(S.T, th)).max() <= 1e-9


def test_prismatic_joint_matches_modern_robotics():
    S = np.array([[0, 0, 1, 0, 0, 0], [0, 0, 0, 0.6, 0.8, 0]], dtype=float)  # revolute + prismatic
    M = np.eye(4)
    th = np.array([0.7, 0.3])
    T = np.asarray(K.fk_space(jnp.asarray(S), jnp.asarray(M), jnp.asarray(th)))
    assert np.abs(T - mr.FKinSpace(M, S.T, th)).max() <= 1e-12


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_batched_shapes_agree_with_unbatched(batch):
    rng = np.random.default_rng(0)
    S, M = random_chain(rng, 3)
    th = rng.normal(size=batch + (3,))
    Sb = np.broadcast_to(S, batch + S.shape)
    Mb = np.broadcast_to(M, batch + M.shape)
    T = K.fk_space(jnp.asarray(Sb), jnp.asarray(Mb), jnp.asarray(th))
    J = K.space_jacobian(jnp.asarray(Sb), jnp.asarray(th))
    assert T.shape == batch + (4, 4) and J.shape == batch + (6, 3)
    flat = th.reshape(-1, 3)
    Tf = np.asarray(T).reshape(-1, 4, 4)
    for i in range(flat.shape[0]):
        assert np.allclose(Tf[i], mr.FKinSpace(M, S.T, flat[i]), atol=1e-12)
    Ad = K.adjoint(jnp.asarray(np.broadcast_to(random_transform(rng), batch + (4, 4))))
    assert Ad.shape == batch + (6, 6)


def test_adjoint_identity_and_against_modern_robotics():
    rng = np.random.default_rng(1)
    for _ in range(10):
        T = random_transform(rng)
        xi = rng.normal(size=6)
        lhs = T @ mr.MatrixExp6(mr.VecTose3(xi)) @ mr.TransInv(T)
        Ad = np.asarray(K.adjoint(jnp.asarray(T)))
        rhs = mr.MatrixExp6(mr.VecTose3(Ad @ xi))
        assert np.abs(lhs - rhs).max() <= 1e-9
        assert np.abs(Ad - mr.Adjoint(T)).max() <= 1e-12


def test_adjoint_maps_wrench_force_first():
    """A force f at B's origin is (f, p × R f) about A's origin: Ad serves wrenches (f, τ) too."""
    rng = np.random.default_rng(2)
    T = random_transform(rng)
    f = rng.normal(size=3)
    w = np.asarray(K.adjoint(jnp.asarray(T))) @ np.concatenate([f, np.zeros(3)])
    R, p = T[:3, :3], T[:3, 3]
    assert np.allclose(w, np.concatenate([R @ f, np.cross(p, R @ f)]), atol=1e-12)


def test_exp_twist_matches_matrix_exponential_and_small_angles():
    # Reference: scipy's expm of [S]θ (Modern Robotics' MatrixExp6 rounds |ωθ| < 1e-6 to 0).
    from scipy.linalg import expm

    rng = np.random.default_rng(3)
    for theta in [1.3, 1e-2, 1e-4, 1e-9, 0.0]:
        S = rng.normal(size=6)
        S[:3] /= np.linalg.norm(S[:3])
        E = np.asarray(K.exp_twist(jnp.asarray(S), jnp.asarray(theta)))
        assert np.abs(E - expm(mr.VecTose3(S * theta))).max() <= 1e-12


def test_exp_twist_gradient_finite_at_zero():
    S = jnp.array([0.0, 0.0, 1.0, 0.1, 0.2, 0.0])
    g = jax.jacfwd(lambda t: K.exp_twist(S, t))(0.0)
    gr = jax.grad(lambda t: jnp.sum(K.exp_twist(S, t) ** 2))(0.0)
    assert np.all(np.isfinite(np.asarray(g))) and np.isfinite(float(gr))
    # d/dθ exp([S]θ) at 0 is [S].
    expect = np.zeros((4, 4))
    expect[:3, :3] = np.asarray(K.skew(S[:3]))
    expect[:3, 3] = np.asarray(S[3:])
    assert np.allclose(np.asarray(g), expect, atol=1e-12)


def test_joint_torques_virtual_work():
    """τ·δθ equals the work f·δp of the fingertip force over a small joint motion."""
    rng = np.random.default_rng(4)
    S, M = random_chain(rng, 4)
    th = rng.normal(size=4)
    f = rng.normal(size=3)
    S_, M_ = jnp.asarray(S), jnp.asarray(M)
    p = lambda t: K.fk_space(S_, M_, t)[:3, 3]  # noqa: E731
    tau = np.asarray(K.joint_torques(K.space_jacobian(S_, jnp.asarray(th)), p(jnp.asarray(th)), jnp.asarray(f)))
    eps = 1e-6
    for j in range(4):
        d = np.zeros(4)
        d[j] = eps
        dp = (np.asarray(p(jnp.asarray(th + d))) - np.asarray(p(jnp.asarray(th - d)))) / (2 * eps)
        assert abs(tau[j] - f @ dp) <= 1e-7


def test_actuator_efforts_virtual_work_with_coupling():
    """e_a = Σ_j c_j τ_j equals the work f·dp/dθ_a when θ = c θ_a + offset."""
    rng = np.random.default_rng(5)
    S, M = random_chain(rng, 3)
    c = np.array([1.0, 1.3, 0.7])
    off = np.array([0.0, -0.05, 0.1])
    a = 0.4
    f = rng.normal(size=3)
    S_, M_ = jnp.asarray(S), jnp.asarray(M)
    p = lambda a: np.asarray(K.fk_space(S_, M_, jnp.asarray(c * a + off))[:3, 3])  # noqa: E731
    th = jnp.asarray(c * a + off)
    tau = K.joint_torques(K.space_jacobian(S_, th), jnp.asarray(p(a)), jnp.asarray(f))
    e = float(K.actuator_efforts(tau, jnp.asarray(c[None, :]))[0])
    eps = 1e-6
    assert abs(e - f @ (p(a + eps) - p(a - eps)) / (2 * eps)) <= 1e-7
