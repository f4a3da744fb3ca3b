"""Physics validation of force tables in MuJoCo MJX (SPEC §10).

This module's scene is free fingertips; a run whose configuration has a ``[hand]``
is simulated with that hand instead (:mod:`jaxgrasp.validate_hand`).

Scene (generated from the same data the optimiser uses): the fruit is a free sphere
with its radius, mass and friction; one spherical fingertip of the pad radius per
contact, on a slide joint aimed at the fruit centre and placed touching the fruit at
the planned contact point; a ``motor`` actuator on each slide whose control is the
planned normal force f_z. Gravity is off in the model: the stage wrench w (gravity
already in it when the stage asks) is applied to the fruit as the external load
−w through ``xfrc_applied``, ramped in after the grip settles. Fingertips collide
only with the fruit. The simulated normal force of finger i is the constraint force
on its slide joint (friction acts across the slide axis and does not enter it).

Success (``held``): the fruit's centre moves less than ``slip_tol_mm`` and it turns
less than ``rot_tol_deg`` over the rollout.

Contact defaults and why (``tests/test_validate.py`` holds a fruit with a known
Coulomb margin and drops it below): elliptic cones, condim 3 (point contact with
friction, as in the optimiser's model), ``impratio = 10`` so that the soft
tangential constraint approaches the hard Coulomb cone, ``solref = (0.002, 1)`` and
``solimp = (0.95, 0.99, 0.001)`` for a stiff, barely penetrating contact, timestep
0.5 ms. Soft contacts still creep under tangential load, so forces near the cone's
edge (the min-Ψ solutions sit on it, Φ ≈ 0) need a margin: ``force_scale`` multiplies
the planned normals (SPEC §10 saw about 25 % needed).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

MIN_CONTROL_N = 1e-3  # planned normal forces below this are simulated as a resting finger (see validate_rows)


@dataclass(frozen=True)
class SimOptions:
    timestep: float = 0.0005
    settle_s: float = 0.05
    ramp_s: float = 0.05
    hold_s: float = 0.2
    impratio: float = 10.0
    solref: tuple = (0.002, 1.0)
    solimp: tuple = (0.95, 0.99, 0.001)
    cone: str = "elliptic"
    tip_mass: float = 0.01
    tip_damping: float = 2.0
    pad_radius: float = 0.005
    slip_tol_mm: float = 2.0
    rot_tol_deg: float = 5.0
    force_scale: float = 1.0

    @property
    def steps(self) -> int:
        return int(round((self.settle_s + self.ramp_s + self.hold_s) / self.timestep))


def scene_xml(radius: float, mass: float, friction: float, contact_normals, opt: SimOptions = SimOptions(),
              centre=None) -> str:
    """MJCF of one validation scene; ``contact_normals (k, 3)`` outward unit normals.

    ``centre`` (m) puts the fruit off the origin that the fingers aim at (a placement
    error): each fingertip still moves along its planned axis and starts touching the fruit.
    """
    n = np.asarray(contact_normals, float)
    c = np.zeros(3) if centre is None else np.asarray(centre, float)
    inertia = 0.4 * mass * radius**2
    tips = []
    for i, ni in enumerate(n):
        # the point t·n on the planned axis at distance r + pad from the fruit's centre
        b = float(ni @ c)
        disc = b * b - float(c @ c) + (radius + opt.pad_radius) ** 2
        if disc <= 0:
            raise ValueError(f"finger {i + 1}'s axis misses the fruit (centre offset {np.linalg.norm(c) * 1e3:.1f} mm)")
        pos = (b + math.sqrt(disc)) * ni
        axis = -ni
        tips.append(
            f'<body name="tip{i}" pos="{pos[0]:.9g} {pos[1]:.9g} {pos[2]:.9g}">'
            f'<joint name="slide{i}" type="slide" axis="{axis[0]:.9g} {axis[1]:.9g} {axis[2]:.9g}" '
            f'damping="{opt.tip_damping}"/>'
            f'<geom type="sphere" size="{opt.pad_radius}" mass="{opt.tip_mass}" contype="2" conaffinity="1" '
            f'friction="{friction} 0.0 0.0"/></body>')
    acts = "".join(f'<motor joint="slide{i}" gear="1"/>' for i in range(len(n)))
    return f"""<mujoco>
  <option timestep="{opt.timestep}" gravity="0 0 0" cone="{opt.cone}" impratio="{opt.impratio}"
          integrator="implicitfast"/>
  <default><geom condim="3" solref="{opt.solref[0]} {opt.solref[1]}"
           solimp="{opt.solimp[0]} {opt.solimp[1]} {opt.solimp[2]}"/></default>
  <worldbody>
    <body name="fruit" pos="{c[0]:.9g} {c[1]:.9g} {c[2]:.9g}"><freejoint/>
      <geom type="sphere" size="{radius}" contype="1" conaffinity="2" friction="{friction} 0.0 0.0"/>
      <inertial pos="0 0 0" mass="{mass}" diaginertia="{inertia} {inertia} {inertia}"/>
    </body>
    {''.join(tips)}
  </worldbody>
  <actuator>{acts}</actuator>
</mujoco>"""


def batch_models(rows, opt: SimOptions, xml=None):
    """Stacked MJX models and their initial data ``(mx, dx)``, leading axis len(rows).

    Each row: ``radius``, ``mass``, ``friction``, ``normals (k, 3)`` and optionally ``centre``
    (the fruit's offset from where the fingers aim, see :func:`scene_xml`). ``xml(row)`` builds
    another scene instead (the hand's, :mod:`jaxgrasp.validate_hand`); its models must differ
    only in values, not in structure.
    """
    import mujoco
    from mujoco import mjx

    xml = xml or (lambda r: scene_xml(r["radius"], r["mass"], r["friction"], r["normals"], opt, centre=r.get("centre")))
    # Models are converted and stacked on the host, then sent to the device once: per-row
    # device arrays and a device-side stack of every leaf cost about 4x more (CPU, 256 rows).
    with jax.default_device(jax.devices("cpu")[0]):
        mxs = [mjx.put_model(mujoco.MjModel.from_xml_string(xml(r)), impl="jax") for r in rows]
        # MJX keeps geom_rbound_hfield as static (hashed) metadata, so models of different
        # radii do not stack. It only culls height-field collisions (there are none here):
        # give every model the elementwise maximum so that one compiled rollout serves all.
        common = np.max([m._impl.geom_rbound_hfield for m in mxs], axis=0)
        mxs = [m.replace(_impl=m._impl.replace(geom_rbound_hfield=common)) for m in mxs]
        mx = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *mxs)
        dx0 = mjx.make_data(mxs[0], impl="jax")
    mx = jax.device_put(mx)
    dx0 = jax.device_put(dx0)
    return mx, jax.tree.map(lambda a: jnp.broadcast_to(a, (len(rows),) + a.shape), dx0)


def rotation_deg(quat):
    """Rotation angle (deg) of unit quaternions ``(*, 4)``, w first."""
    return np.degrees(2 * np.arccos(np.clip(np.abs(quat[..., 0]), 0, 1)))


def rollout_fn(opt: SimOptions, k: int):
    """Compiled ``(models, data, ctrl (B,k), load (B,6)) -> per-row traces``, vmapped over B.

    One compiled function per timing (the force scale does not enter it), shared by calls.
    """
    from dataclasses import replace

    return _rollout_fn(replace(opt, force_scale=1.0), k)


@functools.lru_cache(maxsize=8)
def _rollout_fn(opt: SimOptions, k: int):
    from mujoco import mjx

    steps = opt.steps
    n_settle = int(round(opt.settle_s / opt.timestep))
    n_ramp = max(1, int(round(opt.ramp_s / opt.timestep)))

    def one(mx, dx, ctrl, load):
        dx = dx.replace(ctrl=ctrl)

        def step(dx, i):
            s = jnp.clip((i - n_settle) / n_ramp, 0.0, 1.0)
            xfrc = dx.xfrc_applied.at[1].set(s * load)
            dx = mjx.step(mx, dx.replace(xfrc_applied=xfrc))
            normal = -dx.qfrc_constraint[6:6 + k]  # slide dofs follow the fruit's 6
            return dx, (dx.qpos[:7], normal)

        dx, (qpos, normal) = jax.lax.scan(step, dx, jnp.arange(steps))
        return qpos, normal

    return jax.jit(jax.vmap(one))


def validate_rows(rows, opt: SimOptions = SimOptions(), batch: int = 256, log=None):
    """Simulate each row: dicts with radius, mass, friction, normals (k, 3), fz (k,), wrench (6,).

    Returns one dict per row: held, slip_mm, rotation_deg, sim_fz (k,), fz_error (k,), peak_fz.
    """

    out = []
    if not rows:
        return out
    k = len(rows[0]["fz"])
    fn = rollout_fn(opt, k)
    for b0 in range(0, len(rows), batch):
        part = rows[b0:b0 + batch]
        pad = part + [part[-1]] * (batch - len(part)) if len(rows) > batch else part
        mx, dx = batch_models(pad, opt)
        # Normal forces below 1 mN are simulated as a resting finger (0): vmapped MJX steps
        # produced NaN for such controls (seen with 1e-6 N and with 4.1e-4 N, a zero-wrench
        # stage's plan; 0 and 1e-3 N were fine). One NaN row also keeps the whole batch's
        # constraint solver at its iteration limit: the 1,008-row validation took 417 s, not 158 s.
        fz = np.asarray([np.asarray(r["fz"], float) * opt.force_scale for r in pad])
        ctrl = jnp.asarray(np.where(fz < MIN_CONTROL_N, 0.0, fz), jnp.float32)
        load = -jnp.asarray([np.asarray(r["wrench"], float) for r in pad], jnp.float32)
        qpos, normal = jax.block_until_ready(fn(mx, dx, ctrl, load))
        qpos, normal = np.asarray(qpos), np.asarray(normal)
        for j, r in enumerate(part):
            out.append(row_outcome(qpos[j], normal[j], np.asarray(r["fz"]) * opt.force_scale, opt))
        if log:
            log(f"  validated {min(b0 + batch, len(rows))}/{len(rows)} rows")
    return out


def row_outcome(qpos, normal, planned, opt: SimOptions) -> dict:
    """One row's result from its traces: fruit ``qpos (T, 7)``, per-finger ``normal (T, k)``.

    ``held``: finite, moved less than ``slip_tol_mm`` and turned less than ``rot_tol_deg``; the
    simulated normal force is the mean over the last fifth of the rollout.
    """
    p = qpos[:, :3]
    slip = float(np.max(np.linalg.norm(p - p[0], axis=1))) * 1e3
    rot = float(rotation_deg(qpos[:, 3:7]).max())
    sim = normal[-max(1, len(normal) // 5):].mean(axis=0)
    held = bool(np.all(np.isfinite(p)) and slip < opt.slip_tol_mm and rot < opt.rot_tol_deg)
    peak = float(np.nanmax(normal)) if np.isfinite(normal).any() else math.nan
    return dict(held=held, slip_mm=slip, rotation_deg=rot, sim_fz=sim, fz_error=sim - planned, planned_fz=planned,
                peak_fz=peak)


def rows_from_table(table, k):
    """Validation inputs from ``forces.csv`` rows (dicts of strings or numbers)."""
    from .contact import contact_normal

    rows = []
    for r in table:
        lat = np.radians([float(r[f"lat_deg_{i}"]) for i in range(1, k + 1)])
        lon = np.radians([float(r[f"lon_deg_{i}"]) for i in range(1, k + 1)])
        F = np.array([[float(r[f"F{c}_{i}"]) for c in "xyz"] for i in range(1, k + 1)])
        rows.append(dict(radius=float(r["radius"]), mass=float(r["mass"]), friction=float(r["friction"]), lat=lat, lon=lon, F=F,
                         normals=np.asarray(contact_normal(jnp.asarray(lat), jnp.asarray(lon))),
                         fz=np.maximum([float(r[f"fz_{i}"]) for i in range(1, k + 1)], 0.0),
                         # the wrench the planned forces exert: the stage wrench, to the equilibrium residual
                         wrench=np.concatenate([F.sum(0), np.cross(float(r["radius"]) * np.asarray(
                             contact_normal(jnp.asarray(lat), jnp.asarray(lon))), F).sum(0)])))
    return rows


def run_validate(run_dir, *, force_scale: float = 1.0, batch: int = 256, opt: SimOptions | None = None,
                 fingertips: bool = False, log=print) -> dict:
    """``jaxgrasp validate DIR``: simulate every feasible row of ``DIR/forces.csv``.

    When the run's ``config.json`` has a ``[hand]`` the hand itself is simulated, posed by IK
    and driven by the planned actuator efforts (:mod:`jaxgrasp.validate_hand`); otherwise, or
    with ``fingertips``, free fingertips press along the normals (this module's scene).

    Writes ``DIR/validation.csv`` (one row per row of forces.csv, same identifying
    columns; rows that are not feasible are not simulated and have ``held`` empty),
    ``DIR/validation.md`` and ``DIR/validation.png``.
    """
    import csv
    import json
    import time
    from pathlib import Path

    from .config import ConfigError
    from .solve import _atomic_write, write_csv

    run = Path(run_dir)
    path = run / "forces.csv"
    if not path.is_file():
        raise ConfigError(f"validate: {str(path)!r} not found; run `jaxgrasp solve` or `jaxgrasp sweep` first")
    if not (math.isfinite(force_scale) and force_scale > 0):
        raise ConfigError(f"validate: --force-scale {force_scale}: must be > 0")
    with open(path, newline="") as fh:
        table = list(csv.DictReader(fh))
    if not table:
        raise ConfigError(f"validate: {str(path)!r} has no rows")
    k = sum(1 for c in table[0] if c.startswith("fz_"))
    need = ["scenario", "stage", "radius", "mass", "friction", "status"] + [
        f"{c}_{i}" for i in range(1, k + 1) for c in ("lat_deg", "lon_deg", "fz", "Fx", "Fy", "Fz")]
    missing = [c for c in need if c not in table[0]]
    if k < 2 or missing:
        raise ConfigError(f"validate: {str(path)!r} lacks columns {missing or ['fz_1', 'fz_2']}: not a forces.csv")
    opt = opt or SimOptions(force_scale=force_scale)
    setup = None
    cfg_path = run / "config.json"
    if not fingertips and cfg_path.is_file():
        source = json.loads(cfg_path.read_text())
        if "hand" in source:
            from .validate_hand import HandSetup

            setup = HandSetup(source)
    errors = {i: row_error(r, k, opt) for i, r in enumerate(table)}
    feas = [i for i, r in enumerate(table) if r["status"] == "feasible" and not errors[i]]
    mode = f"the {setup.hand.name} hand ({', '.join(setup.fingers)})" if setup else "fingertips"
    log(f"jaxgrasp validate: {len(feas)} feasible rows of {len(table)}, {k} fingers, {mode}, {opt.steps} steps of "
        f"{opt.timestep * 1e3:g} ms, normals × {opt.force_scale:g}")
    t0 = time.perf_counter()
    rows = rows_from_table([table[i] for i in feas], k)
    if setup is None:
        sims = validate_rows(rows, opt, batch=batch, log=log)
    else:
        from . import validate_hand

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
        row["slip_mm"] = math.nan if s is None else s["slip_mm"]
        row["rotation_deg"] = math.nan if s is None else s["rotation_deg"]
        row["peak_normal_force"] = math.nan if s is None else s["peak_fz"]
        for j in range(k):
            # the normal force commanded: fz × scale, or with the hand its squeeze margin (validate_hand)
            row[f"planned_fz_{j + 1}"] = (float(s["planned_fz"][j]) if s is not None and "planned_fz" in s
                                          else float(r[f"fz_{j + 1}"]) * opt.force_scale)
            row[f"sim_fz_{j + 1}"] = math.nan if s is None else float(s["sim_fz"][j])
            row[f"fz_error_{j + 1}"] = math.nan if s is None else float(s["fz_error"][j])
        out.append(row)
    write_csv(run / "validation.csv", out)
    held = [row for row in out if row["held"] is True]
    # Planned vs simulated normal force over the rows that held (a dropped fruit has no contact force).
    err = np.array([[row[f"fz_error_{j + 1}"] for j in range(k)] for row in held])
    summary = {"rows": len(table), "simulated": len(sims), "held": len(held),
               "mean_abs_fz_error_N": float(np.mean(np.abs(err))) if err.size else math.nan,
               "seconds": seconds, "steps": opt.steps, "force_scale": opt.force_scale,
               "scene": setup.hand.name if setup else "fingertips",
               "env_steps_per_second": len(sims) * opt.steps / seconds if sims else math.nan}
    lines = [f"# Validation of {run}", "",
             f"MuJoCo MJX, {mode}, {opt.steps} steps of {opt.timestep * 1e3:g} ms ({opt.settle_s:g} s settle, {opt.ramp_s:g} s "
             f"load ramp, {opt.hold_s:g} s hold), elliptic cones, impratio {opt.impratio:g}, planned normals × "
             f"{opt.force_scale:g}.", "",
             f"- held: {len(held)} of {len(sims)} simulated rows (slip < {opt.slip_tol_mm} mm, rotation < "
             f"{opt.rot_tol_deg}°)",
             f"- mean |simulated − planned| normal force over the rows held: {summary['mean_abs_fz_error_N']:.3g} N "
             f"(seed 1 measured 0.39 N between plan and its fingertip sensors)",
             f"- {summary['env_steps_per_second']:.3g} environment steps per second on "
             f"{jax.devices()[0].platform} ({seconds:.1f} s including compilation)", ""]
    _atomic_write(run / "validation.md", lambda tmp: tmp.write_text("\n".join(lines)))
    _atomic_write(run / "validation.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=1)))
    _plot(run / "validation.png", out, k)
    log("\n".join(lines[3:6]))
    return summary


def row_error(r, k, opt: SimOptions) -> str:
    """Why a forces.csv row cannot be simulated ("" when it can)."""
    try:
        vals = {c: float(r[c]) for c in ("radius", "mass", "friction")}
        for i in range(1, k + 1):
            for c in ("lat_deg", "lon_deg", "fz", "Fx", "Fy", "Fz"):
                vals[f"{c}_{i}"] = float(r[f"{c}_{i}"])
    except (TypeError, ValueError) as e:
        return f"not a number: {e}"
    bad = [c for c, v in vals.items() if not math.isfinite(v)]
    if bad:
        return f"non-finite {', '.join(bad)}"
    if vals["radius"] <= 0 or vals["mass"] <= 0 or vals["friction"] <= 0:
        return "radius, mass and friction must be > 0"
    lat = np.radians([vals[f"lat_deg_{i}"] for i in range(1, k + 1)])
    lon = np.radians([vals[f"lon_deg_{i}"] for i in range(1, k + 1)])
    n = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], 1)
    tips = (vals["radius"] + opt.pad_radius) * n
    for i in range(k):
        for j in range(i):
            if np.linalg.norm(tips[i] - tips[j]) < 2 * opt.pad_radius:
                return f"fingertips {j + 1} and {i + 1} overlap (pad radius {opt.pad_radius} m)"
    return ""


def _plot(path, out, k):
    from matplotlib.figure import Figure  # no pyplot: leaves the caller's backend alone (notebooks)

    sim = [r for r in out if r["held"] != ""]
    fig = Figure(figsize=(9, 3.8))
    axes = fig.subplots(1, 2)
    P = np.array([[r[f"planned_fz_{j + 1}"] for j in range(k)] for r in sim]).ravel()
    S = np.array([[r[f"sim_fz_{j + 1}"] for j in range(k)] for r in sim]).ravel()
    if len(P):
        axes[0].plot(P, S, ".", ms=4)
        lim = max(P.max(), S.max()) * 1.05
        axes[0].plot([0, lim], [0, lim], "k--", lw=0.8)
    axes[0].set_xlabel("planned normal force [N]")
    axes[0].set_ylabel("simulated normal force [N]")
    slips = [r["slip_mm"] for r in sim]
    colors = ["tab:green" if r["held"] else "tab:red" for r in sim]
    axes[1].scatter([float(r["radius"]) for r in sim], slips, c=colors, s=10)
    axes[1].set_yscale("symlog", linthresh=0.1)
    axes[1].set_xlabel("radius [m]")
    axes[1].set_ylabel("fruit displacement [mm] (green: held)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
