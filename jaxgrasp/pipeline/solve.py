"""Solving batches of scenarios: config → batched scenarios → solver → polish → certificate → rows.

1. :func:`build_scenarios` turns a :class:`~jaxgrasp.pipeline.config.Config` into a batch of
   :class:`~jaxgrasp.model.problem.Scenario` (one per stage) and a static
   :class:`~jaxgrasp.model.problem.Spec`; a hand contributes actuator effort maps from IK.
2. :func:`batch_solver` compiles one vmapped run per (Spec, settings) and reuses it: each row's search,
   then the Newton polish of its answer (:mod:`jaxgrasp.solvers.refine`).
3. :func:`solve_batch` runs it, certifies every answer with
   the SOCP optimum Ψ* and classifies it as ``feasible`` / ``infeasible`` / ``unsolved``
   (:func:`classify`); :func:`robust_plans` replaces the rows' forces by their robust plans.

The commands (``jaxgrasp solve`` and ``jaxgrasp sweep``) run these on their rows in
:mod:`jaxgrasp.pipeline.sweep`.

Statuses: ``feasible`` — every constraint holds to :data:`FEASIBILITY_TOL` and
equilibrium is exact; ``infeasible`` — proven: the SOCP at the (fixed) layout is
infeasible, with the reason; ``unsolved`` — the solver found no feasible point but
infeasibility is not proven (searched layouts, or the certificate switched off).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa

from ..model.kinematics import rpy_matrix
from ..model.layout import surface_layout
from ..model.objectives import stability
from ..model.problem import (
    Scenario,
    Spec,
    bounds,
    decision_vector,
    evaluate,
    evaluate_population,
    fruit_layout,
    make_scenario,
    prepare,
    psi_upper_bound,
    stage_wrench,
)
from ..model.uncertainty import load_increase, realisations_batch
from ..numerics import bucket, solver_compiler_options, sub_bucket
from ..programs import Program
from ..solvers import ade, base, bilevel, ipm_rows, nsga2, robust_ipm
from ..solvers.certificate import CODE, certify, clarabel_proof, reason_text, relative_gap
from ..solvers.refine import refine as refine_one
from ..solvers.robust import solve_robust, stack_plans
from ..solvers.robust_ipm import solve_robust_rows
from .config import CERTIFICATES, Config, ConfigError

FEASIBILITY_TOL = 1e-6  # N: a constraint counts as satisfied when g <= this


@dataclass(frozen=True)
class Settings:
    """Static solver settings (hashable: one compilation per distinct value)."""

    algorithm: str = "nsga2"
    population: int = 120
    generations: int = 2000
    crossover_prob: float = 0.8
    mutation_prob: float = 0.5
    select: str = "min_psi"
    refine: bool = True
    layout_search: str = "joint"
    selection: str = "auto"  # NSGA-II's environmental selection (:func:`jaxgrasp.solvers.nsga2.selection`)

    @classmethod
    def from_config(cls, cfg: Config) -> "Settings":
        # The compile-relevant subset of [solver], by field name (seed, formulation and
        # certificate act outside the compiled run).
        return cls(**{name: getattr(cfg.solver, name) for name in cls.__dataclass_fields__})


def check_stage_holdable(cfg_fruit, k: int, stage_name: str, wrench) -> None:
    """Layout-independent necessary conditions; raise ConfigError when no layout can hold a stage.

    Each contact force is at most ``√(f_g² + f_m²)`` in norm, and its moment about the
    centre is ``p × f = r n × f_t`` with ``‖f_t‖ ≤ f_m``.
    """
    w = np.asarray(wrench, dtype=float)
    fmax = k * math.hypot(cfg_fruit.grasp_limit, cfg_fruit.manipulation_limit)
    tmax = k * cfg_fruit.radius * min(cfg_fruit.manipulation_limit, cfg_fruit.friction * cfg_fruit.grasp_limit)
    if np.linalg.norm(w[:3]) > fmax:
        raise ConfigError(f"[[stages]] {stage_name!r}: no layout can hold it: it needs a net force of "
                          f"{np.linalg.norm(w[:3]):.3g} N, but {k} contacts within grasp_limit/manipulation_limit "
                          f"exert at most {fmax:.3g} N")
    if np.linalg.norm(w[3:]) > tmax:
        raise ConfigError(f"[[stages]] {stage_name!r}: no layout can hold it: it needs a torque of "
                          f"{np.linalg.norm(w[3:]):.3g} N·m, but {k} contacts on a {cfg_fruit.radius} m fruit "
                          f"exert at most {tmax:.3g} N·m (k · r · min(f_m, μ f_g))")


def build_scenarios(cfg: Config, check_holdable: bool = True):
    """Batch of scenarios (one per stage, leading axis S) and the problem's Spec. ``check_holdable``: a stage that
    no layout can hold is a config error (:func:`check_stage_holdable`); a sweep, whose rows carry other wrenches,
    reports such a row as infeasible instead."""
    from ..model.hand import layout_effort_maps, load_hand

    fr, ct = cfg.fruit, cfg.contacts
    k = ct.count
    if ct.search:
        lat0 = np.zeros(k)
        lon0 = np.zeros(k)
        latb = tuple(np.deg2rad(ct.lat_bounds_deg))
        lonb = tuple(np.deg2rad(ct.lon_bounds_deg))
    else:
        lat0 = np.deg2rad(ct.lat_deg)
        lon0 = np.deg2rad(ct.lon_deg)
        latb = lonb = None
    emap = elim = None
    num_act = 1
    if cfg.hand is not None:
        hand = load_hand(cfg.hand.model, **dict(cfg.hand.parameters))
        for f in cfg.hand.fingers:
            if f not in hand.finger_names:
                raise ConfigError(f"[hand] fingers: {f!r} is not a finger of {hand.name}; allowed: {list(hand.finger_names)}")
        T = np.eye(4)
        T[:3, :3] = rpy_matrix(np.deg2rad(cfg.hand.rpy_deg))
        T[:3, 3] = cfg.hand.position
        layout = None if fr.shape == "sphere" else surface_layout(fr.radius, fr.axis_scale, lat0, lon0, fr.surface)
        emap, elim, err, ok = layout_effort_maps(hand, cfg.hand.fingers, T, fr.radius, lat0, lon0, layout)
        bad = [i for i in range(k) if not bool(ok[i])]
        if bad:
            msg = "; ".join(f"contact {i + 1} ({cfg.hand.fingers[i]}): {1e3 * float(err[i]):.1f} mm short" for i in bad)
            raise ConfigError(f"[hand] unreachable layout: the fingers cannot touch the contact points at this hand pose "
                              f"({msg}); move [hand] position/rpy_deg or the contacts")
        num_act = emap.shape[1]
    scs = []
    for st in cfg.stages:
        if check_holdable:
            check_stage_holdable(fr, k, st.name, np.asarray(stage_wrench(st.wrench, fr.mass, st.include_gravity)))
        scs.append(make_scenario(
            radius=fr.radius, mass=fr.mass, friction=fr.friction, grasp_limit=fr.grasp_limit,
            manipulation_limit=fr.manipulation_limit, min_normal=fr.min_normal, weights=cfg.weights,
            wrench=st.wrench, include_gravity=st.include_gravity, lat=lat0, lon=lon0, lat_bounds=latb,
            lon_bounds=lonb, min_separation=np.deg2rad(ct.min_separation_deg) if ct.search else 0.0,
            effort_map=emap, effort_limit=elim, axis_scale=fr.axis_scale))
    batch = jax.tree.map(lambda *a: np.stack(a), *scs)  # on the host, as the rows are built
    # The search carries the robust constraints only where it chooses a layout for them; at a fixed layout the
    # robust plan is the exact convex program (robust_plans), whatever the search found.
    spec = Spec(num_contacts=k, num_actuators=num_act, search_layout=ct.search, formulation=cfg.solver.formulation,
                robust=cfg.robust if ct.search else None, shape=fr.shape, mesh=fr.mesh)
    return batch, spec


class BatchResult(NamedTuple):
    """Per scenario (leading axis S) results of :func:`batch_solver`."""

    x: jnp.ndarray  # (S, D) selected decision vector (after polish)
    evaluation: object  # Evaluation with leading S
    psi_evolution: jnp.ndarray  # (S,) Ψ of the selected point before polish
    refined: jnp.ndarray  # (S,) bool, polish taken
    front_objectives: jnp.ndarray  # (S, N, 2)
    front_mask: jnp.ndarray  # (S, N) bool: first feasible front
    front_forces: jnp.ndarray  # (S, N, k, 3) contact frame
    front_lat: jnp.ndarray  # (S, N, k)
    front_lon: jnp.ndarray  # (S, N, k)
    best_psi: jnp.ndarray  # (S, G) convergence record


def solver_and_params(settings: Settings, lo, hi, sc: Scenario):
    """The configured algorithm (:class:`~jaxgrasp.solvers.base.Solver`) and its parameters for one scenario's
    search box ``[lo, hi]``: the pipeline runs every algorithm alike."""
    if settings.algorithm == "nsga2":
        return nsga2.solver(settings.selection), nsga2.Params(settings.crossover_prob, settings.mutation_prob,
                                                              lower=lo, upper=hi)
    return (ade.solver(settings.population, lo.shape[0], psi_upper_bound(sc)),
            ade.AdaptiveDE(settings.population, lo.shape[0]).default_params(lo, hi))


def _solve_one_bilevel(key, sc: Scenario, spec: Spec, settings: Settings):
    """A searched layout with the exact inner problem (:mod:`jaxgrasp.solvers.bilevel`)."""
    k = spec.num_contacts
    lo = jnp.concatenate([sc.lat_lower, sc.lon_lower])
    hi = jnp.concatenate([sc.lat_upper, sc.lon_upper])
    solver, params = solver_and_params(settings, lo, hi, sc)
    state, hist = base.run(solver, key, bilevel.layout_evaluator(sc, shape=spec.surface), lo, hi, params,
                           population_size=settings.population, generations=settings.generations,
                           evaluate_initial=False)
    X, F, CV = solver.population(state)
    mask = base.first_front(F, CV)
    i = base.choose(F, CV, mask, settings.select)
    best = X[i]
    lat, lon = best[:k], best[k:]
    # The population's forces (the interior point's at each layout); the best's polished at its fixed layout.
    pop_force = jax.vmap(lambda a, b: bilevel.optimal_forces(sc, a, b, shape=spec.surface))(X[:, :k], X[:, k:])
    at = sc._replace(lat=lat, lon=lon)
    fixed = dataclasses.replace(spec, search_layout=False)
    eq = prepare(at, spec.surface)
    force = pop_force[i]
    xf = decision_vector(force, lat, lon, at, fixed)
    ev = evaluate(xf, at, eq, fixed)
    psi0, took = ev.objectives[0], jnp.array(False)
    if settings.refine and spec.formulation == "nullspace":
        xf, ev, took = refine_one(xf, at, eq, fixed)
    # The fixed layout's evaluation, with the layout's own constraint (contact separation) added.
    sep = bilevel.separation_constraints(lat, lon, sc.min_separation)
    ev = ev._replace(constraints=jnp.concatenate([ev.constraints, sep]), cv=ev.cv + jnp.sum(jnp.maximum(sep, 0.0)))
    return BatchResult(decision_vector(ev.force_contact, lat, lon, sc, spec), ev, psi0, took, F, mask, pop_force,
                       X[:, :k], X[:, k:], hist.best_psi)


def _solve_one(key, sc: Scenario, spec: Spec, settings: Settings):
    if spec.search_layout and settings.layout_search == "bilevel":
        return _solve_one_bilevel(key, sc, spec, settings)
    eq = prepare(sc, spec.surface)
    lo, hi = bounds(sc, spec)

    def ev(X):
        e = evaluate_population(X, sc, eq, spec)
        return e.objectives, e.cv

    solver, params = solver_and_params(settings, lo, hi, sc)
    state, hist = base.run(solver, key, ev, lo, hi, params, population_size=settings.population,
                           generations=settings.generations)
    X, F, CV = solver.population(state)
    mask = base.first_front(F, CV)
    x = X[base.choose(F, CV, mask, settings.select)]
    pop = evaluate_population(X, sc, eq, spec)
    ev0 = evaluate(x, sc, eq, spec)
    if settings.refine and not spec.search_layout and spec.formulation == "nullspace":
        x, ev_x, took = refine_one(x, sc, eq, spec)
    else:
        ev_x, took = ev0, jnp.array(False)
    return BatchResult(x, ev_x, ev0.objectives[0], took, F, mask, pop.force_contact, pop.lat, pop.lon, hist.best_psi)


@functools.lru_cache(maxsize=32)
def batch_solver(spec: Spec, settings: Settings):
    """Compiled ``(keys (S,), scenarios) -> BatchResult`` for one problem shape.

    Cached: a second call with new data of the same shapes reuses the compilation, and a later run its
    stored lowering (:class:`~jaxgrasp.programs.Program`).
    """
    return Program(jax.vmap(lambda key, sc: _solve_one(key, sc, spec, settings)), "batch_solver", (spec, settings),
                   solver_compiler_options(spec.search_layout))


def memory_estimate(settings: Settings, spec: Spec, rows: int) -> float:
    """Bytes a compiled call over ``rows`` scenarios needs at least (the solver's largest arrays).

    NSGA-II ranks parents and offspring together: about three ``(2N)²`` boolean matrices per
    scenario (dominance and its two comparisons). Adaptive DE keeps ``N × (D + m)`` float32 per
    scenario a few times over.
    """
    N = settings.population
    if settings.algorithm == "nsga2":
        per_row = 3.0 * (2 * N) ** 2
    else:
        per_row = 4.0 * 8 * N * (spec.num_vars + spec.num_constraints)
    return rows * per_row


def device_memory() -> float:
    """Bytes the first device can hold: the accelerator's limit, or 80 % of the host's memory on CPU."""
    import os

    d = jax.devices()[0]
    try:
        stats = d.memory_stats() or {}
    except Exception:  # not every backend reports
        stats = {}
    if stats.get("bytes_limit"):
        return float(stats["bytes_limit"])
    try:
        return 0.8 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return float("inf")


def rows_that_fit(settings: Settings, spec: Spec, rows: int) -> int:
    """The most of ``rows`` one compiled call can take on this device; a config error if not even one fits."""
    have = device_memory()
    one = memory_estimate(settings, spec, 1)
    if one > have:
        N = settings.population
        most = int(((have / 3.0) ** 0.5) / 2) if settings.algorithm == "nsga2" else int(have / (one / N))
        raise ConfigError(f"[solver] population = {N}: {settings.algorithm} needs about {one / 2**30:.1f} GiB per "
                          f"scenario, and the device ({jax.devices()[0].platform}) holds about {have / 2**30:.1f} GiB; "
                          f"lower the population (about {most} fits)")
    return max(1, min(rows, int(have // one)))


def scenario_keys(seed: int, indices) -> jnp.ndarray:
    """Key of scenario i = fold_in(key(seed), i): independent of batch and chunking."""
    return _scenario_keys(int(seed), jax.device_put(np.asarray(indices, np.uint32)))


@functools.partial(jax.jit, static_argnums=0)
def _scenario_keys(seed, indices):  # one compiled call, not one per random op
    base = jax.random.key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(indices)


@functools.partial(jax.jit, static_argnames=("shape",))
def _grasp_matrices(scenarios: Scenario, lat, lon, shape: str):
    return jax.vmap(lambda sc, a, b: fruit_layout(sc, a, b, shape)[2])(scenarios, lat, lon)


def certificate_mode(certificate) -> str:
    """``True``/``None``/``"auto"`` → ``"jax"`` on an accelerator and ``"clarabel"`` on CPU (where the
    interior point's compilation, 15–19 s in float64, outweighs its solves for a run's few hundred rows),
    ``False`` → ``"off"``, else one of :data:`CERTIFICATES`."""
    if certificate is None or certificate is True or certificate == "auto":
        return "clarabel" if jax.default_backend() == "cpu" else "jax"
    if certificate is False:
        return "off"
    if certificate not in CERTIFICATES:
        raise ConfigError(f"[solver] certificate = {certificate!r}: allowed {', '.join(map(repr, CERTIFICATES))}, "
                          "true or false")
    return certificate


def certificate_ahead(mode: str, rows: int, effort_limit):
    """With ``mode`` ``"jax"``, the interior point's program for a first certificate of ``rows`` rows
    (:func:`~jaxgrasp.solvers.ipm_rows.precompile`; ``effort_limit (rows, k, a)`` gives its shape) compiled in a
    thread, so that it compiles beside the solver's program (XLA compiles outside the GIL): the future to wait on
    before that certificate, else None. A failure there is dropped; the certificate meets and reports it."""
    if mode != "jax" or rows < 1:
        return None
    k, a = np.shape(effort_limit)[1:]

    def compile_quietly():
        try:
            ipm_rows.precompile(rows, k, a, bool(np.isfinite(np.asarray(effort_limit)).any()))
        except Exception:  # noqa: BLE001  (reported by the certificate itself)
            pass

    return _in_thread(compile_quietly)


def _in_thread(fn) -> Future:
    pool = ThreadPoolExecutor(1)
    future: Future = pool.submit(fn)
    pool.shutdown(wait=False)
    return future


def robust_ahead(certificate, scenarios: Scenario, spec: Spec, robust, batch: int | None = None):
    """The robust program (:mod:`~jaxgrasp.solvers.robust_ipm`) for the robust plans of a chunk of ``scenarios``
    (NumPy rows), compiled in a thread beside the solver's: the future to wait on before those plans, else None (no
    ``robust``, or plans by Clarabel). ``batch``: the size :func:`robust_plans` is told to pad the planned rows to;
    without it, only a chunk of at most 64 rows is compiled ahead (its planned rows are padded to the chunk's size;
    a larger chunk's size is known only after the solve). It compiles for every row at its nominal layout, with the
    shapes, robust settings and actuator limits the chunk's plans will have, and solves nothing. A failure there is
    dropped; the plans meet it."""
    mode = certificate_mode(certificate)
    n = len(np.asarray(scenarios.radius))
    if (robust is None or (mode if mode != "off" else certificate_mode("auto")) != "jax" or n < 1
            or (batch is None and sub_bucket(1, bucket(n)) != sub_bucket(n, bucket(n)))):
        return None
    if spec.search_layout:
        robust = dataclasses.replace(robust, seed=robust.seed + 1)  # as robust_plans does

    def plan_quietly():
        try:
            sc = jax.tree.map(lambda a: np.asarray(a, np.float64), scenarios)
            reals = realisations_batch(sc.radius, sc.lat, sc.lon, sc.wrench, sc.friction, robust, spec.surface,
                                       sc.axis_scale)
            emap, elim = _effort_limits(sc)
            robust_ipm.precompile(reals, sc.grasp_limit, sc.manipulation_limit, sc.min_normal, sc.weights,
                                  robust.force_headroom, emap, elim, batch=batch or bucket(n))
        except Exception:  # noqa: BLE001  (met and reported by the plans themselves)
            pass

    return _in_thread(plan_quietly)


def _effort_limits(sc):
    """The robust program's ``(effort_map, effort_limit)`` of rows ``sc``: None, None where no row has a finite limit."""
    limited = np.isfinite(sc.effort_limit).any((1, 2))
    if not limited.any():
        return None, None
    return sc.effort_map, np.where(limited[:, None, None], sc.effort_limit, np.inf)


PROVER_IPM = "jax interior point"


def certificates(Gs, scenarios: Scenario, mode: str):
    """``(status, psi_star, reason, prover, proof)``, arrays over the rows: the batched JAX interior point
    (:mod:`..solvers.ipm`) or Clarabel row by row (:func:`~jaxgrasp.solvers.certificate.clarabel_proof`;
    an infeasible row's reason from cvxpy + Clarabel's relaxations). Rows the interior point leaves
    unconverged go to Clarabel. ``reason``: the reasons' words (:func:`~jaxgrasp.solvers.certificate.reason_text`
    of their codes). ``prover`` names what answered each row (:data:`PROVER_IPM`,
    ``"clarabel"``, ``"clarabel (inaccurate)"``); an inaccurate answer has status ``"inaccurate"``: it
    proves nothing. ``proof``: every row's certificate (:data:`~jaxgrasp.solvers.ipm_rows.PROOF_FIELDS`,
    NumPy float64, leading axis S; zeros where there is none), what :mod:`jaxgrasp.verify` checks."""
    S = Gs.shape[0]
    sc = jax.tree.map(lambda a: np.asarray(a, dtype=np.float64), scenarios)
    inputs = (Gs, sc.wrench, sc.radius, sc.friction, sc.grasp_limit, sc.manipulation_limit, sc.min_normal, sc.weights,
              sc.effort_map, sc.effort_limit)
    # Every row's z_l over all the nonnegative rows (2k, then 2ka actuator rows), zeros where a batch had none.
    k, a = sc.effort_limit.shape[1:]
    nl = 2 * k + 2 * k * a
    pad = lambda z: np.concatenate([z, np.zeros(z.shape[:-1] + (nl - z.shape[-1],))], -1)  # noqa: E731
    if mode == "jax":
        status, psi, code, residual, proof = ipm_rows.certify_rows(*inputs)
        prover = np.full(S, PROVER_IPM, dtype=object)
        proof["z_l"] = pad(proof["z_l"])
    else:
        status, psi, code, residual = np.full(S, "error", "<U10"), np.full(S, np.nan), np.zeros(S, np.int8), np.zeros(S)
        prover = np.full(S, "", dtype=object)
        proof = {"x": np.zeros((S, 3 * k)), "y": np.zeros((S, 6)), "z_l": np.zeros((S, nl)),
                 "z_q": np.zeros((S, 2 * k, 3))}
    redo = np.flatnonzero(status == "error")
    if len(redo):  # the rows the interior point left (every row with the Clarabel certificate), one by one
        data = ipm_rows.problem_rows(*(a[redo] for a in inputs))
        for j, s in enumerate(redo):
            row = jax.tree.map(lambda a: a[j], data)
            st, p_star, *cert = clarabel_proof(row.P, row.c, row.G, row.w, row.A_l, row.h_l, row.A_q, row.h_q)
            status[s], psi[s] = st, p_star
            prover[s] = "clarabel (inaccurate)" if st == "inaccurate" else "clarabel"
            for key, v in zip(ipm_rows.PROOF_FIELDS, cert):
                proof[key][s] = pad(v) if key == "z_l" else v
            if st == "infeasible":
                why = certify(Gs[s], sc.wrench[s], sc.friction[s], sc.grasp_limit[s], sc.manipulation_limit[s],
                              sc.min_normal[s], sc.weights[s], sc.effort_map[s], sc.effort_limit[s])
                code[s], residual[s] = (why.code, why.residual) if why.status == "infeasible" else (CODE["farkas"], 0.0)
            else:
                code[s] = CODE["inaccurate"] if st == "inaccurate" else CODE["failed"] if st == "error" else 0
    reason = reason_text(code, residual, sc.friction, sc.grasp_limit, sc.manipulation_limit, sc.min_normal)
    return status, psi, reason, prover.astype(str), proof


def classify(result: BatchResult, scenarios: Scenario, spec: Spec, certificate="auto"):
    """Certificates, gaps and statuses per scenario, an Arrow table (:func:`classify_with_proofs`'s rows)."""
    return classify_with_proofs(result, scenarios, spec, certificate)[0]


def classify_with_proofs(result: BatchResult, scenarios: Scenario, spec: Spec, certificate="auto"):
    """``(rows, proof)``: certificates, gaps and statuses per scenario, an Arrow table (columns ``status, reason,
    psi_star, certificate, prover, gap``), and the rows' certificates (:func:`certificates`' ``proof``, None with
    the certificate off).

    ``certificate``: ``"auto"`` (default; ``True`` too: see :func:`certificate_mode`), ``"jax"``,
    ``"clarabel"`` or ``"off"`` (``False``).
    """
    mode = certificate_mode(certificate)
    ev = result.evaluation
    S = ev.cv.shape[0]
    proof = None
    if mode != "off":  # every row's grasp matrix in one compiled call, then every certificate
        with jax.enable_x64(True):  # the certificate's G in float64 from the rows' inputs, as the solver held them
            f64 = lambda a: jax.device_put(np.asarray(a, np.float64))  # noqa: E731
            Gs = np.asarray(_grasp_matrices(jax.tree.map(f64, scenarios), f64(ev.lat), f64(ev.lon), spec.surface))
        cert_status_all, cert_psi, cert_reason, cert_prover, proof = certificates(Gs, scenarios, mode)
    ok = np.all(np.asarray(ev.constraints) <= FEASIBILITY_TOL, axis=-1)
    if mode == "off":
        cert, psi_star, why, prover = (np.full(S, "off"), np.full(S, math.nan), np.full(S, ""), np.full(S, ""))
    else:
        cert, why, prover = (np.asarray(v, dtype=str).reshape(S) for v in (cert_status_all, cert_reason, cert_prover))
        psi_star = np.asarray(cert_psi, float).reshape(S)
    optimal, proven_none = cert == "optimal", cert == "infeasible"
    psi = np.asarray(ev.objectives, float)[:, 0]
    fixed = not spec.search_layout
    # the search's forces meet every constraint, yet the certificate proves none can: one of them is wrong
    contradiction = ok & proven_none & fixed
    status = np.where(ok & ~contradiction, "feasible", np.where(~ok & proven_none & fixed, "infeasible", "unsolved"))
    not_found = np.char.add("the solver found no feasible point", np.where(
        optimal, np.char.add(np.char.mod("; the SOCP optimum at this layout is %.6g", psi_star), " N²"),
        " (not certified: certificate off)" if mode == "off" else np.char.add(" (not certified: the certificate is ",
                                                                               np.char.add(cert, ")"))))
    reason = np.select(
        [contradiction, ok, proven_none & fixed, proven_none],
        [np.char.add(f"contradiction: the forces found meet every constraint to {FEASIBILITY_TOL:g} N, but the "
                     "certificate (", np.char.add(prover, np.char.add(") says the stage is infeasible: ", why))),
         "", why, np.char.add("no feasible layout found; at the best layout found: ", why)], not_found)
    rows = pa.table({"status": status, "reason": reason, "psi_star": np.where(optimal, psi_star, math.nan),
                     "certificate": cert, "prover": prover,
                     "gap": np.where(optimal & ok, relative_gap(psi, psi_star), math.nan)})
    return rows, proof


ROBUST_COLUMNS = ("friction_rel_error", "placement_error_mm", "margin_wx", "margin_wy", "margin_wz", "margin_tx",
                  "margin_ty", "margin_tz", "force_headroom", "closing_speed", "load_headroom_N", "samples",
                  "violation_epsilon", "confidence",
                  "psi_nominal", "robust_cost", "robust_dual_gap", "robust_residual_N", "robust_cone_violation_N",
                  "robust_cap_margin_N")


def robust_check(plan, cap_limit, min_normal, headroom: float, tol: float = FEASIBILITY_TOL):
    """Why a robust plan fails on its own realisations ("" when it holds): the worst equilibrium residual, the
    worst friction-cone or shear violation (both over every realisation, :func:`~jaxgrasp.solvers.robust.plan_at`),
    and the commanded normal forces against ``[min_normal, cap_limit (1 − headroom)]``, each to ``tol`` (N);
    and the margin to that cap (N, ≥ 0 when it holds). Of plans held as arrays
    (:func:`~jaxgrasp.solvers.robust.stack_plans`): an array of reasons and one of margins."""
    fz = np.asarray(plan.fz, float)
    one = fz.ndim == 1
    fz = np.atleast_2d(fz)
    hi, lo = fz.max(-1), fz.min(-1)
    cap = np.broadcast_to(np.asarray(cap_limit, float) * (1.0 - headroom), hi.shape)
    res, cone = (np.broadcast_to(np.asarray(v, float), hi.shape) for v in (plan.residual, plan.cone_violation))
    margin = cap - hi
    fmin = np.broadcast_to(np.asarray(min_normal, float), hi.shape)
    tests = [(~(res <= tol), lambda i: f"equilibrium residual {res[i]:.3g} N > {tol:g}"),
             (~(cone <= tol), lambda i: f"friction or shear violated by {cone[i]:.3g} N"),
             (~(margin >= -tol), lambda i: f"a normal force {hi[i]:.4g} N above its cap {cap[i]:.4g} N"),
             (~(lo >= fmin - tol), lambda i: f"a normal force {lo[i]:.4g} N below min_normal {fmin[i]:g} N")]
    why = np.full(hi.shape, "", dtype=object)
    for i in np.flatnonzero(np.any([bad for bad, _ in tests], axis=0)):  # the failing plans only
        why[i] = "; ".join(say(i) for bad, say in tests if bad[i])
    if one:
        return str(why[0]), float(margin[0])
    return why.astype(str), margin


@functools.partial(jax.jit, static_argnames=("surface",))
def _frames_and_phi(radius, axis_scale, lat, lon, force_contact, friction, surface):
    """Rows' contact frames on the fruit and Φ of their forces, in one compiled call."""
    return surface_layout(radius, axis_scale, lat, lon, surface)[1], stability(force_contact, friction)


def robust_plans(res: BatchResult, rows, scenarios: Scenario, spec: Spec, robust, log=None, certificate="auto",
                 batch: int | None = None):
    """Each row's forces replaced by its robust plan (:mod:`jaxgrasp.solvers.robust`, SPEC §11).

    The commanded normal forces are the robust program's shared ``f_z``; the tangential forces
    reported are its witness at the nominal stage. A row whose robust program is infeasible
    becomes ``infeasible`` with the part of the uncertainty that makes it so. Every row's
    realisations are built at once; the program is solved by the batched interior point
    (:mod:`jaxgrasp.solvers.robust_ipm`, every row in one call) where ``certificate`` resolves to
    ``"jax"`` (:func:`certificate_mode`; ``"off"`` counts as its default), else by Clarabel row by
    row; the plans are checked, framed and scored in one pass. ``rows``: :func:`classify`'s table. ``batch``: the
    size the planned rows are padded to (at least the rows' count; :func:`robust_ahead` compiles it). Returns
    ``(res, rows, extra)``, Arrow tables, ``extra`` the robust columns of every row (:data:`ROBUST_COLUMNS`).
    """
    if spec.search_layout:
        # The layout was searched against the samples of ``robust.seed``; the exact plan at it is made
        # for fresh ones, independent of the layout, so the scenario guarantee (d = k) holds at it.
        robust = dataclasses.replace(robust, seed=robust.seed + 1)
    ev = res.evaluation
    fc, ff = np.array(ev.force_contact), np.array(ev.force_fruit)
    obj, cv, resid = np.array(ev.objectives), np.array(ev.cv), np.array(ev.residual)
    info = rows
    n = info.num_rows
    k = spec.num_contacts
    eps = robust.epsilon(k)
    mode = certificate_mode(certificate)
    if mode == "off":
        mode = certificate_mode("auto")
    status = info.column("status").to_numpy(zero_copy_only=False).astype(object)
    reason = info.column("reason").to_numpy(zero_copy_only=False).astype(object)
    gap = info.column("gap").to_numpy(zero_copy_only=False).astype(float)
    psi_nom = info.column("psi_star").to_numpy(zero_copy_only=False).astype(float)
    t = np.flatnonzero(status != "infeasible")  # infeasible only where the robust program is proven so
    sc = jax.tree.map(lambda a: np.asarray(a, dtype=np.float64)[t], scenarios)
    lat, lon = np.asarray(ev.lat)[t], np.asarray(ev.lon)[t]
    rise = np.zeros(len(t))
    cap_limit = sc.grasp_limit
    plan_cols = {c: np.full(n, math.nan) for c in ("psi", "dual", "residual", "cone_violation", "margin")}
    planned = np.zeros(n, bool)
    # The rows planned are padded to the chunk's size where it is small, so that chunks and runs whose
    # counts of rows to plan differ share the compiled programs (sub_bucket).
    size = sub_bucket(len(t), bucket(n)) if batch is None else max(batch, bucket(len(t)))
    if len(t):
        reals = realisations_batch(sc.radius, lat, lon, sc.wrench, sc.friction, robust, spec.surface,
                                   sc.axis_scale)  # at the found layout
        limited = np.isfinite(sc.effort_limit).any((1, 2))
        # The cap f_z ≤ f_g (1 − h) lowered by what the stage's load adds to held fingers (RobustSpec.load_headroom):
        # an effective f_g for the program, f_g − increase / (1 − h).
        rise = load_increase(reals) if robust.load_headroom else rise
        cap_limit = sc.grasp_limit - rise / (1.0 - robust.force_headroom)
        emap, elim = _effort_limits(sc)
        if mode == "jax":
            if log:
                log(f"  robust plans: {len(t)} rows in one interior-point call")
            found = solve_robust_rows(reals, cap_limit, sc.manipulation_limit, sc.min_normal, sc.weights,
                                      robust.force_headroom, emap, elim, friction=sc.friction, batch=size)
        else:  # Clarabel, the reference, row by row
            found = [solve_robust(reals.row(j), cap_limit[j], sc.manipulation_limit[j], sc.min_normal[j],
                                  sc.weights[j], robust.force_headroom, *((sc.effort_map[j], sc.effort_limit[j])
                                                                         if limited[j] else (None, None)),
                                  friction=sc.friction[j]) for j in range(len(t))]
        plan = found if mode == "jax" else stack_plans(found)
        optimal = plan.status == "optimal"
        # checked on its own realisations before it is called feasible
        failed, cap_margin = robust_check(plan, cap_limit, sc.min_normal, robust.force_headroom)
        failed = np.where(optimal, failed, "")
        ok = optimal & (failed == "")
        f = np.concatenate([plan.tangential[:, 0], plan.fz[..., None]], -1)  # (T, k, 3), the nominal stage's witness
        pad = np.minimum(np.arange(size), len(t) - 1)  # chunks of a sweep share the compiled call
        frame, phi = (np.asarray(a)[:len(t)] for a in _frames_and_phi(
            sc.radius[pad], sc.axis_scale[pad], lat[pad], lon[pad], f[pad], sc.friction[pad], spec.surface))
        s_ok = t[ok]
        fc[s_ok] = f[ok]
        ff[s_ok] = np.einsum("skij,skj->ski", np.asarray(frame), f)[ok]
        obj[s_ok] = np.stack([plan.psi, phi], -1)[ok]
        cv[s_ok] = np.where(plan.cone_violation <= FEASIBILITY_TOL, 0.0, plan.cone_violation)[ok]
        resid[s_ok] = plan.residual[ok]
        for c, v in (("psi", plan.psi), ("dual", plan.dual), ("residual", plan.residual),
                     ("cone_violation", plan.cone_violation), ("margin", cap_margin)):
            plan_cols[c][t] = np.where(optimal, v, math.nan)
        planned[t] = optimal
        # the rows' words: infeasible only where the robust program is proven so
        status[t] = np.where(ok, "feasible", np.where(failed != "", "unsolved",
                                                      np.where(plan.status == "infeasible", "infeasible", "unsolved")))
        reason[t] = np.where(ok, "", np.where(failed != "", np.char.add("robust plan fails its check: ", failed),
                                              np.char.add("robust plan: ", plan.reason.astype(str))))
        gap[t] = math.nan
        for c, v in (("status", status.astype(str)), ("reason", reason.astype(str)), ("gap", gap)):
            info = info.set_column(info.schema.get_field_index(c), c, pa.array(v))
    load = np.full(n, math.nan)
    load[t] = rise
    extra = pa.table({
        "friction_rel_error": np.full(n, robust.friction_rel_error), "placement_error_mm": np.full(n, robust.placement_error * 1e3),
        **{f"margin_{c}": np.full(n, float(m)) for c, m in zip(("wx", "wy", "wz", "tx", "ty", "tz"), robust.wrench_margin)},
        "force_headroom": np.full(n, robust.force_headroom), "closing_speed": [robust.closing_speed] * n,
        "load_headroom_N": load, "samples": [robust.samples] * n, "violation_epsilon": np.full(n, eps),
        "confidence": np.full(n, robust.confidence), "psi_nominal": psi_nom,
        "robust_cost": np.where(planned & (psi_nom > 0), plan_cols["psi"] / np.where(psi_nom > 0, psi_nom, 1.0), math.nan),
        "robust_dual_gap": plan_cols["psi"] - plan_cols["dual"], "robust_residual_N": plan_cols["residual"],
        "robust_cone_violation_N": plan_cols["cone_violation"], "robust_cap_margin_N": plan_cols["margin"]})
    ev = ev._replace(force_contact=fc, force_fruit=ff, objectives=obj, cv=cv, residual=resid)
    return res._replace(evaluation=ev), info, extra


def solve_batch(scenarios: Scenario, spec: Spec, settings: Settings, seed: int = 0, indices=None,
                certificate="auto"):
    """Solve a batch; returns ``(BatchResult as NumPy, rows, seconds)`` (:func:`solve_batch_with_proofs`)."""
    return solve_batch_with_proofs(scenarios, spec, settings, seed, indices, certificate)[:3]


def solve_batch_with_proofs(scenarios: Scenario, spec: Spec, settings: Settings, seed: int = 0, indices=None,
                            certificate="auto"):
    """Solve a batch; returns ``(BatchResult as NumPy, rows, seconds, proof)`` (:func:`classify_with_proofs`)."""
    S = scenarios.radius.shape[0]
    idx = np.arange(S) if indices is None else np.asarray(indices)
    fn = batch_solver(spec, settings)
    t0 = time.perf_counter()
    res = jax.block_until_ready(fn(scenario_keys(seed, idx), scenarios))
    t_solve = time.perf_counter() - t0
    res = jax.tree.map(np.asarray, res)
    rows, proof = classify_with_proofs(res, scenarios, spec, certificate)
    return res, rows, t_solve, proof
