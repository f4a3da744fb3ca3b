"""The batched JAX interior point (jaxgrasp.solvers.ipm) against cvxpy + Clarabel, and its own proofs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as hst

from jaxgrasp.model.layout import layout_grasp
from jaxgrasp.solvers import ipm, ipm_rows
from jaxgrasp.solvers.certificate import certify

pytestmark = pytest.mark.usefixtures("x64")


def cases(k, n, seed):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        lat = rng.uniform(-0.5, 0.5, k)
        lon = np.sort(rng.uniform(0, 2 * np.pi, k)) + np.arange(k) * 0.3
        r = rng.uniform(0.02, 0.06)
        w = np.concatenate([rng.normal(0, 2, 3), rng.normal(0, 0.05, 3)])
        G = np.asarray(layout_grasp(jnp.asarray(r), jnp.asarray(lat), jnp.asarray(lon))[2], float)
        out.append(dict(G=G, w=w, r=r, mu=rng.uniform(0.3, 0.9), fg=rng.uniform(3, 10), fm=rng.uniform(1, 5),
                        fmin=rng.uniform(0, 0.5)))
    return out


def batch(cs):
    probs = [ipm.build(c["G"], c["w"], c["r"], c["mu"], c["fg"], c["fm"], c["fmin"]) for c in cs]
    return jax.tree.map(lambda *a: jnp.stack(a), *probs)


@pytest.mark.parametrize("k", [3, 5])
def test_same_verdict_and_optimum_as_clarabel_with_its_own_bound_and_farkas_proof(k):
    cs = cases(k, 12, 40 + k)
    sol = ipm.solve_batch(batch(cs))
    statuses = {0: 0, 1: 0}
    for j, c in enumerate(cs):
        ref = certify(c["G"], c["w"], c["mu"], c["fg"], c["fm"], c["fmin"], diagnose=False)
        st = int(sol.status[j])
        assert st == (0 if ref.status == "optimal" else 1), (j, st, ref.status)
        statuses[st] += 1
        if st == 0:
            psi, bound = float(sol.psi[j]), float(sol.bound[j])
            assert psi == pytest.approx(ref.psi_star, rel=1e-6, abs=1e-8)
            assert bound <= psi + 1e-9 and psi - bound <= 1e-6 * max(1.0, psi)  # the dual bound proves the optimum
            assert float(sol.residual[j]) < 1e-7 and float(sol.cone_violation[j]) < 1e-7
        else:
            assert float(sol.bound[j]) > 0  # the Farkas margin: no feasible force exists
    assert statuses[0] and statuses[1]  # both verdicts exercised


def test_a_scenario_solves_the_same_alone_and_in_a_batch():
    cs = cases(3, 6, 7)
    full = ipm.solve_batch(batch(cs))
    j = int(np.flatnonzero(np.asarray(full.status) == 0)[0])
    one = ipm.solve_batch(batch(cs[j:j + 1]))
    assert int(one.status[0]) == 0
    # The same answer to the method's tolerance (1e-9): XLA may round a batch of one otherwise.
    assert float(one.psi[0]) == pytest.approx(float(full.psi[j]), rel=1e-7)
    np.testing.assert_allclose(np.asarray(one.force[0, :, 2]), np.asarray(full.force[j, :, 2]), rtol=1e-5, atol=1e-7)


def test_a_batchs_stragglers_gathered_or_in_one_loop_get_the_same_answers():
    """A batch iterated in one loop (the default) and with its stragglers gathered into sub-batches
    (``compact=True``): the same verdicts and optima at 64 scenarios, where gathering starts."""
    pr = batch(cases(3, 64, 5))
    gathered, looped = (jax.tree.map(np.asarray, ipm.solve_batch(pr, compact=c)) for c in (True, False))
    assert set(gathered.status) == {0, 1} and list(gathered.status) == list(looped.status)
    opt = gathered.status == 0
    np.testing.assert_allclose(gathered.psi[opt], looped.psi[opt], rtol=1e-7)  # both proven to the method's tolerance
    np.testing.assert_allclose(gathered.force[opt], looped.force[opt], rtol=1e-4, atol=1e-6)


def test_a_wrench_outside_range_g_gets_a_ray():
    k = 2
    lat, lon = np.zeros(k), np.array([0.0, np.pi])
    G = np.asarray(layout_grasp(jnp.asarray(0.03), jnp.asarray(lat), jnp.asarray(lon))[2], float)
    # Two antipodal contacts on the x axis cannot exert a torque about x.
    sol = ipm.solve_batch(batch([dict(G=G, w=np.array([0, 0, 0, 0.05, 0, 0]), r=0.03, mu=0.5, fg=7.5, fm=3.5,
                                      fmin=0.0)]))
    assert int(sol.status[0]) == 1 and float(sol.bound[0]) > 0 and float(sol.range_residual[0]) > 1e-3
    assert "range(G)" in ipm.reason(np.asarray(sol.groups[0]), True)
    # The ray's margin, recomputed here from G and w alone (torque rows over the radius, the box of every feasible
    # force |f_x|, |f_y| ≤ f_m, 0 ≤ f_z ≤ f_g): min over the box of yᵀ(w − G x) > 0, so no force can produce w.
    s = np.r_[np.ones(3), np.full(3, 1 / 0.03)]
    Gs, ws = G * s[:, None], np.array([0, 0, 0, 0.05, 0, 0]) * s
    y = ws - Gs @ np.linalg.lstsq(Gs, ws, rcond=None)[0]
    c = Gs.T @ y
    lo, hi = np.tile([-3.5, -3.5, 0.0], k), np.tile([3.5, 3.5, 7.5], k)
    margin = y @ ws - np.sum(np.maximum(c * lo, c * hi))
    assert margin > 0 and float(sol.bound[0]) == pytest.approx(margin, rel=1e-6)


def test_rows_certified_in_batch_give_clarabels_verdicts_optima_and_reasons():
    """Every reason of the relaxation chain, and optimal rows, with and without actuator limits."""
    from pathlib import Path

    from jaxgrasp.pipeline.config import load_config
    from jaxgrasp.pipeline.solve import build_scenarios, certificates

    cfg = load_config(Path(__file__).resolve().parents[1] / "experiments" / "peach_hand.toml")
    sc, _ = build_scenarios(cfg)  # 3 stages, the RH56's effort maps and limits
    sc = jax.tree.map(np.asarray, sc)
    pick = lambda i, **kw: jax.tree.map(lambda a: a[i].copy(), sc)._replace(**kw)  # noqa: E731
    rows = [pick(0), pick(1), pick(2),
            pick(1, friction=np.float64(0.0)),  # torque about z without friction: cones
            pick(1, grasp_limit=np.float64(1.0)),  # bruise limits
            pick(0, min_normal=np.float64(8.0), grasp_limit=np.float64(7.5),
                 effort_limit=np.full_like(sc.effort_limit[0], np.inf)),  # f_min above f_g
            pick(1, effort_limit=sc.effort_limit[1] * 0.02)]  # actuators
    batch_sc = jax.tree.map(lambda *a: np.stack(a), *rows)
    G = np.asarray(jax.vmap(lambda r, a, b: layout_grasp(r, a, b)[2])(batch_sc.radius, batch_sc.lat, batch_sc.lon))
    got = certificates(G, batch_sc, "jax")
    ref = certificates(G, batch_sc, "clarabel")
    assert list(got[0]) == list(ref[0]), (got[0], ref[0])
    assert set(got[3]) == {"jax interior point"} and set(ref[3]) == {"clarabel"}  # which prover answered
    assert list(got[2]) == list(ref[2])
    for a, b, st in zip(got[1], ref[1], got[0]):
        if st == "optimal":
            assert a == pytest.approx(b, rel=1e-6, abs=1e-8)
    assert list(got[0][:3]) == ["optimal"] * 3 and set(got[0][3:]) == {"infeasible"}
    assert [r.split()[0] for r in got[2][3:]] == ["no", "bruise", "min_normal", "actuator"]


def test_min_max_normal_force_reproduces_grasp_mod():
    """Vanderbei's grasp.mod (SPEC §6): five contacts on a paraboloid, μ = 0.3, published optimum 0.49109288
    (Clarabel: 0.49108895). Limits of 10 N are far above the optimum's forces, so they do not change it."""
    from jaxgrasp.solvers.certificate import grasp_mod

    ref, _ = grasp_mod()
    j = np.arange(1, 6)
    px, py = 0.3 + np.cos(2 * np.pi * j / 5), np.sin(2 * np.pi * j / 5)
    V = np.stack([-2 * px, -2 * py, np.ones(5)], 1)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    X = np.cross([0.0, 0.0, 1.0], V)
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    from jaxgrasp.model.grasp import grasp_matrix

    R = np.stack([X, np.cross(V, X), V], axis=-1)
    G = np.asarray(grasp_matrix(jnp.asarray(np.stack([px, py, px**2 + py**2], 1)), jnp.asarray(R)))
    pr = ipm.build(G, np.array([0, 0, 1.0, 0, 0, 0]), 1.0, 0.3, 10.0, 10.0, 0.0, objective="max_normal")
    sol = ipm.solve_batch(jax.tree.map(lambda a: a[None], pr))
    assert int(sol.status[0]) == 0
    assert float(sol.psi[0]) == pytest.approx(ref, rel=1e-7)
    assert float(sol.psi[0]) == pytest.approx(0.49109288, rel=1e-4)
    # The dual bound is valid, and for this linear objective looser than for Ψ (measured 1.2e-4 relative).
    assert float(sol.bound[0]) <= float(sol.psi[0]) + 1e-9 and float(sol.psi[0]) - float(sol.bound[0]) < 1e-3 * ref
    assert float(np.max(np.asarray(sol.force[0, :, 2]))) == pytest.approx(ref, rel=1e-7)


# derandomize: the same 40 examples on every run (the 10^4-scenario benchmark explores further).
@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=hst.integers(0, 2**31 - 1), k=hst.sampled_from([3, 4]))
@example(seed=74286, k=3)  # a cap cone and its multiplier both at the boundary at the optimum
def test_any_scenario_gets_clarabels_verdict_and_optimum(seed, k):
    """Random layouts, wrenches, frictions and limits, feasible and infeasible: one scenario at a time
    (a batch of one, compiled once per contact count) against cvxpy + Clarabel."""
    c = cases(k, 1, seed)[0]
    sol = ipm.solve_batch(batch([c]))
    ref = certify(c["G"], c["w"], c["mu"], c["fg"], c["fm"], c["fmin"], diagnose=False)
    st_ = int(sol.status[0])
    if ref.status not in ("optimal", "infeasible"):
        return  # Clarabel itself undecided: nothing to compare
    assert st_ == (0 if ref.status == "optimal" else 1), (st_, ref.status)
    if st_ == 0:
        assert float(sol.psi[0]) == pytest.approx(ref.psi_star, rel=1e-6, abs=1e-8)
        assert float(sol.bound[0]) <= float(sol.psi[0]) + 1e-9
    else:
        assert float(sol.bound[0]) > 0


def test_float32_polished_in_float64_gives_float64s_answers_and_chunks_reuse_the_compilation():
    cs = cases(3, 24, 11)
    cols = {key: np.array([c[key] for c in cs]) for key in ("G", "w", "r", "mu", "fg", "fm", "fmin")}
    S = len(cs)
    args = (cols["G"], cols["w"], cols["r"], cols["mu"], cols["fg"], cols["fm"], cols["fmin"], np.ones((S, 3)),
            np.zeros((S, 3, 1, 3)), np.full((S, 3, 1), np.inf))
    st64, psi64, why64, _, _ = ipm_rows.certify_rows(*args, precision="float64")
    st32, psi32, why32, _, _ = ipm_rows.certify_rows(*args, precision="float32")
    assert set(st64) == {"optimal", "infeasible"}
    assert list(st32) == list(st64) and list(why32) == list(why64)
    for i in range(S):
        if st64[i] == "optimal":
            assert psi32[i] == pytest.approx(psi64[i], rel=2e-6, abs=2e-6)  # both proven to GAP_TOL
    # Polished, each answer is a float64 one: its residuals below what float32 resolves at forces of
    # ~10 N (1e-6 N). The program certify_rows ran: its rows padded to 32 (no new compilation).
    n = ipm.solve_batch._cache_size()
    padded, actuators = ipm_rows._row_args(*args)
    with jax.enable_x64(True):
        pr32 = ipm_rows._build_rows(*[jnp.asarray(a, jnp.float32) for a in padded], actuators=actuators)
        pol = ipm.solve_batch(pr32, polish=True, rolled=True)
    assert ipm.solve_batch._cache_size() == n
    opt = np.flatnonzero(np.asarray(pol.status)[:S] == 0)
    assert pol.psi.dtype == jnp.float64 and len(opt) == np.sum(st64 == "optimal")
    assert np.all(np.asarray(pol.residual)[opt] < 1e-7) and np.all(np.asarray(pol.cone_violation)[opt] < 1e-7)
    # Another chunk of rows (here the same rows, reordered: the same buckets): no new compilation.
    order = np.random.default_rng(0).permutation(S)
    again = ipm_rows.certify_rows(*(a[order] for a in args), precision="float64").status
    assert ipm.solve_batch._cache_size() == n and list(again) == list(st64[order])


def test_an_infeasible_rows_relaxations_run_the_batchs_own_program(monkeypatch):
    """The reasons' relaxations of a small batch run at the batch's padded size, the program the batch itself
    ran, not at a size of their own (a second compilation)."""
    cs = cases(3, 24, 11)
    cols = {key: np.array([c[key] for c in cs]) for key in ("G", "w", "r", "mu", "fg", "fm", "fmin")}
    S = len(cs)
    args = (cols["G"], cols["w"], cols["r"], cols["mu"], cols["fg"], cols["fm"], cols["fmin"], np.ones((S, 3)),
            np.zeros((S, 3, 1, 3)), np.full((S, 3, 1), np.inf))
    whole = ipm_rows.certify_rows(*args, precision="float64")
    first = whole.status
    ok, bad = np.flatnonzero(first == "optimal"), np.flatnonzero(first == "infeasible")
    pick = np.concatenate([np.resize(ok, 18), bad[:3]])  # 21 rows, padded to 32; 3 infeasible, alone padded to 8
    sizes, solve = [], ipm_rows.solve_batch
    monkeypatch.setattr(ipm_rows, "solve_batch", lambda pr, **kw: (sizes.append(pr.w.shape[0]), solve(pr, **kw))[1])
    out = ipm_rows.certify_rows(*(a[pick] for a in args), precision="float64")
    assert list(out.status) == list(first[pick])
    assert len(sizes) == 4 and set(sizes) == {32}, sizes  # the batch, then its three relaxations
    # A batch larger than a block (here blocks of 32 rows) runs as blocks of it, relaxations too: the same answers.
    monkeypatch.setattr(ipm_rows, "CPU_BLOCK", 32)
    sizes.clear()
    pick = np.concatenate([np.arange(S), np.resize(ok, 30), bad[:6]])  # 60 rows: two blocks; 6 + 18 infeasible
    out = ipm_rows.certify_rows(*(a[pick] for a in args), precision="float64")
    assert list(out.status) == list(first[pick]) and list(out.reason) == list(whole.reason[pick])
    assert np.allclose(out.psi_star, whole.psi_star[pick], rtol=1e-12, equal_nan=True) and set(sizes) == {32}, sizes


def test_precompile_compiles_the_program_certify_rows_then_runs():
    """A sweep compiles the certificate's program beside its solver's (``ipm_rows.precompile``): the program
    certify_rows then runs, so that it compiles nothing more (4 contacts, 12 rows: a shape of this test's own)."""
    cs = cases(4, 12, 3)
    cols = {key: np.array([c[key] for c in cs]) for key in ("G", "w", "r", "mu", "fg", "fm", "fmin")}
    S = len(cs)
    args = (cols["G"], cols["w"], cols["r"], cols["mu"], cols["fg"], cols["fm"], cols["fmin"], np.ones((S, 4)),
            np.zeros((S, 4, 1, 3)), np.full((S, 4, 1), np.inf))
    n0 = ipm.solve_batch._cache_size()
    ipm_rows.precompile(S, 4, 1, actuators=False)
    assert ipm.solve_batch._cache_size() == n0 + 1
    out = ipm_rows.certify_rows(*args, precision="float64")
    assert set(out.status) <= {"optimal", "infeasible"} and ipm.solve_batch._cache_size() == n0 + 1


def test_batches_are_padded_to_few_sizes_and_at_most_an_eighth_above_1024_rows():
    n = np.arange(1, 70_000)
    b = np.array([ipm_rows.bucket(int(m)) for m in n])
    assert np.all(b >= n) and np.all(np.diff(b) >= 0)
    assert np.all(b[n <= 1024] == np.maximum(8, 2 ** np.ceil(np.log2(n[n <= 1024]))))
    assert np.max((b - n)[n > 1024] / n[n > 1024]) <= 0.125
    assert len(set(b[(n > 8192) & (n <= 16384)])) == 8  # eight sizes an octave
    assert ipm_rows.bucket(16_464) == 18_432

