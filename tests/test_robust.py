"""Robust plans: the program against an independent cvxpy formulation, feasibility at every realisation,
the scenario guarantee, and the [robust] config."""

import math

import numpy as np
import pytest

from jaxgrasp.model import uncertainty as U
from jaxgrasp.pipeline.config import ConfigError, parse_config
from jaxgrasp.solvers import robust as R


def random_case(rng, k):
    lat = rng.uniform(-0.4, 0.4, k)
    lon = np.sort(rng.uniform(0, 2 * np.pi, k))
    lon += np.arange(k) * 0.3  # keep contacts apart
    w = np.concatenate([rng.normal(0, 1.0, 3), rng.normal(0, 0.02, 3)])
    spec = U.RobustSpec(friction_rel_error=rng.uniform(0, 0.3), placement_error=rng.uniform(0, 0.002),
                        wrench_margin=(rng.uniform(0, 0.3), 0, 0, 0, 0, rng.uniform(0, 0.01)),
                        force_headroom=rng.uniform(0, 0.2), samples=8, seed=int(rng.integers(1000)))
    return dict(radius=rng.uniform(0.02, 0.05), lat=lat, lon=lon, wrench=w, friction=rng.uniform(0.4, 0.9),
                fg=rng.uniform(5, 10), fm=rng.uniform(2, 5), fmin=rng.uniform(0, 0.3), spec=spec)


def cvxpy_robust(real, fg, fm, fmin, headroom):
    """The same program written independently: full 3-D forces per realisation, their normals tied to one f_z."""
    import cvxpy as cp

    R_, _, k3 = real.grasp.shape
    k = k3 // 3
    fz = cp.Variable(k)
    fs = [cp.Variable((k, 3)) for _ in range(R_)]
    cons = [fz <= fg * (1 - headroom), fz >= fmin]
    for G, w, f in zip(real.grasp, real.wrench, fs):
        cons += [G @ cp.reshape(f, (k3,), order="C") == w, f[:, 2] == fz]
        cons += [cp.norm(f[:, :2], axis=1) <= real.friction * fz, cp.norm(f[:, :2], axis=1) <= fm]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(fz)), cons)
    prob.solve(solver=cp.CLARABEL)
    return prob.status, prob.value


@pytest.mark.parametrize("seed", range(8))
def test_robust_program_matches_an_independent_cvxpy_formulation(seed):
    import cvxpy as cp

    rng = np.random.default_rng(seed)
    c = random_case(rng, 3 + seed % 2)
    real = U.realisations(c["radius"], c["lat"], c["lon"], c["wrench"], c["friction"], c["spec"])
    assert real.grasp.shape[0] == 1 + 2 * 2 + 8  # nominal, the box's 4 vertices, 8 samples
    plan = R.solve_robust(real, c["fg"], c["fm"], c["fmin"], None, c["spec"].force_headroom)
    status, value = cvxpy_robust(real, c["fg"], c["fm"], c["fmin"], c["spec"].force_headroom)
    assert (plan.status == "optimal") == (status == cp.OPTIMAL), (plan, status)
    if plan.status == "optimal":
        assert plan.psi == pytest.approx(value, rel=1e-5, abs=1e-7)
        assert plan.dual <= plan.psi + 1e-7 and plan.psi - plan.dual < 1e-5 * max(1.0, plan.psi)
        assert plan.residual < 1e-7 and plan.cone_violation < 1e-7


def test_the_batched_interior_point_gives_clarabels_robust_plans_with_its_own_proof():
    """solvers.robust_ipm on random robust programs (some with actuator limits), all in one call: the
    verdicts, plans and reasons of Clarabel's solve_robust, Ψ* proven by its own dual bound."""
    from jaxgrasp.solvers.robust_ipm import solve_robust_rows

    rng = np.random.default_rng(7)
    cases = [random_case(rng, 3) for _ in range(12)]
    reals = [U.realisations(c["radius"], c["lat"], c["lon"], c["wrench"], c["friction"], c["spec"]) for c in cases]
    emap = rng.normal(0, 0.02, (12, 3, 2, 3))
    elim = np.where(np.arange(12)[:, None, None] % 2 == 0, rng.uniform(0.01, 0.06, (12, 3, 2)), np.inf)
    col = lambda key: np.array([c[key] for c in cases])  # noqa: E731
    heads = np.array([c["spec"].force_headroom for c in cases])
    plans = solve_robust_rows(reals, col("fg"), col("fm"), col("fmin"), None, heads, emap, elim, friction=col("friction"))
    verdicts = set()
    for i, (c, real, plan) in enumerate(zip(cases, reals, plans)):
        act = (emap[i], elim[i]) if i % 2 == 0 else (None, None)
        ref = R.solve_robust(real, c["fg"], c["fm"], c["fmin"], None, heads[i], *act, friction=c["friction"])
        assert plan.status == ref.status and plan.reason == ref.reason, (i, plan, ref)
        verdicts.add((plan.status, i % 2))
        if plan.status == "optimal":
            assert plan.psi == pytest.approx(ref.psi, rel=1e-6)
            assert plan.dual <= plan.psi and plan.psi - plan.dual <= 1e-6 * max(1.0, plan.psi)
            assert plan.residual < 1e-7 and plan.cone_violation < 1e-7
            np.testing.assert_allclose(plan.fz, ref.fz, rtol=1e-4, atol=1e-6)
    assert {s for s, _ in verdicts} == {"optimal", "infeasible"} and {a for _, a in verdicts} == {0, 1}
    # float32 iterations polished in float64: the same plans, none left to Clarabel.
    plans32 = solve_robust_rows(reals, col("fg"), col("fm"), col("fmin"), None, heads, emap, elim,
                                friction=col("friction"), precision="float32", fallback=False)
    for plan, p32 in zip(plans, plans32):
        assert p32.status == plan.status and p32.reason == plan.reason
        if plan.status == "optimal":
            assert p32.psi == pytest.approx(plan.psi, rel=2e-6, abs=2e-6)
            assert p32.residual < 1e-6 and p32.cone_violation < 1e-6


def test_shared_normal_forces_hold_at_every_realisation():
    """Fix the plan's f_z; at each realisation alone, tangential forces inside the cones balance it."""
    import cvxpy as cp

    lat, lon = np.zeros(3), np.deg2rad([0, 120, 240])
    spec = U.RobustSpec(friction_rel_error=0.2, placement_error=0.0015, wrench_margin=(0.2, 0.2, 0, 0, 0, 0.005),
                        force_headroom=0.05, samples=40)
    real = U.realisations(0.04, lat, lon, np.array([0, -1.0, -1.5, 0, 0, -0.02]), 0.6, spec)
    plan = R.solve_robust(real, 7.5, 3.5, 0.0, None, 0.05)
    assert plan.status == "optimal" and np.all(plan.fz <= 7.5 * 0.95 + 1e-7)
    for G, w in zip(real.grasp, real.wrench):
        t = cp.Variable((3, 2))
        f = cp.hstack([t, (plan.fz * (1 + 1e-6) + 1e-9)[:, None]])  # the plan's normals (rounding slack)
        prob = cp.Problem(cp.Minimize(0), [G @ cp.reshape(f, (9,), order="C") == w,
                                           cp.norm(t, axis=1) <= real.friction * plan.fz * (1 + 1e-6) + 1e-9,
                                           cp.norm(t, axis=1) <= 3.5])
        prob.solve(solver=cp.CLARABEL)
        assert prob.status == cp.OPTIMAL
    nominal = R.solve_robust(real._replace(grasp=real.grasp[:1], wrench=real.wrench[:1], sampled=real.sampled[:1],
                                           friction=0.6), 7.5, 3.5)
    assert nominal.psi < plan.psi  # robustness costs squeeze


def test_infeasible_plans_name_the_uncertainty_that_breaks_them():
    lat, lon = np.zeros(3), np.deg2rad([0, 120, 240])
    w = np.array([0, -3, -5.2, 0, -0.1, -0.17])  # seed 1's twist-and-pull on a 3.5 cm peach
    for spec, word in ((U.RobustSpec(friction_rel_error=0.3), "friction_rel_error"),
                       (U.RobustSpec(force_headroom=0.5), "force_headroom")):
        real = U.realisations(0.05, lat, lon, w, 0.51, spec)
        plan = R.solve_robust(real, 7.5, 3.5, 0.0, None, spec.force_headroom, friction=0.51)
        assert plan.status == "infeasible" and word in plan.reason, plan.reason


def test_scenario_guarantee():
    # d = 1: the bound is (1 − ε)^N exactly
    assert U.scenario_bound(100, 1, 0.05) == pytest.approx(0.95**100)
    n = U.default_samples(5)
    assert U.scenario_bound(n, 5, U.DEFAULT_EPSILON) <= 1 - U.DEFAULT_CONFIDENCE
    assert U.scenario_bound(n - 1, 5, U.DEFAULT_EPSILON) > 1 - U.DEFAULT_CONFIDENCE
    eps = U.scenario_epsilon(n, 5, 0.99)
    assert eps <= U.DEFAULT_EPSILON and U.scenario_epsilon(4 * n, 5, 0.99) < eps
    assert math.isnan(U.RobustSpec().epsilon(3))


def test_displaced_fingers_touch_the_fruit_where_they_move():
    axes = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0]])
    c = np.array([0.001, -0.002, 0.0005])
    n = U.displaced_normals(axes, c, 0.03, 0.005)
    tip = c + 0.035 * n
    assert np.allclose(np.linalg.norm(n, axis=-1), 1)
    assert np.allclose(np.cross(tip, axes), 0, atol=1e-12)  # each pad still on its finger's axis
    assert np.allclose(U.displaced_normals(axes, np.zeros(3), 0.03, 0.005), axes)


BASE = """
[fruit]
radius = 0.03
mass = 0.1
friction = 0.5
grasp_limit = 7.5
manipulation_limit = 3.5
[contacts]
count = 3
lat_deg = [0.0, 0.0, 0.0]
lon_deg = [0.0, 120.0, 240.0]
[[stages]]
name = "hold"
wrench = [0, 0, 0, 0, 0, 0]
include_gravity = true
"""


def test_robust_config_defaults_and_errors():
    import tomllib

    cfg = parse_config(tomllib.loads(BASE + "[robust]\nplacement_error_mm = 1.5\n"))
    assert cfg.robust.samples == U.default_samples(3) and cfg.robust.placement_error == pytest.approx(0.0015)
    assert parse_config(tomllib.loads(BASE + "[robust]\nfriction_rel_error = 0.1\n")).robust.samples == 0
    assert parse_config(tomllib.loads(BASE)).robust is None
    for bad, msg in (("friction_rel_error = 1.5", "friction_rel_error"), ("wrench_margin = [1, 2]", "wrench_margin"),
                     ("force_headroom = -0.1", "force_headroom"), ("sample = 3", "unknown key"),
                     ("placement_error_mm = 1.0\nsamples = 2", "samples")):
        with pytest.raises(ConfigError, match=msg):
            parse_config(tomllib.loads(BASE + "[robust]\n" + bad + "\n"))
    searched = parse_config(tomllib.loads(BASE.replace('lon_deg = [0.0, 120.0, 240.0]', 'lon_deg = [0.0, 120.0, 240.0]\n'
                                                       'search = true') + "[robust]\nfriction_rel_error = 0.1\n"))
    assert searched.robust.friction_rel_error == 0.1 and searched.contacts.search


@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize("seed", range(4))
def test_robust_constraints_are_the_exact_program_for_three_contacts(seed):
    """At the exact robust plan's f_z every constraint holds (to rounding); 3 % less force breaks one."""
    import jax.numpy as jnp

    rng = np.random.default_rng(100 + seed)
    for _ in range(20):
        c = random_case(rng, 3)
        real = U.realisations(c["radius"], c["lat"], c["lon"], c["wrench"], c["friction"], c["spec"])
        plan = R.solve_robust(real, c["fg"], c["fm"], c["fmin"], None, c["spec"].force_headroom)
        if plan.status == "optimal" and plan.psi > 1e-3:
            break
    else:
        pytest.skip("no feasible random case")

    def g(fz):
        return np.asarray(U.robust_constraints(jnp.asarray(fz), c["radius"], jnp.asarray(c["lat"]), jnp.asarray(c["lon"]),
                                               jnp.asarray(c["wrench"]), c["friction"], c["fm"], c["fg"], c["spec"]))

    assert g(plan.fz).shape == (3 * 3 + 1,)
    assert g(plan.fz).max() < 1e-6
    assert g(0.97 * plan.fz).max() > 1e-4


def test_nsga2_with_robust_constraints_reaches_the_exact_robust_plan():
    """The evolutionary search with [robust] constraints: its best Ψ is the exact program's, to 1 %."""
    import dataclasses
    import tomllib

    import jaxgrasp.pipeline.solve as S

    src = tomllib.loads(BASE.replace('radius = 0.03', 'radius = 0.035').replace("mass = 0.1", "mass = 0.162") + """
[[stages]]
name = "twist"
wrench = [0, -1.5, -2.0, 0, 0, -0.05]
include_gravity = true
[solver]
population = 40
generations = 150
[robust]
friction_rel_error = 0.2
placement_error_mm = 1.5
force_headroom = 0.05
samples = 30
""")
    cfg = parse_config(src)
    sc, spec = S.build_scenarios(cfg)
    # A fixed layout's search runs without them (the exact program makes the plan); a searched layout's carries
    # them, and they are tested here at the fixed layout, where the exact program's optimum is known.
    assert spec.robust is None and not spec.search_layout
    spec = dataclasses.replace(spec, robust=cfg.robust)
    assert spec.num_constraints == dataclasses.replace(spec, robust=None).num_constraints + 10
    res, rows, _ = S.solve_batch(sc, spec, S.Settings.from_config(cfg))
    exact, extra = (t.to_pylist() for t in S.robust_plans(res, rows, sc, spec, cfg.robust, certificate="clarabel")[1:])
    # A sweep, and a trial on an accelerator, compile the robust program of the plans beside their solver
    # (robust_ahead), at the size the planned rows are padded to (here 16 for 2 rows): the plans then run it,
    # compiling no other, and get Clarabel's plans from the padded batch.
    from jaxgrasp.solvers.robust_ipm import solve_batch

    S.robust_ahead("jax", sc, spec, cfg.robust, batch=16).result()
    compiled = solve_batch._cache_size()
    exact_jax, extra_jax = (t.to_pylist() for t in S.robust_plans(res, rows, sc, spec, cfg.robust,
                                                                    certificate="jax", batch=16)[1:])
    assert solve_batch._cache_size() == compiled
    for e, x, ej, xj in zip(exact, extra, exact_jax, extra_jax):  # the batched interior point's plans are Clarabel's
        assert ej["status"] == e["status"] and xj["robust_cost"] == pytest.approx(x["robust_cost"], rel=1e-6)
        assert 0 <= xj["robust_dual_gap"] <= 1e-6 * xj["robust_cost"] * xj["psi_nominal"]
    for r, e, x, psi in zip(rows.to_pylist(), exact, extra, res.evaluation.objectives[:, 0]):
        assert r["status"] == e["status"] == "feasible"
        exact_psi = x["robust_cost"] * x["psi_nominal"]
        assert exact_psi * (1 - 1e-4) <= psi <= exact_psi * 1.01, (psi, exact_psi)


def test_a_robust_plan_is_called_feasible_only_once_it_holds_on_its_realisations():
    """robust_check on a solved plan passes; the same plan with its normals lowered by 40 % (the tangential
    witnesses then leave the cones) or raised past the cap is caught, and the reason names which."""
    from jaxgrasp.pipeline.solve import robust_check

    lat, lon = np.zeros(3), np.deg2rad([0, 120, 240])
    spec = U.RobustSpec(friction_rel_error=0.2, placement_error=0.0015, force_headroom=0.1, samples=30)
    real = U.realisations(0.04, lat, lon, np.array([0, -1.0, -1.5, 0, 0, -0.02]), 0.6, spec)
    plan = R.solve_robust(real, 7.5, 3.5, 0.2, None, 0.1)
    assert plan.status == "optimal"
    why, margin = robust_check(plan, 7.5, 0.2, 0.1)
    assert why == "" and margin >= -1e-6
    low = R.plan_at(real, plan.fz * 0.6, plan.tangential, None, 3.5, plan.dual)
    assert "friction or shear violated" in robust_check(low, 7.5, 0.2, 0.1)[0]
    high = R.plan_at(real, np.full(3, 7.0), plan.tangential, None, 3.5, plan.dual)
    assert "above its cap 6.75 N" in robust_check(high, 7.5, 0.2, 0.1)[0]
    assert "below min_normal" in robust_check(plan, 7.5, float(plan.fz.min()) + 0.1, 0.1)[0]


def test_realisations_of_many_rows_are_each_rows_own():
    """realisations_batch builds every row's layouts and grasp matrices at once: the same arrays, bit for bit, as
    realisations row by row (the pipeline's robust plans use it)."""
    rng = np.random.default_rng(11)
    cases = [random_case(rng, 3) for _ in range(5)]
    spec = cases[0]["spec"]  # one spec for every row, as in a sweep
    col = lambda key: np.array([c[key] for c in cases])  # noqa: E731
    scale = np.stack([np.full(3, 1.0 + 0.1 * i) for i in range(5)])
    scale[:, 2] = 1.0 / scale[:, 0] ** 2  # ellipsoids of the sphere's volume, each row its own
    for shape in ("sphere", "ellipsoid"):  # closed form, and the surface's displaced contacts
        batch = U.realisations_batch(col("radius"), col("lat"), col("lon"), col("wrench"), col("friction"), spec,
                                     shape, scale)
        for s, c in enumerate(cases):
            real = batch.row(s)
            one = U.realisations(c["radius"], c["lat"], c["lon"], c["wrench"], c["friction"], spec, shape, scale[s])
            assert real.friction == one.friction and real.grasp.shape[0] > 1
            for a, b in zip((real.grasp, real.wrench, real.lat, real.lon, real.sampled),
                            (one.grasp, one.wrench, one.lat, one.lon, one.sampled)):
                assert a.dtype == b.dtype and np.array_equal(a, b)
        assert np.array_equal(U.load_increase(batch), [U.load_increase(batch.row(s)) for s in range(5)])
        # the rise is the least-norm load share G⁺ w's largest normal component, here from LAPACK's least squares
        # (to 1e-10: the Gram matrices square G's condition number, about 150 here)
        for s in range(5):
            r = batch.row(s)
            dz = np.stack([np.linalg.lstsq(G, w, rcond=None)[0][2::3] for G, w in zip(r.grasp, r.wrench)])
            assert U.load_increase(r) == pytest.approx(max(dz.max(), 0.0), rel=1e-10, abs=1e-14)
