"""The numerics helpers that the hot paths rely on: sincos and materialise (float32, as the solvers run)."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.model.contact import contact_frame, contact_normal
from jaxgrasp.model.grasp import sphere_grasp_matrix
from jaxgrasp.numerics import materialise, sincos


def test_sincos_float32_within_one_ulp_of_float64_and_exact_derivative():
    rng = np.random.default_rng(0)
    for lim in (np.pi / 2, np.pi, 100.0, 1e5):
        x = rng.uniform(-lim, lim, 200_000).astype(np.float32)
        s, c = jax.jit(sincos)(x)
        assert s.dtype == c.dtype == jnp.float32
        x64 = x.astype(np.float64)
        assert np.abs(np.asarray(s, np.float64) - np.sin(x64)).max() < 1e-7, lim
        assert np.abs(np.asarray(c, np.float64) - np.cos(x64)).max() < 1e-7, lim
    # Quadrant edges, tiny and non-finite values.
    edge = np.float32([0.0, np.pi / 4, np.pi / 2, -np.pi / 2, np.pi, -np.pi, 3 * np.pi / 4, 1e-30, -1e-30])
    s, c = sincos(edge)
    np.testing.assert_allclose(s, np.sin(edge.astype(np.float64)), atol=1e-7)
    np.testing.assert_allclose(c, np.cos(edge.astype(np.float64)), atol=1e-7)
    assert np.isnan(np.asarray(sincos(np.float32([np.nan, np.inf, -np.inf])))).all()
    # Exact derivative (cos, −sin), also through jit and vmap.
    xs = jnp.linspace(-4.0, 4.0, 33, dtype=jnp.float32)
    ds = jax.jit(jax.vmap(jax.grad(lambda t: sincos(t)[0])))(xs)
    dc = jax.vmap(jax.grad(lambda t: sincos(t)[1]))(xs)
    np.testing.assert_allclose(ds, np.cos(np.float64(xs)), atol=2e-7)
    np.testing.assert_allclose(dc, -np.sin(np.float64(xs)), atol=2e-7)


def test_contact_geometry_in_float32_matches_float64_trigonometry():
    rng = np.random.default_rng(1)
    lat = rng.uniform(-1.5, 1.5, (64, 3)).astype(np.float32)
    lon = rng.uniform(-np.pi, np.pi, (64, 3)).astype(np.float32)
    la, lo = lat.astype(np.float64), lon.astype(np.float64)
    n = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], -1)
    np.testing.assert_allclose(jax.jit(contact_normal)(lat, lon), n, atol=3e-7)
    R = np.asarray(jax.jit(contact_frame)(lat, lon), np.float64)
    np.testing.assert_allclose(R[..., 2], -n, atol=3e-7)
    np.testing.assert_allclose(np.einsum("...ji,...jk->...ik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    G = np.asarray(jax.jit(lambda a, b: sphere_grasp_matrix(0.01, a, b))(lat, lon), np.float64)
    np.testing.assert_allclose(G[..., :3, 0::3], R[..., 0].swapaxes(-1, -2), atol=3e-7)


def test_materialise_keeps_values_and_its_product_survives_compilation():
    x = jnp.arange(12.0, dtype=jnp.float32).reshape(4, 3)
    a, b = materialise(jnp.sin(x), x + 1)
    np.testing.assert_array_equal(a, jnp.sin(x))
    np.testing.assert_array_equal(b, x + 1)
    (c,) = materialise(x * 2)
    np.testing.assert_array_equal(c, x * 2)
    # The mechanism: a product XLA does not simplify away, so the values are written once.
    hlo = jax.jit(lambda t: materialise(jnp.cos(t) * 3)[0] + 1).lower(x).compile().as_text()
    if jax.default_backend() == "cpu":
        assert " dot(" in hlo or "dot_general" in hlo or "custom-call" in hlo
