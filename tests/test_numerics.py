"""The numerics helpers that the hot paths rely on: sincos and materialise (float32, as the solvers run),
and the small dense solvers that keep LAPACK calls out of the compiled solvers."""

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp.model.contact import contact_frame, contact_normal
from jaxgrasp.model.grasp import sphere_grasp_matrix
from jaxgrasp.numerics import lu_rolled, lu_small, lu_solve_rolled, materialise, sincos, solve_small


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


@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize("n", [1, 2, 3, 6, 15])
def test_small_solvers_agree_with_lapack_and_pivot(n):
    rng = np.random.default_rng(n)
    A = rng.normal(size=(7, n, n))
    if n > 1:
        A[0, 0, 0] = 0.0  # unsolvable without a row exchange
        A[1, :, 0] *= 1e-9  # a tiny first column: the pivot must be the largest entry
    b, B = rng.normal(size=(7, n)), rng.normal(size=(7, n, 2))
    ref_b = np.linalg.solve(A, b[..., None])[..., 0]
    np.testing.assert_allclose(solve_small(jnp.asarray(A), jnp.asarray(b)), ref_b, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(jax.vmap(solve_small)(jnp.asarray(A), jnp.asarray(B)), np.linalg.solve(A, B),
                               rtol=1e-9, atol=1e-9)
    # The rolled form (one matrix, vmapped): the same factors, the same solutions.
    LU, perm = jax.vmap(lu_rolled)(jnp.asarray(A))
    LU_u, perm_u = lu_small(jnp.asarray(A))
    np.testing.assert_array_equal(perm, perm_u)
    np.testing.assert_allclose(LU, LU_u, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jax.vmap(lu_solve_rolled)(LU, perm, jnp.asarray(b)), ref_b, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(jax.vmap(lu_solve_rolled)(LU, perm, jnp.asarray(B)), np.linalg.solve(A, B),
                               rtol=1e-9, atol=1e-9)


def _lapack_calls(lowered) -> list:
    return re.findall(r"custom_call @(lapack_[A-Za-z0-9_]+)", lowered.as_text())


@pytest.mark.parametrize("config", ["apple.toml", "peach_search.toml", "peach_search_bilevel.toml", "peach_hand.toml"])
def test_compiled_solvers_hold_no_two_lapack_calls(config):
    """Two batched LAPACK calls running at once deadlock XLA:CPU's 2-thread pool (jax 0.10): a
    solver program may hold one (the equilibrium SVD, before the search), never more."""
    from jaxgrasp.pipeline.config import load_config
    from jaxgrasp.pipeline.solve import Settings, batch_solver, build_scenarios, scenario_keys
    from jaxgrasp.solvers import ipm

    cfg = load_config(Path(__file__).resolve().parents[1] / "experiments" / config)
    scenarios, spec = build_scenarios(cfg)
    S = scenarios.radius.shape[0]
    lowered = batch_solver(spec, Settings.from_config(cfg)).lower(scenario_keys(0, np.arange(S)), scenarios)
    assert len(_lapack_calls(lowered)) <= 1, _lapack_calls(lowered)
    G = jnp.asarray(np.random.default_rng(0).normal(size=(6, 9)), jnp.float32)
    pr = jax.tree.map(lambda a: a[None], ipm.build(G, jnp.zeros(6), 0.03, 0.5, 7.5, 3.5, 0.1))
    assert _lapack_calls(ipm.solve_batch.lower(pr)) == []


def test_a_map_in_threads_is_each_item_mapped_alone_in_order():
    """thread_map, as the layout quality's hulls use it: the results in the items' order, each the one ``fn`` gives
    that item alone; fewer than twice ``least`` items are mapped in the caller."""
    import threading

    from jaxgrasp.model.quality import ferrari_canny
    from jaxgrasp.numerics import thread_map

    rng = np.random.default_rng(3)
    Gs = [np.asarray(sphere_grasp_matrix(1.0, np.zeros(3), np.deg2rad([0, 120, 240]) + rng.normal(0, 0.2, 3)), float)
          for _ in range(40)]
    mus = rng.uniform(0.3, 0.8, 40)
    one = lambda i: ferrari_canny(Gs[i], mus[i])  # noqa: E731
    assert thread_map(one, range(40), least=4) == [one(i) for i in range(40)]
    where = thread_map(lambda i: threading.get_ident(), range(7), least=4)
    assert set(where) == {threading.get_ident()}
