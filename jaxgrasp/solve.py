"""The orchestrator: config → batched scenarios → solver → polish → certificate → outputs.

Reads top to bottom as the pipeline of ``jaxgrasp solve``:

1. :func:`build_scenarios` turns a :class:`~jaxgrasp.config.Config` into a batch of
   :class:`~jaxgrasp.problem.Scenario` (one per stage) and a static
   :class:`~jaxgrasp.problem.Spec`; a hand contributes actuator effort maps from IK.
2. :func:`batch_solver` compiles one vmapped run per (Spec, settings) and reuses it.
3. :func:`solve_batch` runs it, applies the optax polish, certifies every answer with
   the SOCP optimum Ψ* and classifies it as ``feasible`` / ``infeasible`` / ``unsolved``.
4. :func:`write_outputs` writes ``forces.csv``, ``fronts.npz``, ``summary.json`` and
   ``fronts.png``.

Statuses: ``feasible`` — every constraint holds to :data:`FEASIBILITY_TOL` and
equilibrium is exact; ``infeasible`` — proven: the SOCP at the (fixed) layout is
infeasible, with the reason; ``unsolved`` — the solver found no feasible point but
infeasibility is not proven (searched layouts, or the certificate switched off).
"""

from __future__ import annotations

import csv
import functools
import json
import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import __version__, ade, nsga2
from .certificate import certify, relative_gap
from .config import Config, ConfigError
from .numerics import solver_compiler_options
from .problem import (
    Scenario,
    Spec,
    bounds,
    evaluate,
    evaluate_population,
    layout_grasp,
    make_scenario,
    prepare,
    scalar_fitness,
)
from .refine import refine as refine_one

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

    @classmethod
    def from_config(cls, cfg: Config) -> "Settings":
        # The compile-relevant subset of [solver], by field name (seed, formulation and
        # certificate act outside the compiled run).
        return cls(**{name: getattr(cfg.solver, name) for name in cls.__dataclass_fields__})


def _rpy_matrix(rpy):
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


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


def build_scenarios(cfg: Config):
    """Batch of scenarios (one per stage, leading axis S) and the problem's Spec."""
    from .hand import layout_effort_maps, load_hand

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
        T[:3, :3] = _rpy_matrix(np.deg2rad(cfg.hand.rpy_deg))
        T[:3, 3] = cfg.hand.position
        emap, elim, err, ok = layout_effort_maps(hand, cfg.hand.fingers, T, fr.radius, lat0, lon0)
        bad = [i for i in range(k) if not bool(ok[i])]
        if bad:
            msg = "; ".join(f"contact {i + 1} ({cfg.hand.fingers[i]}): {1e3 * float(err[i]):.1f} mm short" for i in bad)
            raise ConfigError(f"[hand] unreachable layout: the fingers cannot touch the contact points at this hand pose "
                              f"({msg}); move [hand] position/rpy_deg or the contacts")
        num_act = emap.shape[1]
    scs = []
    for st in cfg.stages:
        w = np.asarray(st.wrench, dtype=float)
        if st.include_gravity:
            w = w + np.array([0, 0, fr.mass * 9.81, 0, 0, 0])
        check_stage_holdable(fr, k, st.name, w)
        scs.append(make_scenario(
            radius=fr.radius, mass=fr.mass, friction=fr.friction, grasp_limit=fr.grasp_limit,
            manipulation_limit=fr.manipulation_limit, min_normal=fr.min_normal, weights=cfg.weights,
            wrench=st.wrench, include_gravity=st.include_gravity, lat=lat0, lon=lon0, lat_bounds=latb,
            lon_bounds=lonb, min_separation=np.deg2rad(ct.min_separation_deg) if ct.search else 0.0,
            effort_map=emap, effort_limit=elim))
    batch = jax.tree.map(lambda *a: jnp.stack(a), *scs)
    spec = Spec(num_contacts=k, num_actuators=num_act, search_layout=ct.search, formulation=cfg.solver.formulation)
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


def _solve_one(key, sc: Scenario, spec: Spec, settings: Settings):
    eq = prepare(sc)
    lo, hi = bounds(sc, spec)
    if settings.algorithm == "nsga2":
        def ev(X):
            e = evaluate_population(X, sc, eq, spec)
            return e.objectives, e.cv

        params = nsga2.Params(settings.crossover_prob, settings.mutation_prob)
        state, hist = nsga2.run(key, ev, lo, hi, population_size=settings.population,
                                generations=settings.generations, params=params)
        i = nsga2.select(state, settings.select)
        x = state.X[i]
        pop = evaluate_population(state.X, sc, eq, spec)
        mask = (state.rank == 0) & (state.CV <= 0)
        front = (state.F, mask, pop.force_contact, pop.lat, pop.lon)
        best_psi = hist.best_psi
    else:
        strat = ade.AdaptiveDE(settings.population, lo.shape[0])
        fit = lambda X: scalar_fitness(evaluate_population(X, sc, eq, spec), sc)  # noqa: E731
        x, _, hist = ade.run_scalar(strat, key, fit, lo, hi, strat.default_params(lo, hi),
                                    generations=settings.generations)
        e = evaluate(x, sc, eq, spec)
        n = settings.population
        mask = jnp.zeros(n, bool).at[0].set(e.cv <= 0)
        pad = lambda a: jnp.zeros((n,) + a.shape, a.dtype).at[0].set(a)  # noqa: E731
        front = (pad(e.objectives), mask, pad(e.force_contact), pad(e.lat), pad(e.lon))
        best_psi = jnp.where(hist.best_fitness <= jnp.sum(sc.weights) * sc.grasp_limit**2, hist.best_fitness, jnp.inf)
    ev0 = evaluate(x, sc, eq, spec)
    if settings.refine and not spec.search_layout and spec.formulation == "nullspace":
        x, ev, took = refine_one(x, sc, eq, spec)
    else:
        ev, took = ev0, jnp.array(False)
    return BatchResult(x, ev, ev0.objectives[0], took, *front, best_psi)


@functools.lru_cache(maxsize=32)
def batch_solver(spec: Spec, settings: Settings):
    """Compiled ``(keys (S,), scenarios) -> BatchResult`` for one problem shape.

    Cached: a second call with new data of the same shapes reuses the compilation.
    """
    return jax.jit(jax.vmap(lambda key, sc: _solve_one(key, sc, spec, settings)),
                   compiler_options=solver_compiler_options(spec.search_layout))


def scenario_keys(seed: int, indices) -> jnp.ndarray:
    """Key of scenario i = fold_in(key(seed), i): independent of batch and chunking."""
    base = jax.random.key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(indices, dtype=jnp.uint32))


def classify(result: BatchResult, scenarios: Scenario, spec: Spec, certificate: bool = True):
    """Certificates, gaps and statuses per scenario, as NumPy records."""
    ev = result.evaluation
    S = ev.cv.shape[0]
    rows = []
    for s in range(S):
        sc = jax.tree.map(lambda a: np.asarray(a[s], dtype=np.float64), scenarios)
        lat, lon = np.asarray(ev.lat[s], np.float64), np.asarray(ev.lon[s], np.float64)
        g = np.asarray(ev.constraints[s])
        ok = bool(np.all(g <= FEASIBILITY_TOL))
        psi_star, cert_status, reason = float("nan"), "off", ""
        if certificate:
            _, _, G = layout_grasp(sc.radius, jnp.asarray(lat), jnp.asarray(lon))
            cert = certify(np.asarray(G, dtype=np.float64), sc.wrench, sc.friction, sc.grasp_limit,
                           sc.manipulation_limit, sc.min_normal, sc.weights, sc.effort_map, sc.effort_limit)
            cert_status, reason = cert.status, cert.reason
            psi_star = cert.psi_star
        if ok:
            status, reason = "feasible", ""
        elif cert_status == "infeasible" and not spec.search_layout:
            status = "infeasible"
        elif cert_status == "infeasible":
            status = "unsolved"
            reason = f"no feasible layout found; at the best layout found: {reason}"
        else:
            status = "unsolved"
            reason = ("the solver found no feasible point"
                      + (f"; the SOCP optimum at this layout is {psi_star:.6g} N²" if cert_status == "optimal" else
                         " (not certified: certificate off)"))
        psi = float(ev.objectives[s, 0])
        rows.append(dict(status=status, reason=reason, psi_star=psi_star, certificate=cert_status,
                         gap=float(relative_gap(psi, psi_star)) if cert_status == "optimal" and ok else float("nan")))
    return rows


def solve_batch(scenarios: Scenario, spec: Spec, settings: Settings, seed: int = 0, indices=None,
                certificate: bool = True):
    """Solve a batch; returns ``(BatchResult as NumPy, rows, seconds)``."""
    S = scenarios.radius.shape[0]
    idx = np.arange(S) if indices is None else np.asarray(indices)
    fn = batch_solver(spec, settings)
    t0 = time.perf_counter()
    res = jax.block_until_ready(fn(scenario_keys(seed, idx), scenarios))
    t_solve = time.perf_counter() - t0
    res = jax.tree.map(np.asarray, res)
    rows = classify(res, scenarios, spec, certificate)
    return res, rows, t_solve


# ------------------------------------------------------------------ outputs

def _f32(v) -> float:
    return float(f"{float(v):.7g}")


def force_table(scenarios: Scenario, res: BatchResult, rows, stage_names, k: int, scenario_index=None):
    """The rows of ``forces.csv`` (list of dicts, column order fixed; see the README)."""
    ev = res.evaluation
    out = []
    for s, info in enumerate(rows):
        row = {
            "scenario": int(s if scenario_index is None else scenario_index[s]),
            "stage": stage_names[s],
            # Inputs are held in float32: written back at float32 precision (0.062, not 0.061999999).
            "radius": _f32(scenarios.radius[s]), "mass": _f32(scenarios.mass[s]),
            "friction": _f32(scenarios.friction[s]), "grasp_limit": _f32(scenarios.grasp_limit[s]),
            "manipulation_limit": _f32(scenarios.manipulation_limit[s]), "min_normal": _f32(scenarios.min_normal[s]),
            "status": info["status"],
            "psi": float(ev.objectives[s, 0]), "phi": float(ev.objectives[s, 1]), "cv": float(ev.cv[s]),
            "equilibrium_residual": float(ev.residual[s]),
            "psi_star": info["psi_star"], "gap": info["gap"],
            "psi_evolution": float(res.psi_evolution[s]), "refined": bool(res.refined[s]),
            "reason": info["reason"],
        }
        for i in range(k):
            j = i + 1
            row[f"lat_deg_{j}"] = math.degrees(float(ev.lat[s, i]))
            row[f"lon_deg_{j}"] = math.degrees(float(ev.lon[s, i]))
            row[f"fx_{j}"], row[f"fy_{j}"], row[f"fz_{j}"] = (float(v) for v in ev.force_contact[s, i])
            row[f"Fx_{j}"], row[f"Fy_{j}"], row[f"Fz_{j}"] = (float(v) for v in ev.force_fruit[s, i])
        out.append(row)
    return out


def _atomic_write(path: Path, write):
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    tmp.replace(path)


def write_csv(path: Path, table):
    def w(tmp):
        with open(tmp, "w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=list(table[0]))
            wr.writeheader()
            for row in table:
                wr.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
    _atomic_write(path, w)


def plot_fronts(path: Path, res: BatchResult, rows, stage_names):
    from matplotlib.figure import Figure  # no pyplot: leaves the caller's backend alone (notebooks)

    S = len(stage_names)
    fig = Figure(figsize=(4.2 * S, 3.6))
    axes = fig.subplots(1, S, squeeze=False)
    for s, ax in enumerate(axes[0]):
        m = res.front_mask[s]
        F = res.front_objectives[s][m]
        if len(F):
            o = np.argsort(F[:, 0])
            ax.plot(F[o, 0], F[o, 1], ".-", ms=4, lw=0.8, label="first front")
        sel = res.evaluation.objectives[s]
        ax.plot(sel[0], sel[1], "r*", ms=11, label="selected")
        if math.isfinite(rows[s]["psi_star"]):
            ax.axvline(rows[s]["psi_star"], color="k", ls="--", lw=0.8, label="Ψ* (SOCP)")
        ax.set_title(f"{stage_names[s]} — {rows[s]['status']}")
        ax.set_xlabel("Ψ = Σ Q f_z²  [N²]")
        ax.set_ylabel("Φ (−1 along normals, 0 cone edge)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    _atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))


def device_info() -> dict:
    d = jax.devices()[0]
    return {"platform": d.platform, "device": str(d.device_kind), "count": jax.device_count(),
            "host": platform.node(), "jax": jax.__version__, "jaxgrasp": __version__}


def run_solve(cfg: Config, out_dir: str | Path, *, certificate: bool | None = None, log=print) -> dict:
    """``jaxgrasp solve``: solve every stage of the config and write the outputs."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scenarios, spec = build_scenarios(cfg)
    settings = Settings.from_config(cfg)
    cert_on = cfg.solver.certificate if certificate is None else certificate
    names = [s.name for s in cfg.stages]
    log(f"jaxgrasp solve: {len(names)} stage(s), {cfg.contacts.count} contacts"
        f"{' (layout searched)' if spec.search_layout else ''}, {settings.algorithm} population {settings.population} "
        f"× {settings.generations} generations on {jax.devices()[0].platform}")
    res, rows, t_solve = solve_batch(scenarios, spec, settings, cfg.solver.seed, certificate=cert_on)
    table = force_table(scenarios, res, rows, names, spec.num_contacts, scenario_index=[0] * len(names))
    write_csv(out / "forces.csv", table)
    def fronts(tmp):
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, stage=np.array(names), objectives=res.front_objectives, mask=res.front_mask,
                                force_contact=res.front_forces, lat=res.front_lat, lon=res.front_lon,
                                best_psi=res.best_psi)
    _atomic_write(out / "fronts.npz", fronts)
    plot_fronts(out / "fronts.png", res, rows, names)
    summary = {
        "config_sha256": cfg.digest(), "stages": names,
        "counts": {st: sum(r["status"] == st for r in rows) for st in ("feasible", "infeasible", "unsolved")},
        "solver": settings.__dict__, "formulation": spec.formulation, "search_layout": spec.search_layout,
        "seconds": {"solve_including_compile": t_solve, "total": time.perf_counter() - t0},
        "device": device_info(),
        "stages_detail": [{"stage": n, **{k: table[i][k] for k in ("status", "psi", "phi", "psi_star", "gap",
                                                                   "equilibrium_residual", "reason")}}
                          for i, n in enumerate(names)],
    }
    _atomic_write(out / "config.json", lambda tmp: tmp.write_text(json.dumps(cfg.source, indent=1)))
    _atomic_write(out / "summary.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=2, default=float)))
    for r in summary["stages_detail"]:
        gap = f", gap {100 * r['gap']:.3f} % to Ψ* = {r['psi_star']:.6g}" if math.isfinite(r["gap"]) else ""
        why = f" — {r['reason']}" if r["reason"] else ""
        log(f"  {r['stage']:<14} {r['status']:<10} Ψ = {r['psi']:.6g} N², Φ = {r['phi']:.4f}{gap}{why}")
    log(f"wrote {out}/forces.csv, fronts.npz, fronts.png, summary.json ({summary['seconds']['total']:.1f} s)")
    return summary
