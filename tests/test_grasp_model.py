"""Contacts, grasp matrix, exact equilibrium, objectives and quality, in float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp.model import objectives as O
from jaxgrasp.model import quality as Q
from jaxgrasp.model.contact import contact_frame, contact_normal, contact_pos
from jaxgrasp.model.grasp import (
    continuous_equilibrium,
    equilibrium,
    grasp_matrix,
    sphere_grasp_matrix,
    sphere_internal_forces,
    sphere_layouts_batch_last,
)
from jaxgrasp.model.problem import continuous_null_basis

pytestmark = pytest.mark.usefixtures("x64")


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_contact_frame_is_right_handed_and_points_inward(batch):
    rng = np.random.default_rng(0)
    lat = rng.uniform(-1.4, 1.4, batch)
    lon = rng.uniform(-3, 3, batch)
    R = np.asarray(contact_frame(lat, lon))
    assert R.shape == batch + (3, 3)
    n = np.asarray(contact_normal(lat, lon))
    assert np.allclose(np.einsum("...ji,...jk->...ik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[..., :, 2], -n)  # z into the fruit
    assert np.allclose(R[..., :, 0], np.stack([-np.sin(lon), np.cos(lon), 0 * lon], -1))  # x east


@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
def test_grasp_matrix_equals_explicit_sum_of_forces_and_moments(batch):
    rng = np.random.default_rng(1)
    k = 4
    lat = rng.uniform(-1.2, 1.2, batch + (k,))
    lon = rng.uniform(-3, 3, batch + (k,))
    r = 0.05
    p = np.asarray(contact_pos(r, lat, lon))
    R = np.asarray(contact_frame(lat, lon))
    G = np.asarray(grasp_matrix(jnp.asarray(p), jnp.asarray(R)))
    assert G.shape == batch + (6, 3 * k)
    f = rng.normal(size=batch + (k, 3))
    F = np.einsum("...kij,...kj->...ki", R, f)  # fruit frame
    expect = np.concatenate([F.sum(-2), np.cross(p, F).sum(-2)], -1)
    got = np.einsum("...ij,...j->...i", G, f.reshape(batch + (3 * k,)))
    assert np.allclose(got, expect, atol=1e-12)
    # The closed form the searched-layout evaluation uses: the same matrix.
    Gs = np.asarray(sphere_grasp_matrix(r, jnp.asarray(lat), jnp.asarray(lon)))
    assert Gs.shape == G.shape and np.allclose(Gs, G, atol=1e-12)


def test_equilibrium_basis_is_exact_and_orthonormal():
    rng = np.random.default_rng(2)
    lat, lon = np.array([0.1, -0.2, 0.5]), np.array([0.0, 2.0, 4.0])
    G = grasp_matrix(contact_pos(0.06, lat, lon), contact_frame(lat, lon))
    w = jnp.asarray(rng.normal(size=6))
    eq = equilibrium(G, w)
    assert eq.basis.shape == (9, 3) and not bool(eq.degenerate)
    assert np.allclose(np.asarray(eq.basis.T @ eq.basis), np.eye(3), atol=1e-12)
    assert np.allclose(np.asarray(G @ eq.basis), 0, atol=1e-12)
    for lam in rng.normal(size=(5, 3)):
        assert np.allclose(np.asarray(G @ (eq.particular + eq.basis @ lam)), np.asarray(w), atol=1e-10)
    assert float(eq.residual) < 1e-10


def test_two_contacts_cannot_twist_about_their_axis():
    """An antipodal pair has rank 5: a torque about the line joining them is outside range(G)."""
    lat, lon = np.array([0.0, 0.0]), np.array([0.0, np.pi])
    G = grasp_matrix(contact_pos(0.05, lat, lon), contact_frame(lat, lon))
    ok = equilibrium(G, jnp.array([0.0, 0, 1, 0, 0, 0]))
    bad = equilibrium(G, jnp.array([0.0, 0, 0, 0.1, 0, 0]))  # torque about x, the contact axis
    assert ok.basis.shape == (6, 1) and float(ok.residual) < 1e-12
    assert float(bad.residual) == pytest.approx(0.1)


def test_coincident_contacts_are_degenerate():
    lat, lon = np.array([0.3, 0.3, 0.3]), np.array([1.0, 1.0, 1.0])
    G = grasp_matrix(contact_pos(0.05, lat, lon), contact_frame(lat, lon))
    assert bool(equilibrium(G, jnp.zeros(6)).degenerate)


def _layouts(n, k, radius, seed):
    rng = np.random.default_rng(seed)
    lat, lon = rng.uniform(-1.3, 1.3, (n, k)), rng.uniform(-np.pi, np.pi, (n, k))
    G = grasp_matrix(contact_pos(radius, lat, lon), contact_frame(lat, lon))
    return np.asarray(G), rng.normal(size=(n, 6))


@pytest.mark.parametrize("radius", [0.001, 0.04])
def test_continuous_equilibrium_matches_the_svd_in_float64_and_beats_it_in_float32(radius):
    """The searched-layout path (Gram–Schmidt, no SVD) against the SVD path, both at f64 and f32."""
    G, w = _layouts(500, 4, radius, 3)
    eq = equilibrium(jnp.asarray(G), jnp.asarray(w))
    assert eq.particular.dtype == jnp.float64
    ref_p, ref_N = np.asarray(eq.particular), np.asarray(continuous_null_basis(eq.basis))
    p, N, res, deg = continuous_equilibrium(jnp.asarray(G), jnp.asarray(w))
    assert np.allclose(p, ref_p, rtol=1e-9, atol=1e-9 * np.abs(ref_p).max())
    assert np.allclose(N, ref_N, atol=1e-9) and not bool(deg.any()) and float(res.max()) < 1e-9
    G32, w32 = jnp.asarray(G, jnp.float32), jnp.asarray(w, jnp.float32)
    p, N, _, _ = continuous_equilibrium(G32, w32)
    eq = equilibrium(G32, w32)
    scale = np.abs(ref_p).max(-1, keepdims=True)
    err_new = (np.abs(np.asarray(p) - ref_p) / scale).max()
    err_svd = (np.abs(np.asarray(eq.particular) - ref_p) / scale).max()
    assert err_new < 1e-5 and err_new < err_svd
    assert np.abs(np.asarray(N) - ref_N).max() < 1e-5
    assert np.abs(np.asarray(G32 @ N)).max() < 1e-5


def test_continuous_equilibrium_flags_coincident_contacts_and_refuses_two():
    lat, lon = np.array([0.3, 0.3, 0.3]), np.array([1.0, 1.0, 1.0])
    G = grasp_matrix(contact_pos(0.05, lat, lon), contact_frame(lat, lon))
    assert bool(continuous_equilibrium(jnp.asarray(G, jnp.float32), jnp.zeros(6))[3])
    lat, lon = np.array([0.0, 0.0]), np.array([0.0, np.pi])
    with pytest.raises(ValueError, match=">= 3 contacts"):
        continuous_equilibrium(grasp_matrix(contact_pos(0.05, lat, lon), contact_frame(lat, lon)), jnp.zeros(6))


@pytest.mark.parametrize("radius", [0.001, 0.04])
def test_three_contacts_internal_forces_span_the_null_space_and_give_the_same_basis(radius):
    """The squeeze forces between three contacts are null vectors of G and span null(G);
    given them, continuous_equilibrium returns the same particular solution and basis."""
    rng = np.random.default_rng(7)
    n = 300
    lat, lon, w = rng.uniform(-1.3, 1.3, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 3)), rng.normal(size=(n, 6))
    G = sphere_grasp_matrix(radius, jnp.asarray(lat), jnp.asarray(lon))
    B = jnp.moveaxis(sphere_internal_forces(lat.T, lon.T), -1, 0)  # (n, 9, 3)
    assert np.abs(np.asarray(G @ B)).max() < 1e-13
    assert np.all(np.linalg.matrix_rank(np.asarray(B)) == 3)
    G_last, B_last = sphere_layouts_batch_last(radius, lat.T, lon.T)  # one table, batch-last
    assert np.array_equal(np.asarray(G_last), np.moveaxis(np.asarray(G), 0, -1))
    assert np.array_equal(np.moveaxis(np.asarray(B_last), -1, 0), np.asarray(B))
    assert sphere_layouts_batch_last(radius, np.zeros((4, 2)), np.zeros((4, 2)))[1] is None
    ref, got = continuous_equilibrium(G, w), continuous_equilibrium(G, w, null_span=B)
    assert np.allclose(got[0], ref[0], atol=1e-12) and np.allclose(got[1], ref[1], atol=1e-10)
    assert np.array_equal(got[3], ref[3]) and float(got[2].max()) < 1e-9
    G32, B32 = G.astype(jnp.float32), B.astype(jnp.float32)
    ref32, got32 = continuous_equilibrium(G32, w.astype(np.float32)), continuous_equilibrium(G32, w.astype(np.float32), null_span=B32)
    assert np.abs(np.asarray(got32[1]) - np.asarray(ref[1])).max() < 1e-5
    assert np.abs(np.asarray(got32[1]) - np.asarray(ref32[1])).max() < 1e-5
    assert np.abs(np.asarray(G32 @ got32[1])).max() < 1e-5
    with pytest.raises(ValueError, match="for 3 contacts"):
        sphere_internal_forces(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="null_span must hold 3 null vectors of length 9"):
        continuous_equilibrium(G, w, null_span=B[:, :, :2])


def test_objectives_values():
    f = jnp.array([[0.0, 0.0, 2.0], [0.3, 0.4, 1.0]])
    assert float(O.grasping_force(f, jnp.array([1.0, 2.0]))) == pytest.approx(4.0 + 2.0)
    mu = 0.5
    a = np.arctan(mu)
    b = np.arctan2(0.5, 1.0)  # on the cone's edge: Φ_i = 0
    assert float(O.stability(f, mu)) == pytest.approx(0.5 * (-1.0 + (b - a) / (b + a)))
    assert float(O.stability(jnp.array([[0.5, 0.0, 1.0]]), mu)) == pytest.approx(0.0, abs=1e-12)
    g = O.contact_violations(f, mu, 3.5, 7.5, 0.5)
    assert np.allclose(np.asarray(g[1]), [0.5 - 0.5, 0.5 - 3.5, 1.0 - 7.5, 0.5 - 1.0])


@pytest.mark.parametrize("f", [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [1e-9, 0.0, 1.0], [0.3, -0.2, 0.0], [0.2, 0.1, 1.5]])
def test_phi_gradient_finite_and_matches_finite_differences(f):
    f = jnp.array([f])
    phi = lambda x: O.stability(x, 0.51)  # noqa: E731
    g = np.asarray(jax.grad(phi)(f))
    assert np.all(np.isfinite(g)) and np.isfinite(float(phi(f)))
    ft = float(jnp.linalg.norm(f[0, :2]))
    if ft > 1e-6 and abs(float(f[0, 2])) > 1e-6:  # smooth there: check against central differences
        eps = 1e-6
        for i in range(3):
            d = np.zeros((1, 3))
            d[0, i] = eps
            fd = (float(phi(f + d)) - float(phi(f - d))) / (2 * eps)
            assert g[0, i] == pytest.approx(fd, rel=1e-5, abs=1e-8)
    if ft == 0 and float(f[0, 2]) > 0:  # along the normal: Φ is smallest, gradient along f_z is 0
        assert g[0, 2] == pytest.approx(0.0, abs=1e-12)


def test_tangential_norm_gradient_zero_at_origin():
    g = jax.grad(lambda x: O.tangential(x))(jnp.zeros(3))
    assert np.all(np.asarray(g) == 0)


def equator(k, r=0.05):
    lat = np.zeros(k)
    lon = 2 * np.pi * np.arange(k) / k
    return np.asarray(grasp_matrix(contact_pos(r, lat, lon), contact_frame(lat, lon)))


def test_force_closure_on_hand_computable_grasps():
    # Antipodal pair with friction, point contacts: no torque about the joining line -> not closure.
    assert not Q.force_closure(equator(2), 0.5, length_scale=0.05)
    assert Q.ferrari_canny(equator(2), 0.5, length_scale=0.05) == 0.0
    # Frictionless contacts on a sphere push through the centre: never closure.
    assert not Q.force_closure(equator(2), 0.0, length_scale=0.05)
    assert not Q.force_closure(equator(4), 0.0, length_scale=0.05)
    # Three contacts at 120° with friction: closure, and ε grows with μ.
    e1 = Q.ferrari_canny(equator(3), 0.3, length_scale=0.05)
    e2 = Q.ferrari_canny(equator(3), 0.8, length_scale=0.05)
    assert 0 < e1 < e2


def test_ferrari_canny_is_the_support_function_minimum():
    """ε = min over unit directions u of max_j u·w_j; check the hull answer against sampled u."""
    G = equator(3)
    eps = Q.ferrari_canny(G, 0.5, num_edges=8, length_scale=0.05)
    W = Q.primitive_wrenches(G, 0.5, 8, 0.05)
    u = np.random.default_rng(0).normal(size=(20000, 6))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    h = (u @ W.T).max(axis=1)
    assert h.min() >= eps - 1e-9  # no direction has a closer supporting plane
    assert h.min() <= eps * 1.5  # and sampling gets close to it


def test_ferrari_canny_invariant_to_rotating_the_layout():
    lat = np.zeros(3)
    lon = 2 * np.pi * np.arange(3) / 3
    G1 = grasp_matrix(contact_pos(0.05, lat, lon), contact_frame(lat, lon))
    G2 = grasp_matrix(contact_pos(0.05, lat, lon + 0.4), contact_frame(lat, lon + 0.4))
    e1 = Q.ferrari_canny(G1, 0.5, 16, 0.05)
    e2 = Q.ferrari_canny(G2, 0.5, 16, 0.05)
    assert e1 == pytest.approx(e2, rel=0.05)  # cone linearisation rotates with the layout


def test_sigma_min_is_scale_free_with_radius_scaling():
    s1 = float(Q.sigma_min(jnp.asarray(equator(3, 0.03)), 0.03))
    s2 = float(Q.sigma_min(jnp.asarray(equator(3, 0.08)), 0.08))
    assert s1 == pytest.approx(s2, rel=1e-9) and s1 > 0


@pytest.mark.parametrize("search", [False, True])
def test_evaluation_asks_for_full_precision_products(search):
    """No matrix product in the compiled evaluation may run at JAX's default precision (TF32 on
    NVIDIA GPUs); the check reads the lowered program, so it holds on CPU too."""
    from jaxgrasp.model import problem as P
    from jaxgrasp.model.hand import finger_effort_map, load_hand

    sc = P.make_scenario(radius=0.04, mass=0.1, friction=0.5, grasp_limit=7.5, manipulation_limit=3.5,
                         wrench=[0, 0, 1.0, 0, 0, 0], lat=np.zeros(3), lon=np.radians([0, 120, 240]),
                         lat_bounds=(-1.0, 1.0), lon_bounds=(-np.pi, np.pi))
    spec = P.Spec(num_contacts=3, search_layout=search)
    X = jnp.zeros((4, spec.num_vars))
    progs = [jax.jit(lambda X: P.evaluate_population(X, sc, P.prepare(sc), spec)).lower(X).as_text()]
    h = load_hand("rh56dfx")
    progs.append(jax.jit(lambda a: finger_effort_map(h, 0, a, jnp.eye(3), jnp.eye(3))).lower(jnp.zeros(2)).as_text())
    for txt in progs:
        dots = [line for line in txt.splitlines() if "dot_general" in line]
        assert dots and all("HIGHEST" in line for line in dots), [d[:160] for d in dots if "HIGHEST" not in d]


def test_searched_layout_evaluation_matches_the_per_contact_formulas():
    """A searched layout's evaluation, batched and per individual, against the same quantities built
    from the contact, grasp and objectives formulas."""
    from jaxgrasp.model import problem as P
    from jaxgrasp.model.contact import angular_separation

    emap = np.random.default_rng(0).normal(size=(3, 2, 3)) * 0.02  # actuator efforts per newton (any map)
    sc = P.make_scenario(radius=0.035, mass=0.12, friction=0.45, grasp_limit=7.5, manipulation_limit=3.5,
                         wrench=[0.1, -0.3, 1.2, 0.01, -0.02, 0.005], lat=np.zeros(3), lon=np.zeros(3),
                         lat_bounds=(-1.2, 1.2), lon_bounds=(-np.pi, np.pi), min_separation=0.5,
                         effort_map=emap, effort_limit=np.array([[0.05, np.inf]] * 3))
    spec = P.Spec(num_contacts=3, num_actuators=emap.shape[1], search_layout=True)
    lo, hi = (np.asarray(v) for v in P.bounds(sc, spec))
    X = lo + (hi - lo) * np.random.default_rng(3).uniform(size=(64, spec.num_vars))
    X[0, 6:] = 0.0  # λ = 0: the minimum-norm forces

    def reference(x):
        lat, lon, lam = x[:3], x[3:6], x[6:]
        G = grasp_matrix(contact_pos(sc.radius, lat, lon), contact_frame(lat, lon))
        part, basis, res, degen = continuous_equilibrium(G, sc.wrench)
        fc = (part + basis @ lam).reshape(3, 3)
        g_act = jnp.where(jnp.isinf(sc.effort_limit), -1.0,
                          jnp.abs(jnp.einsum("kaj,kj->ka", sc.effort_map, fc)) - sc.effort_limit)
        sep = angular_separation(contact_normal(lat, lon))[jnp.triu_indices(3, 1)]
        g = jnp.concatenate([O.contact_violations(fc, sc.friction, sc.manipulation_limit, sc.grasp_limit,
                                                  sc.min_normal).reshape(-1), g_act.reshape(-1),
                             (res - spec.range_tol * (1 + jnp.linalg.norm(sc.wrench)))[None],
                             jnp.where(degen, 1.0, -1.0)[None], sc.min_separation - sep])
        ff = jnp.einsum("kij,kj->ki", contact_frame(lat, lon), fc)
        return (jnp.stack([O.grasping_force(fc, sc.weights), O.stability(fc, sc.friction)]), g, fc, ff,
                jnp.linalg.norm(G @ (part + basis @ lam) - sc.wrench))

    eq = P.prepare(sc)

    @jax.jit  # one compilation for all three (op-by-op dispatch took 20 s)
    def all_three(X):
        with jax.default_matmul_precision("highest"):
            ref = jax.vmap(reference)(X)
        return (ref, O.total_violation(ref[1]), P.evaluate_population(X, sc, eq, spec),
                jax.vmap(lambda x: P.evaluate(x, sc, eq, spec))(X))

    ref, ref_cv, pop, one = jax.tree.map(np.asarray, all_three(X))
    assert pop.constraints.shape == (64, spec.num_constraints)
    for got in (pop, one):
        for a, b in zip((got.objectives, got.constraints, got.force_contact, got.force_fruit), ref[:4]):
            np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-5)
        np.testing.assert_allclose(got.cv, ref_cv, rtol=2e-5, atol=2e-5)
        assert got.residual.max() < 1e-5 and ref[4].max() < 1e-5
        np.testing.assert_array_equal(got.lat, np.asarray(X[:, :3]))
    assert (np.asarray(ref[1]) > 0).any() and (np.asarray(ref[1]) < 0).any()  # met and violated constraints
