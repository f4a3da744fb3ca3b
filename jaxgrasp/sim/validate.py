"""``jaxgrasp validate DIR``: every feasible row of a forces table simulated against its stage in MuJoCo MJX.

Each row is simulated against the **stage's own wrench** (the table's ``wx … tz``: the config's
stage wrench plus gravity on the fruit's mass, fruit frame), applied to the fruit as the external
load −w, never against a wrench rebuilt from the planned forces. The fingers do what the hand
does: each presses along its axis with its commanded normal force ``fz_i``; the tangential forces
are whatever friction gives. A plan that under-forces therefore drops the fruit.

The scene is free fingertips (:mod:`jaxgrasp.sim.scene`); a run whose configuration has a
``[hand]`` is simulated with that hand instead (:mod:`jaxgrasp.sim.validate_hand`).
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import jax
import numpy as np

from ..pipeline import outputs
from ..pipeline.config import ConfigError
from ..pipeline.outputs import SEMI_AXIS_COLUMNS, WRENCH_COLUMNS
from . import validate_hand
from .scene import MIN_CONTROL_N, SimOptions, scene_xml, validate_rows  # noqa: F401  (the validation API)


def rows_from_table(table, k, mesh=None):
    """Validation inputs from ``forces.csv`` rows (dicts of strings or numbers), batched; ``mesh``: the
    run's :class:`~jaxgrasp.model.mesh.FruitMesh` (its rows' points and normals from the surface)."""
    if not table:
        return []
    col = lambda name: np.array([float(r[name]) for r in table])  # noqa: E731
    idx = range(1, k + 1)
    lat = np.radians(np.stack([col(f"lat_deg_{i}") for i in idx], 1))
    lon = np.radians(np.stack([col(f"lon_deg_{i}") for i in idx], 1))
    normals = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], -1)  # SPEC §3
    F = np.stack([np.stack([col(f"fruit_f{c}_{i}") for c in "xyz"], -1) for i in idx], 1)
    fz = np.maximum(np.stack([col(f"fz_{i}") for i in idx], 1), 0.0)
    wrench = np.stack([col(c) for c in WRENCH_COLUMNS], 1)
    radius, mass, friction = col("radius"), col("mass"), col("friction")
    rows = [dict(radius=radius[j], mass=mass[j], friction=friction[j], lat=lat[j], lon=lon[j], F=F[j],
                 normals=normals[j], fz=fz[j], wrench=wrench[j]) for j in range(len(table))]
    ellipsoid = SEMI_AXIS_COLUMNS[0] in table[0]
    if mesh is not None or ellipsoid:  # points and normals on the surface (SPEC §12), as the plan had them
        import jax.numpy as jnp

        from ..model.contact import ellipsoid_contacts
        from ..model.mesh import mesh_contacts

        semi = np.stack([col(c) for c in SEMI_AXIS_COLUMNS], 1) if ellipsoid else np.repeat(radius[:, None], 3, 1)
        args = (jnp.asarray(semi), jnp.asarray(lat), jnp.asarray(lon))
        pts, frames = (np.asarray(a, float) for a in (ellipsoid_contacts(*args) if ellipsoid else
                                                      mesh_contacts(mesh, *args)))
        for j, r in enumerate(rows):
            r.update(points=pts[j], frames=frames[j], normals=-frames[j][..., 2],
                     **({"semi_axes": semi[j]} if ellipsoid else {"mesh": mesh}))
    return rows


def _run_mesh(source: dict):
    """The fruit mesh a run's ``config.json`` names (None for other shapes); a one-line error if it is gone."""
    fr = source.get("fruit", {})
    if fr.get("shape") != "mesh":
        return None
    from ..model.mesh import MeshError, load_mesh

    try:
        return load_mesh(fr["mesh"], fr.get("scale", 1.0))
    except MeshError as e:
        raise ConfigError(f"validate: the run's fruit mesh: {e}") from None


def read_forces(path: Path) -> tuple[list[dict], int]:
    """The rows of a ``forces.csv`` and its contact count; a one-line error if it is not one."""
    if not path.is_file():
        raise ConfigError(f"validate: {str(path)!r} not found; run `jaxgrasp solve` or `jaxgrasp sweep` first")
    with open(path, newline="") as fh:
        table = list(csv.DictReader(fh))
    if not table:
        raise ConfigError(f"validate: {str(path)!r} has no rows")
    k = sum(1 for c in table[0] if c.startswith("fz_"))
    need = ["scenario", "stage", "radius", "mass", "friction", "status", *WRENCH_COLUMNS] + [
        f"{c}_{i}" for i in range(1, k + 1) for c in ("lat_deg", "lon_deg", "fz", "fruit_fx", "fruit_fy", "fruit_fz")]
    missing = [c for c in need if c not in table[0]]
    if k < 2 or missing:
        hint = ("; tables without the stage wrench come from an older jaxgrasp: rerun `jaxgrasp solve` or `sweep`"
                if set(WRENCH_COLUMNS) & set(missing) else "")
        raise ConfigError(f"validate: {str(path)!r} lacks columns {missing or ['fz_1', 'fz_2']}{hint}")
    return table, k


def failure(sim: dict, opt: SimOptions) -> str:
    """Why a simulated row failed, in words ("" when it held)."""
    why = []
    if not math.isfinite(sim["slip_mm"]):
        why.append("the simulation diverged")
    else:
        if sim["slip_mm"] >= opt.slip_tol_mm:
            why.append(f"slip {sim['slip_mm']:.2f} mm ≥ {opt.slip_tol_mm:g} mm")
        if sim["rotation_deg"] >= opt.rot_tol_deg:
            why.append(f"rotation {sim['rotation_deg']:.2f}° ≥ {opt.rot_tol_deg:g}°")
    return "; ".join(why)


def run_validate(run_dir, *, batch: int = 256, opt: SimOptions | None = None, fingertips: bool = False,
                 log=print) -> dict:
    """``jaxgrasp validate DIR``: simulate every feasible row of ``DIR/forces.csv`` against its stage.

    When the run's ``config.json`` has a ``[hand]`` the hand itself is simulated, posed by IK
    and driven by the planned actuator efforts (:mod:`jaxgrasp.sim.validate_hand`); otherwise, or
    with ``fingertips``, free fingertips press along the normals (:mod:`jaxgrasp.sim.scene`).

    Writes ``DIR/validation.csv`` (one row per row of forces.csv, same identifying
    columns; rows that are not feasible are not simulated and have ``held`` empty),
    ``DIR/validation.md`` (naming every row that failed and why), ``DIR/validation.json`` and
    ``DIR/validation.png``.
    """
    run = Path(run_dir)
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ConfigError(f"--batch {batch!r}: must be an integer >= 1 (rows per vmapped MJX call; default 256)")
    table, k = read_forces(run / "forces.csv")
    opt = opt or SimOptions()
    setup = None
    cfg_path = run / "config.json"
    source = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    mesh = _run_mesh(source)
    if not fingertips and "hand" in source:
        setup = validate_hand.HandSetup(source)
    log(f"jaxgrasp validate: writing {run}/validation.csv, validation.md, validation.json, validation.png")
    errors = {i: row_error(r, k, opt) for i, r in enumerate(table)}
    feas = [i for i, r in enumerate(table) if r["status"] == "feasible" and not errors[i]]
    mode = f"the {setup.hand.name} hand ({', '.join(setup.fingers)})" if setup else "fingertips"
    log(f"jaxgrasp validate: {len(feas)} feasible rows of {len(table)}, {k} fingers, {mode}, {opt.steps} steps of "
        f"{opt.timestep * 1e3:g} ms, against each row's stage wrench")
    t0 = time.perf_counter()
    rows = rows_from_table([table[i] for i in feas], k, mesh)
    if setup is None:
        sims = validate_rows(rows, opt, batch=batch, log=log)
    else:
        bad = validate_hand.prepare_rows(setup, rows, opt)
        for j, why in bad.items():
            errors[feas[j]] = why
        keep = [j for j in range(len(rows)) if j not in bad]
        feas = [feas[j] for j in keep]
        sims = validate_hand.validate_rows(setup, [rows[j] for j in keep], opt, batch=min(batch, 64), log=log)
    seconds = time.perf_counter() - t0
    by_row = dict(zip(feas, sims))
    out = []
    for i, r in enumerate(table):
        row = {c: r[c] for c in ("scenario", "stage", "radius", "mass", "friction", "status")}
        row["error"] = errors[i]
        s = by_row.get(i)
        row["held"] = "" if s is None else s["held"]
        row["failure"] = "" if s is None else failure(s, opt)
        row["slip_mm"] = math.nan if s is None else s["slip_mm"]
        row["rotation_deg"] = math.nan if s is None else s["rotation_deg"]
        row["peak_normal_force"] = math.nan if s is None else s["peak_fz"]
        for j in range(k):
            # the normal force commanded (with the hand: the normal part of the planned effort's force)
            row[f"planned_fz_{j + 1}"] = float(s["planned_fz"][j]) if s is not None else float(r[f"fz_{j + 1}"])
            row[f"sim_fz_{j + 1}"] = math.nan if s is None else float(s["sim_fz"][j])
            row[f"fz_error_{j + 1}"] = math.nan if s is None else float(s["fz_error"][j])
        out.append(row)
    outputs.write_csv(run / "validation.csv", out)
    held = [row for row in out if row["held"] is True]
    failed = [row for row in out if row["held"] is False]
    # Planned vs simulated normal force over the rows that held (a dropped fruit has no contact force).
    err = np.array([[row[f"fz_error_{j + 1}"] for j in range(k)] for row in held])
    summary = {"forces_sha256": outputs.file_sha256(run / "forces.csv"), "rows": len(table), "simulated": len(sims),
               "held": len(held),
               "held_percent": 100.0 * len(held) / len(sims) if sims else math.nan,
               "failed": [{c: row[c] for c in ("scenario", "stage", "radius", "mass", "friction", "failure")}
                          for row in failed],
               "mean_abs_fz_error_N": float(np.mean(np.abs(err))) if err.size else math.nan,
               "seconds": seconds, "steps": opt.steps, "scene": setup.hand.name if setup else "fingertips",
               "env_steps_per_second": len(sims) * opt.steps / seconds if sims else math.nan}
    lines = [f"# Validation of {run}", "",
             f"MuJoCo MJX, {mode}, {opt.steps} steps of {opt.timestep * 1e3:g} ms ({opt.settle_s:g} s settle, "
             f"{opt.ramp_s:g} s load ramp, {opt.hold_s:g} s hold), elliptic cones, impratio {opt.impratio:g}; "
             f"each row's commanded normal forces against its stage wrench.", "",
             f"- held: {len(held)} of {len(sims)} simulated rows (slip < {opt.slip_tol_mm} mm, rotation < "
             f"{opt.rot_tol_deg}°)",
             f"- mean |simulated − planned| normal force over the rows held: {summary['mean_abs_fz_error_N']:.3g} N",
             f"- {summary['env_steps_per_second']:.3g} environment steps per second on "
             f"{jax.devices()[0].platform} ({seconds:.1f} s including compilation)", ""]
    if failed:
        lines += ["| scenario | stage | radius (m) | mass (kg) | friction | why it failed |", "|---|---|---|---|---|---|"]
        lines += [f"| {r['scenario']} | {r['stage']} | {float(r['radius']):.4g} | {float(r['mass']):.4g} | "
                  f"{float(r['friction']):.3g} | {r['failure']} |" for r in failed]
        lines.append("")
    outputs.write_text(run / "validation.md", "\n".join(lines))
    outputs.write_json(run / "validation.json", summary)
    _plot(run / "validation.png", out, k, opt.slip_tol_mm)
    log("\n".join(lines[3:6]))
    for r in failed[:10]:
        log(f"  failed: scenario {r['scenario']} {r['stage']} (r {float(r['radius']):.4g} m, μ {float(r['friction']):.3g}): "
            f"{r['failure']}")
    return summary


def row_error(r, k, opt: SimOptions) -> str:
    """Why a forces.csv row cannot be simulated ("" when it can)."""
    try:
        vals = {c: float(r[c]) for c in ("radius", "mass", "friction", *SEMI_AXIS_COLUMNS) if c in r}
        for i in range(1, k + 1):
            for c in ("lat_deg", "lon_deg", "fz", "fruit_fx", "fruit_fy", "fruit_fz"):
                vals[f"{c}_{i}"] = float(r[f"{c}_{i}"])
    except (TypeError, ValueError) as e:
        return f"not a number: {e}"
    bad = [c for c, v in vals.items() if not math.isfinite(v)]
    if bad:
        return f"non-finite {', '.join(bad)}"
    if min(v for c, v in vals.items() if c in ("radius", "mass", "friction", *SEMI_AXIS_COLUMNS)) <= 0:
        return "radius, mass, friction and the semi-axes must be > 0"
    lat = np.radians([vals[f"lat_deg_{i}"] for i in range(1, k + 1)])
    lon = np.radians([vals[f"lon_deg_{i}"] for i in range(1, k + 1)])
    n = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], 1)
    tips = (vals["radius"] + opt.pad_radius) * n
    for i in range(k):
        for j in range(i):
            if np.linalg.norm(tips[i] - tips[j]) < 2 * opt.pad_radius:
                return f"fingertips {j + 1} and {i + 1} overlap (pad radius {opt.pad_radius} m)"
    return ""


def _plot(path, out, k, slip_tol_mm: float = 2.0):
    outputs.save_figure(path, validation_figure(out, k, slip_tol_mm), dpi=100)


def validation_figure(out, k, slip_tol_mm: float = 2.0):
    """``validation.png``: simulated against planned normal force, and fruit displacement against radius,
    each stage in its own colour; dropped rows as red crosses, the slip tolerance as a line."""
    from ..plots import Figure

    sim = [r for r in out if r["held"] != ""]
    fig = Figure(figsize=(10, 3.9))
    axes = fig.subplots(1, 2)
    stages = list(dict.fromkeys(r["stage"] for r in sim))
    colours = {st: f"C{i}" for i, st in enumerate(stages)}
    lim = 0.0
    for st in stages:
        rs = [r for r in sim if r["stage"] == st]
        P = np.array([[r[f"planned_fz_{j + 1}"] for j in range(k)] for r in rs], float).ravel()
        S = np.array([[r[f"sim_fz_{j + 1}"] for j in range(k)] for r in rs], float).ravel()
        axes[0].plot(P, S, ".", ms=5, color=colours[st], label=st)
        lim = max(lim, np.nanmax(P, initial=0), np.nanmax(S, initial=0))
        held = [r for r in rs if r["held"]]
        axes[1].scatter([float(r["radius"]) * 100 for r in held], [r["slip_mm"] for r in held], s=14,
                        color=colours[st], label=f"{st}: held {len(held)} of {len(rs)}")
        dropped = [r for r in rs if not r["held"]]
        if dropped:
            axes[1].scatter([float(r["radius"]) * 100 for r in dropped], [r["slip_mm"] for r in dropped], s=30,
                            marker="x", color="red", label=f"{st}: dropped {len(dropped)}")
    axes[0].plot([0, lim * 1.05], [0, lim * 1.05], "k--", lw=0.8, label="simulated = planned")
    axes[0].set_xlabel("planned normal force [N]")
    axes[0].set_ylabel("simulated normal force [N]")
    axes[0].legend(fontsize=7)
    axes[1].axhline(slip_tol_mm, color="k", ls=":", lw=0.8, label=f"slip tolerance {slip_tol_mm:g} mm")
    axes[1].set_yscale("symlog", linthresh=0.1)
    axes[1].set_ylim(bottom=0)
    axes[1].set_xlabel("fruit radius [cm]")
    axes[1].set_ylabel("fruit displacement over the hold [mm]")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    return fig
