"""``jaxgrasp trial CONFIG --out DIR``: seed 1's field trials (its Table 3), simulated in MJX with a hand
that closes.

Each trial is one peach picked through every stage of the config, in one continuous rollout, by a
hand that closes as :mod:`jaxgrasp_hand.closing` models the RH56 (the model the driver's gate and
emulator use): FORCE_SET is a threshold, the fingers close at the closing speed and stop on their
drifting force reading at the threshold's overshoot, and then hold their position, so a stage's
load can still raise a finger's force. The fruit's compliance sits between each finger and its pad
(``stiffness_n_per_mm``). The grasp modes act on the same fruit:

* ``robust`` (when the config has ``[robust]``): each stage's robust plan
  (:mod:`jaxgrasp.solvers.robust`) for the fruit as the robot believes it (radius and mass
  true, friction the nominal ``[fruit] friction``), made for the config's ``[robust]``
  uncertainty and closing speed, as thresholds; refused where the driver's gate refuses it;
* ``optimised``: the min-Ψ plan for the same fruit, times ``margin``, as thresholds;
* ``constant``: ``constant_force`` newtons on every finger in every stage (seed 1: 6 N), as thresholds;
* ``position``: position control, each finger ``indentation_mm`` (1 mm) past the contact its reading
  detects.

The world is not the plan:

* the peach's true friction is the nominal one times ``1 ± friction_rel_error`` (uniform);
* the fruit's centre is off the point the fingers aim at by a Gaussian error of
  ``placement_error_mm`` per axis, so each finger lands off its planned point;
* radii are uniform in ``radius`` (seed 1's "2.6–8 cm" read as diameters, see
  ``experiments/peach_trial.md``), the mass follows at ``density``, the stiffness is uniform in
  ``stiffness_n_per_mm``, each stage's sensor drift uniform in ±30 units.

Per trial and mode, the outputs are:

* ``refused``: the plan has a stage that is not feasible or a threshold above ``grasp_limit`` (or,
  robust, the driver refuses its closing speed or its gate refuses it);
* ``success``: not refused and held through every stage, with slip and rotation under the validation
  tolerances, measured from the grasp as it stands once the hand has first closed;
* ``non_destructive``: true peak normal force below ``grasp_limit`` and peak tangential force
  below ``manipulation_limit``, on every finger over the whole pick (rates over the picks run);
* ``peak_sensor_N``: the peak grasp force as seed 1's fingertip sensors (FSR402) read it, the
  figure its Table 3 reports; ``peak_normal_N``, the true one.

The report puts the rates beside seed 1's Table 3 where the fruit is seed 1's peach (:func:`seed1_peach`); ``experiments/seed1_orchard.py`` fits the
closing speed and the stiffness to it.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxgrasp_hand import closing
from jaxgrasp_hand.safety import Calibration, SafetyError, gate

from ..numerics import bucket
from ..pipeline import outputs
from ..pipeline.config import Config, ConfigError, number
from ..programs import Program
from . import import_mjx
from .scene import SimOptions, batch_models, rotation_deg

MODES = ("robust", "optimised", "constant", "position")
# Seed 1, Table 3 (50 optimised, 30 constant and 30 position-control trials in a peach orchard).
PAPER = {"robust": dict(trials=50, peak_N=6.10, time_s=10.3, non_destructive=97.8, success=92.0),
         "optimised": dict(trials=50, peak_N=6.10, time_s=10.3, non_destructive=97.8, success=92.0),
         "constant": dict(trials=30, peak_N=7.72, time_s=9.8, non_destructive=70.4, success=90.0),
         "position": dict(trials=30, peak_N=6.37, time_s=10.7, non_destructive=96.0, success=83.3)}


# The simulated hand's force calibration, every finger: the public index fit (SPEC §9), N = a · units + b.
SIM_CALIBRATION = (0.00748, -0.41)
_SIM_CAL = Calibration.from_dict({"channels": {"index": {"newton_per_unit": SIM_CALIBRATION[0],
                                                         "offset_N": SIM_CALIBRATION[1]}}})
# Position control takes a finger's reading this many units above its zero-force reading (twice the
# sensor's drift) as contact.
CONTACT_UNITS = 60.0
# Seed 1's fingertip sensors (FSR402) read the peak forces it reports; their part-to-part force
# repeatability is ±6 % (Interlink Electronics' FSR 400 series data sheet).
FSR_REPEATABILITY = 0.06
# The branch holding the fruit while the hand closes: a critically damped spring of this natural frequency.
STEM_RATE_RAD_S = 200.0


@dataclass(frozen=True)
class TrialOptions:
    trials: int = 200
    radius: tuple = (0.013, 0.04)
    density: float = 900.0
    friction_rel_error: float = 0.15
    placement_error_mm: float = 1.5
    constant_force: float = 6.0
    indentation_mm: float = 1.0
    stiffness_n_per_mm: tuple = (4.5, 5.5)
    closing_speed: int = 55
    approach_mm: float = 1.0
    margin: float = 1.25
    first_close_s: float = 0.3
    close_s: float = 0.15
    stage_s: float = 0.15
    ramp_s: float = 0.05
    seed: int = 0
    batch: int | None = None  # picks a vmapped rollout: default_batch() where unset
    modes: tuple = MODES
    lat_offsets_deg: tuple = (0.0,)


def trial_options(cfg: Config) -> TrialOptions:
    t = cfg.source.get("trial", {})
    if not isinstance(t, dict):
        raise ConfigError("[trial]: must be a table")
    allowed = set(TrialOptions.__dataclass_fields__)
    for k in t:
        if k not in allowed:
            raise ConfigError(f"[trial] {k}: unknown key; allowed: {', '.join(sorted(allowed))}")
    o = TrialOptions()
    kw = {}

    def rng(key, lo, hi):
        v = t.get(key, getattr(o, key))
        if not (isinstance(v, (list, tuple)) and len(v) == 2):
            raise ConfigError(f"[trial] {key} = {v!r}: must be [low, high]")
        a, b = (number("trial", f"{key}[{i}]", x, lo=lo, hi=hi, lo_open=True) for i, x in enumerate(v))
        if a > b:
            raise ConfigError(f"[trial] {key}: low = {a} must be <= high = {b}")
        return (a, b)

    kw["trials"] = number("trial", "trials", t.get("trials", o.trials), lo=1, hi=10**6, integer=True)
    kw["radius"] = rng("radius", 0, 1.0)
    kw["stiffness_n_per_mm"] = rng("stiffness_n_per_mm", 0, 1e4)
    for key, lo, hi, lo_open in (("density", 0, None, True), ("friction_rel_error", 0, 0.9, False),
                                 ("placement_error_mm", 0, 50, False), ("constant_force", 0, None, False),
                                 ("indentation_mm", 0, 50, False), ("margin", 0, 10, True),
                                 ("approach_mm", 0, 50, False), ("close_s", 0, 10, True),
                                 ("first_close_s", 0, 10, True),
                                 ("stage_s", 0, 10, True), ("ramp_s", 0, 10, True)):
        kw[key] = number("trial", key, t.get(key, getattr(o, key)), lo=lo, hi=hi, lo_open=lo_open)
    kw["closing_speed"] = number("trial", "closing_speed", t.get("closing_speed", closing_speed(cfg)), lo=1, hi=1000,
                                 integer=True)
    kw["seed"] = number("trial", "seed", t.get("seed", cfg.solver.seed), lo=0, integer=True)
    if "batch" in t:
        kw["batch"] = number("trial", "batch", t["batch"], lo=1, hi=10**6, integer=True)
    modes = t.get("modes", [m for m in MODES if m != "robust" or cfg.robust is not None])
    if isinstance(modes, list) and "robust" in modes and cfg.robust is None:
        raise ConfigError("[trial] modes: 'robust' needs a [robust] section (docs/config.md)")
    if not (isinstance(modes, list) and modes and all(m in MODES for m in modes) and len(set(modes)) == len(modes)):
        raise ConfigError(f"[trial] modes = {modes!r}: a non-empty list of distinct modes from {list(MODES)}")
    kw["modes"] = tuple(m for m in MODES if m in modes)
    offs = t.get("lat_offsets_deg", list(o.lat_offsets_deg))
    if not (isinstance(offs, list) and offs and len(offs) <= 16):
        raise ConfigError(f"[trial] lat_offsets_deg = {offs!r}: a list of 1 to 16 latitude offsets (degrees)")
    kw["lat_offsets_deg"] = tuple(number("trial", f"lat_offsets_deg[{i}]", v, lo=-80, hi=80) for i, v in enumerate(offs))
    if cfg.contacts.search:
        raise ConfigError("[contacts] search = true: a trial needs a fixed layout (the fingers cannot move "
                          "between stages); set lat_deg/lon_deg")
    return replace(o, **kw)


def default_batch() -> int:
    """Picks simulated in one vmapped rollout where ``[trial] batch`` is unset: 256 on a CPU, where a
    rollout's time grows with its batch; 4,096 on an accelerator, where a step takes about as long at
    any batch up to thousands (an H100's validation rollouts: 3.1 ms a step at 4,096, 3.6 ms at 16,384,
    docs/performance.md), so that a trial's picks run in few rollouts."""
    return 256 if jax.default_backend() == "cpu" else 4096


def closing_speed(cfg: Config) -> int:
    """The closing speed a trial runs at: ``[trial] closing_speed``, else the speed ``[robust]`` plans for."""
    t = cfg.source.get("trial", {})
    if isinstance(t, dict) and "closing_speed" in t:
        return t["closing_speed"]
    return cfg.robust.closing_speed if cfg.robust is not None else TrialOptions.closing_speed


def draw(cfg: Config, to: TrialOptions):
    """The trials' true fruits and hands: radius, mass, true friction, centre offset (m), the fruit's
    stiffness (N/m), each stage's sensor drift per finger (units) and each fingertip sensor's gain."""
    rng = np.random.default_rng(to.seed)
    n, k, S = to.trials, cfg.contacts.count, len(cfg.stages)
    r = rng.uniform(*to.radius, n)
    return dict(radius=r, mass=to.density * 4 / 3 * math.pi * r**3,
                friction=cfg.fruit.friction * (1 + rng.uniform(-to.friction_rel_error, to.friction_rel_error, n)),
                centre=rng.normal(0.0, to.placement_error_mm * 1e-3, (n, 3)),
                stiffness=rng.uniform(*to.stiffness_n_per_mm, n) * 1e3,
                drift=closing.draw_drift(rng, (n, S, k)),
                fsr_gain=1 + rng.uniform(-FSR_REPEATABILITY, FSR_REPEATABILITY, (n, k)))


def plan(cfg: Config, fruits, log=print, to: TrialOptions | None = None):
    """jaxgrasp's plans for every trial × stage (radius and mass known, friction nominal).

    With several candidate layouts (``[trial] lat_offsets_deg``: the config's layout shifted in
    latitude), each trial gets the first candidate, in the order given, whose plan (the robust
    one with ``[robust]``, else the min-Ψ one) is feasible in every stage; every mode of that
    trial grasps at it. A trial with no such candidate keeps the first, and its plans are refused.

    Returns ``{"optimised": (fz, status), "robust": (fz, status)}`` (the robust entry with a
    ``[robust]`` section), each ``fz (T, S, k)`` and ``status (T, S)``, the stage wrenches
    ``(T, S, 6)``, the layout of every trial ``lat, lon (T, k)`` and its candidate index ``(T,)``.
    """
    offsets = (0.0,) if to is None else to.lat_offsets_deg
    cands = []
    for off in offsets:
        c = cfg if off == 0 else replace(cfg, contacts=replace(cfg.contacts, lat_deg=tuple(
            float(v) + off for v in cfg.contacts.lat_deg)))
        if len(offsets) > 1:
            log(f"  layout: latitudes {', '.join(f'{v:g}' for v in c.contacts.lat_deg)}°")
        cands.append(_plan_layout(c, fruits, log))
    key = "robust" if cfg.robust is not None else "optimised"
    ok = np.stack([np.all(p[key][1] == "feasible", axis=1) for p, *_ in cands])  # (C, T)
    choice = np.where(ok.any(0), np.argmax(ok, 0), 0)
    T = len(choice)
    plans = {m: (np.stack([cands[c][0][m][0][t] for t, c in enumerate(choice)]),
                 np.stack([cands[c][0][m][1][t] for t, c in enumerate(choice)])) for m in cands[0][0]}
    wrench = cands[0][1]
    lat = np.stack([cands[c][2] for c in choice]) if T else np.zeros((0, cfg.contacts.count))
    lon = np.stack([cands[c][3] for c in choice]) if T else np.zeros((0, cfg.contacts.count))
    return plans, wrench, lat, lon, choice


def _plan_layout(cfg: Config, fruits, log):
    from ..pipeline.solve import (
        Settings,
        batch_solver,
        certificate_ahead,
        certificate_mode,
        classify,
        robust_ahead,
        robust_plans,
        rows_that_fit,
        scenario_keys,
    )
    from ..pipeline.sweep import build_rows

    combos = [dict(radius=float(r), mass=float(m)) for r, m in zip(fruits["radius"], fruits["mass"])]
    scen, spec = build_rows(cfg, combos)
    spec = replace(spec, robust=None)  # the optimised mode is the min-Ψ plan; the robust one is solved exactly below
    st = Settings.from_config(cfg)
    fn = batch_solver(spec, st)
    S = len(cfg.stages)
    n = len(combos) * S
    # every stage of every trial in one call where the device holds them (rows padded to a multiple of 64, so
    # that runs of nearby sizes share the compiled program)
    chunk = min(-(-n // 64) * 64, rows_that_fit(st, spec, n))
    kinds = ("optimised",) + (("robust",) if cfg.robust is not None else ())
    fz = {m: np.zeros((n, spec.num_contacts)) for m in kinds}
    status = {m: [] for m in kinds}
    # the certificate's program compiles beside the solver's, and on an accelerator the robust plans' (their rows
    # padded to the call's size, whatever count the solve leaves to plan); the first call waits for them
    first = min(chunk, n)
    ahead = certificate_ahead(certificate_mode(cfg.solver.certificate), first, np.asarray(scen.effort_limit)[:first])
    plan_batch = bucket(first) if jax.default_backend() != "cpu" else None
    ahead_robust = None if plan_batch is None else robust_ahead(
        cfg.solver.certificate, jax.tree.map(lambda a: np.asarray(a)[:first], scen), spec, cfg.robust,
        batch=plan_batch)
    for lo in range(0, n, chunk):
        idx = np.minimum(np.arange(lo, lo + chunk), n - 1)
        part = jax.device_put(jax.tree.map(lambda a: np.asarray(a)[idx], scen))
        res = jax.tree.map(np.asarray, fn(scenario_keys(cfg.solver.seed, idx), part))
        m = min(chunk, n - lo)
        res = jax.tree.map(lambda a: a[:m], res)
        part = jax.tree.map(lambda a: np.asarray(a)[lo:lo + m], scen)  # the host's rows, not the device's copy
        for f in (ahead, ahead_robust):
            if f is not None:
                f.result()
        rows = classify(res, part, spec, cfg.solver.certificate)
        fz["optimised"][lo:lo + m] = np.maximum(res.evaluation.force_contact[:, :, 2], 0.0)
        status["optimised"].append(rows.column("status").to_numpy(zero_copy_only=False).astype(str))
        if cfg.robust is not None:
            rres, rrows, _ = robust_plans(res, rows, part, spec, cfg.robust, certificate=cfg.solver.certificate,
                                          batch=plan_batch)
            fz["robust"][lo:lo + m] = np.maximum(rres.evaluation.force_contact[:, :, 2], 0.0)
            status["robust"].append(rrows.column("status").to_numpy(zero_copy_only=False).astype(str))
        log(f"  planned {lo + m}/{n} trial stages")
    T = len(combos)
    plans = {m: (fz[m].reshape(T, S, -1), np.concatenate(status[m]).reshape(T, S)) for m in kinds}
    wrench = np.asarray(scen.wrench, float).reshape(T, S, 6)
    return plans, wrench, np.asarray(scen.lat[0], float), np.asarray(scen.lon[0], float)


def rollout_fn(sim: SimOptions, to: TrialOptions, k: int, S: int):
    """Compiled, vmapped ``(models, data, servo, units (S,k), load (S,6), stiffness, drift (S,k), closing) -> traces``
    (``closing``: the tip's travel a step and the overshoot factor at the closing speed, arguments so that
    one compiled rollout serves every speed and stiffness), its step count and its stage timings.

    The hand closes as :mod:`jaxgrasp_hand.closing` models it. Each finger's pad is joined to the
    finger by the fruit's compliance: it presses with ``stiffness × (finger − pad)`` along its axis,
    the finger's position moving as the hand commands it (its gear train is taken as rigid), the
    pad stopped by the fruit's surface. Each stage's command takes effect after the command
    latency; then a finger closes at the closing speed's tip speed until its force reading (the pad's
    contact force on the fruit through the calibration, plus the stage's sensor drift) reaches its threshold's
    overshoot ``k(speed) · units``, and holds there; a finger already reading its new threshold
    does not move. ``servo`` (position control): the fingers close until their reading passes
    :data:`CONTACT_UNITS`, then go ``indentation_mm`` further and hold. Each stage's load ramps in
    once its closing window (``first_close_s`` for the first stage, whose fingers start
    ``approach_mm`` from the fruit, ``close_s`` for the others) has passed. While the hand first closes the fruit hangs on
    its branch: a stiff, critically damped spring (:data:`STEM_RATE_RAD_S`) holds it where it grew,
    released as the first stage's load ramps in.
    """
    dt = sim.timestep
    closes = np.rint(np.r_[to.first_close_s, np.full(S - 1, to.close_s)] / dt).astype(int)
    ends = np.cumsum(closes + int(round(to.stage_s / dt)))
    closes, ends = tuple(closes.tolist()), tuple(ends.tolist())  # static: the compiled rollout's key
    n_ramp = max(1, int(round(to.ramp_s / dt)))
    fn = _rollout(sim, k, closes, ends, n_ramp, to.approach_mm * 1e-3, to.indentation_mm * 1e-3)
    return fn, ends[-1], closes[0], ends


def closing_args(speed: int, sim: SimOptions):
    """The rollout's ``closing`` argument at ``speed``: the tip's travel a step (m) and k(speed)."""
    return jax.device_put(np.asarray([float(closing.tip_speed(speed)) * sim.timestep, float(closing.overshoot(speed))],
                                     np.float32))


@functools.lru_cache(maxsize=4)
def _rollout(sim, k, closes, ends, n_ramp, gap, indent):
    mjx = import_mjx()

    n_lat = int(round(closing.COMMAND_LATENCY_S / sim.timestep))
    steps = ends[-1]
    starts = jnp.asarray((0,) + ends[:-1])
    n_closes = jnp.asarray(closes)
    a, b = SIM_CALIBRATION

    def one(mx, dx, servo, units, load, stiffness, drift, closing_):
        v, k_over = closing_[0], closing_[1]
        # each scene's own initial pose (the fruit off the aim point), the pads approach_mm back
        dx = dx.replace(qpos=mx.qpos0.at[7:7 + k].set(-gap))
        p0 = dx.qpos[:3]
        m, inertia = mx.body_mass[1], mx.body_inertia[1]
        w = STEM_RATE_RAD_S
        zero = jnp.zeros(k)
        carry0 = (dx, jnp.full(k, -gap), jnp.zeros(k, bool), jnp.zeros(k, bool), zero, zero)

        def step(carry, i):
            dx, g, stopped, detected, gc, pressed = carry
            s = jnp.searchsorted(starts, i, side="right") - 1
            into = i - starts[s]
            n_close = n_closes[s]
            active = into >= n_lat
            reading = (pressed - b) / a + drift[s]
            # FORCE_SET thresholds: a new command first checks what the finger already reads
            stopped = jnp.where(into == n_lat, reading >= units[s], stopped)
            g_thr = g + jnp.where(active & ~stopped, v, 0.0)
            stopped = stopped | (active & (reading >= k_over * units[s]))
            # position control: closing until contact, then indentation_mm further
            newly = ~detected & (reading >= -b / a + CONTACT_UNITS) & (i >= n_lat)
            gc = jnp.where(newly, g, gc)
            detected = detected | newly
            g_pos = jnp.minimum(g + jnp.where(i >= n_lat, v, 0.0), jnp.where(detected, gc + indent, jnp.inf))
            g = jnp.where(servo, g_pos, g_thr)
            q = dx.qpos[7:7 + k]
            f = jnp.clip(stiffness * (g - q), 0.0, 50.0)
            r = jnp.clip((into - n_close) / n_ramp, 0.0, 1.0)
            prev = jnp.where(s > 0, load[jnp.maximum(s - 1, 0)], 0.0)
            f_load = prev + r * (load[s] - prev)
            # the branch: holds the fruit while the hand first closes, let go as the first load ramps in
            hold = jnp.where(s == 0, 1.0 - r, 0.0)
            quat = dx.qpos[3:7]
            rotvec = 2.0 * jnp.sign(quat[0] + 1e-12) * quat[1:]
            stem = jnp.concatenate([-m * (w * w * (dx.qpos[:3] - p0) + 2 * w * dx.qvel[:3]),
                                    -inertia * (w * w * rotvec + 2 * w * dx.qvel[3:6])])
            dx = mjx.step(mx, dx.replace(ctrl=f, xfrc_applied=dx.xfrc_applied.at[1].set(hold * stem - f_load)))
            c = dx._impl.contact
            ef = dx._impl.efc_force
            adr = c.efc_address
            normal = jnp.where(c.dist <= 0, ef[adr], 0.0)
            tang = jnp.where(c.dist <= 0, jnp.hypot(ef[adr + 1], ef[adr + 2]), 0.0)
            return (dx, g, stopped, detected, gc, normal), (dx.qpos[:7], normal, tang)

        _, (qpos, normal, tang) = jax.lax.scan(step, carry0, jnp.arange(steps))
        return qpos, normal, tang

    return Program(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, 0, None)), "trial.rollout",
                   (sim, k, closes, ends, n_ramp, gap, indent))


def _scenes(cfg: Config, fruits, lat, lon, pad_radius):
    """Per trial, what :func:`jaxgrasp.sim.scene.scene_xml` needs beyond size, mass, friction and
    centre: the planned normals (the fingers' axes) and, for a fruit that is not a sphere, its
    shape, the planned points and where each pad, closing along its axis, first touches the
    fruit as it lies off the aim point (:func:`jaxgrasp.model.layout.displaced_layout`)."""
    from ..model.contact import contact_normal
    from ..model.layout import displaced_layout, surface_layout

    fr = cfg.fruit
    if fr.shape == "sphere":
        axes = np.asarray(contact_normal(jnp.asarray(lat), jnp.asarray(lon)), float)
        return [dict(normals=a) for a in axes]
    shape = fr.surface
    scale = np.asarray(fr.axis_scale, float)
    with jax.enable_x64(True):
        f64 = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
        pts, frames = (np.asarray(v) for v in surface_layout(f64(fruits["radius"]), f64(scale), f64(lat), f64(lon), shape))
        tips, ok = (np.asarray(v) for v in jax.vmap(
            lambda r, la, lo, c: displaced_layout(r, f64(scale), la, lo, c[None], shape, pad_radius)[2:])(
            f64(fruits["radius"]), f64(lat), f64(lon), f64(fruits["centre"])))
    bad = np.flatnonzero(~ok.all(axis=(1, 2)))
    if len(bad):
        raise ValueError(f"[trial] placement_error_mm: in trial {bad[0] + 1} a finger's axis misses the fruit "
                         f"(centre off by {np.linalg.norm(fruits['centre'][bad[0]]) * 1e3:.1f} mm)")
    return [dict(normals=-frames[t, :, :, 2], points=pts[t], tips=tips[t, 0],
                 **({"mesh": fr.mesh} if fr.shape == "mesh" else {"semi_axes": fruits["radius"][t] * scale}))
            for t in range(len(pts))]


def _quat_rel(q, q0):
    """Rotation from q0 to q (unit quaternions, w first): q0⁻¹ ⊗ q."""
    w0, v0 = q0[0], -q0[1:]
    w, v = q[..., 0], q[..., 1:]
    rw = w0 * w - v @ v0
    rv = w0 * v + w[..., None] * v0 + np.cross(v0, v)
    return np.concatenate([rw[..., None], rv], axis=-1)


def run_trial(cfg: Config, out_dir, *, trials: int | None = None, log=print, planned=None,
              force: bool = False, models: dict | None = None) -> dict:
    """Run the trials; ``planned``: a previous :func:`plan` result for the same fruits (radius and
    mass), which the trials' true friction and placement do not change (``benchmarks/robust_curves``);
    ``models``: a dict that keeps the MJX models of each batch of trials between runs on the same fruit
    (``experiments/seed1_orchard.py``: only the closing speed and the stiffness change)."""
    to = trial_options(cfg)
    if trials is not None:
        if trials < 1:
            raise ConfigError(f"--trials {trials}: must be >= 1")
        to = replace(to, trials=trials)
    out = outputs.claim_output_dir(Path(out_dir), "trial", cfg.digest(), force=force, log=log)
    sim = SimOptions()
    k, S = cfg.contacts.count, len(cfg.stages)
    t0 = time.perf_counter()
    fruits = draw(cfg, to)
    log(f"jaxgrasp trial: {to.trials} {_fruit_name(cfg)} (r {to.radius[0] * 100:g}–{to.radius[1] * 100:g} cm), {S} stages, "
        f"modes {', '.join(to.modes)}; placement error {to.placement_error_mm:g} mm, friction "
        f"±{to.friction_rel_error * 100:g} %; writing {out}/trials.csv, trials.md, trials.json, trials.png")
    if planned is None:
        planned = plan(cfg, fruits, log=log, to=to)
    plans, wrench, lat, lon, choice = planned
    if lat.shape[0] != to.trials:
        raise ValueError("planned: made for another number of trials")
    t_plan = time.perf_counter() - t0
    scenes = _scenes(cfg, fruits, lat, lon, sim.pad_radius)  # per trial: the fruit and where the fingers touch it
    fn, steps, n_close, ends = rollout_fn(sim, to, k, S)
    fg = cfg.fruit.grasp_limit
    a_cal, b_cal = SIM_CALIBRATION

    def commands(t, mode):
        """The normal forces the hand is commanded for trial t (thresholds through the calibration), or None
        where the pick is refused: a plan with a stage that is not feasible or a threshold above the grasp
        limit, and for robust plans a closing
        speed above the one they were made for or whatever the driver's gate refuses at it (seed 1's modes
        ran without that gate)."""
        if mode == "constant":
            return np.full((S, k), to.constant_force)
        if mode == "position":
            return np.zeros((S, k))
        fz, status = plans[mode]
        f = fz[t] * (to.margin if mode == "optimised" else 1.0)
        if not np.all(status[t] == "feasible") or np.any(f > fg):
            return None  # a stage without a plan, or a threshold above the bruise limit (the driver's first check)
        if mode == "robust" and (to.closing_speed > cfg.robust.closing_speed or not _gate_passes(f, fg, to.closing_speed)):
            return None  # the driver refuses to close faster than the plans were made for
        return f

    cmd = {(t, m): commands(t, m) for t in range(to.trials) for m in to.modes}
    jobs = [(t, m) for (t, m), f in cmd.items() if f is not None]

    def record(t, m, **kw):
        base = dict(trial=t, mode=m, radius=float(fruits["radius"][t]), mass=float(fruits["mass"][t]),
                    true_friction=float(fruits["friction"][t]),
                    centre_error_mm=float(np.linalg.norm(fruits["centre"][t]) * 1e3),
                    stiffness_n_per_mm=float(fruits["stiffness"][t] * 1e-3),
                    lat_offset_deg=to.lat_offsets_deg[choice[t]],
                    plan_status=";".join(plans[m][1][t]) if m in plans else "",
                    max_command_N=float(np.max(cmd[(t, m)])) if cmd[(t, m)] is not None and m != "position" else math.nan)
        return {**base, **kw}

    records = [record(t, m, refused=True, success=False, failed_stage="refused", non_destructive="",
                      peak_normal_N=math.nan, peak_sensor_N=math.nan, peak_tangential_N=math.nan, max_slip_mm=math.nan,
                      max_rotation_deg=math.nan)
               for (t, m), f in cmd.items() if f is None]
    win = max(1, int(round(0.005 / sim.timestep)))
    t1 = time.perf_counter()
    t_models = 0.0
    batch = to.batch or default_batch()
    for b0 in range(0, len(jobs), batch):
        part = jobs[b0:b0 + batch]
        # batches of one size (a power of two up to [trial] batch), so that runs share the compiled rollout
        size = min(batch, 1 << max(0, len(jobs) - 1).bit_length())
        pad = part + [part[-1]] * (size - len(part))
        key = tuple(t for t, _ in pad)
        t2 = time.perf_counter()
        if models is not None and key in models:
            mx, dx = models[key]
        else:
            mx, dx = batch_models([dict(radius=fruits["radius"][t], mass=fruits["mass"][t], friction=fruits["friction"][t],
                                        centre=fruits["centre"][t], **scenes[t]) for t, _ in pad], sim)
            if models is not None:
                models[key] = (mx, dx)
        t_models += time.perf_counter() - t2
        F = np.array([cmd[j] for j in pad])
        units = np.clip(np.rint((F - b_cal) / a_cal), 0, 1000)
        # the batch's inputs sent as they are (device_put: no compiled conversion per input)
        servo, units, load, kp, drift = jax.device_put((
            np.asarray([m == "position" for _, m in pad]), units.astype(np.float32),
            np.asarray(wrench[[t for t, _ in pad]], np.float32),
            np.asarray([fruits["stiffness"][t] for t, _ in pad], np.float32),
            np.asarray(fruits["drift"][[t for t, _ in pad]], np.float32)))
        qpos, normal, tang = jax.block_until_ready(fn(mx, dx, servo, units, load, kp, drift,
                                                      closing_args(to.closing_speed, sim)))
        qpos, normal, tang = np.asarray(qpos), np.asarray(normal), np.asarray(tang)
        for j, (t, m) in enumerate(part):
            # Held: measured from the grasp as it stands once the hand has closed (the end of the first
            # stage's closing window), since closing may first centre an off-aim fruit by a millimetre or two.
            p = qpos[j, :, :3]
            slip = np.linalg.norm(p - p[n_close - 1], axis=1) * 1e3
            rot = rotation_deg(_quat_rel(qpos[j, :, 3:7], qpos[j, n_close - 1, 3:7]))
            slip[:n_close] = np.where(np.isfinite(slip[:n_close]), 0.0, np.nan)
            rot[:n_close] = 0.0
            ok = np.isfinite(slip) & (slip < sim.slip_tol_mm) & (rot < sim.rot_tol_deg)
            held_through = [bool(np.all(ok[:e])) for e in ends]
            # peaks over 5 ms (the sensors' bandwidth, not single-step impulses): the true force decides
            # bruising; the fingertip sensor (its part-to-part error) reads the reported peak
            peak_n, peak_t = (_peak(x[j], win) for x in (normal, tang))
            peak_fsr = _peak(normal[j] * fruits["fsr_gain"][t], win)
            records.append(record(t, m, refused=False, success=held_through[-1],
                                  failed_stage="" if held_through[-1] else cfg.stages[held_through.index(False)].name,
                                  non_destructive=bool(peak_n < fg and peak_t < cfg.fruit.manipulation_limit),
                                  peak_normal_N=peak_n, peak_sensor_N=peak_fsr, peak_tangential_N=peak_t,
                                  max_slip_mm=float(np.nanmax(slip)), max_rotation_deg=float(np.nanmax(rot))))
        log(f"  simulated {min(b0 + batch, len(jobs))}/{len(jobs)} picks")
    records.sort(key=lambda r: (r["trial"], MODES.index(r["mode"])))
    t_sim = time.perf_counter() - t1
    outputs.write_csv(out / "trials.csv", records)
    summary = {"trials": to.trials, "options": {**to.__dict__, "batch": batch},
               "seconds": {"plan": t_plan, "simulate": t_sim, "models": t_models},
               "env_steps_per_second": len(jobs) * steps / max(t_sim, 1e-9), "steps_per_pick": steps, "modes": {}}
    for m in to.modes:
        rs = [r for r in records if r["mode"] == m]
        ran = [r for r in rs if not r["refused"]]
        summary["modes"][m] = dict(
            success=100 * np.mean([r["success"] for r in rs]),
            non_destructive=_rate([r["non_destructive"] for r in ran]),
            refused=100 * np.mean([r["refused"] for r in rs]),
            peak_N=float(np.nanmean([r["peak_sensor_N"] for r in ran])) if ran else math.nan,
            peak_true_N=float(np.nanmean([r["peak_normal_N"] for r in ran])) if ran else math.nan,
            **{f"success_{a:g}_{b:g}cm": _rate([r["success"] for r in rs if a <= r["radius"] * 100 <= b])
               for a, b in _bands(to)})
    summary["plan_feasible_percent"] = {m: 100 * float(np.mean(np.all(st == "feasible", axis=1)))
                                        for m, (_, st) in plans.items()}
    key = "robust" if "robust" in plans else "optimised"
    held = np.all(plans[key][1] == "feasible", axis=1)
    summary["layouts"] = {f"{off:g}": int(np.sum(held & (choice == i))) for i, off in enumerate(to.lat_offsets_deg)}
    summary["no_layout_percent"] = 100 * float(np.mean(~held))
    if "robust" in plans and "optimised" in plans:
        fo, fr = plans["optimised"][0], plans["robust"][0]
        both = np.all(plans["robust"][1] == "feasible", axis=1)
        w = np.asarray(cfg.weights)
        psi = lambda f: np.sum(w * f**2, -1)  # noqa: E731
        summary["robust_psi_ratio_median"] = float(np.median(psi(fr[both]) / np.maximum(psi(fo[both]), 1e-9))) \
            if both.any() else math.nan
    summary["failures"] = [
        {c: r[c] for c in ("mode", "trial", "radius", "true_friction", "centre_error_mm", "failed_stage", "max_slip_mm",
                           "max_rotation_deg", "peak_normal_N", "non_destructive")}
        for r in records if r["mode"] in ("robust", "optimised") and (not r["success"] or r["non_destructive"] is False)]
    outputs.write_json(out / "trials.json", summary)
    md = _report(cfg, to, summary)
    outputs.write_text(out / "trials.md", md)
    _plot(out / "trials.png", records, cfg)
    log(md.split("\n\n", 2)[2] if md.count("\n\n") >= 2 else md)
    return summary


def _gate_passes(forces, limit, speed) -> bool:
    """Whether the driver's gate (:func:`jaxgrasp_hand.safety.gate`) accepts every stage's forces at ``speed``
    on the simulated hand's calibration."""
    try:
        for f in np.asarray(forces, float).ravel():
            gate({"index": float(f)}, _SIM_CAL, limit, speed=int(speed))
    except SafetyError:
        return False
    return True


def _peak(trace, win):
    if not np.isfinite(trace).all():
        return math.nan
    c = np.cumsum(np.vstack([np.zeros((1,) + trace.shape[1:]), trace]), axis=0)
    return float(((c[win:] - c[:-win]) / win).max())


def _bands(to: TrialOptions):
    """Three equal radius bands (cm) over the trial's own radii."""
    e = np.round(np.linspace(to.radius[0], to.radius[1], 4) * 100, 2)
    return tuple((float(a), float(b)) for a, b in zip(e[:-1], e[1:]))


def _tip_speed_mm_s(speed) -> float:
    return float(closing.tip_speed(speed)) * 1e3


def _fruit_name(cfg: Config) -> str:
    fr = cfg.fruit
    if fr.shape == "sphere":
        return "peaches"
    if fr.shape == "ellipsoid":
        return "ellipsoidal fruit (semi-axes ∝ " + " : ".join(f"{a:.3g}" for a in fr.axis_scale) + ")"
    return f"fruit of mesh {Path(fr.mesh.source).name}"


def _rate(xs):
    return 100 * float(np.mean(xs)) if xs else math.nan


def _report(cfg, to, s) -> str:
    rb = cfg.robust
    robust = ("" if rb is None else
              f" Robust plans for μ ≥ {1 - rb.friction_rel_error:g} μ, placement σ {rb.placement_error * 1e3:g} mm "
              f"({rb.samples} samples), wrench margin {list(rb.wrench_margin)}, headroom {rb.force_headroom:.3g} (closing speed "
              f"{rb.closing_speed}).")
    bands = _bands(to)
    peach = seed1_peach(cfg)
    L = [f"# Simulated field trials ({to.trials} {_fruit_name(cfg)}, {len(to.modes)} modes)", "",
         f"MuJoCo MJX, {s['steps_per_pick']} steps of 0.5 ms per pick ({', '.join(st.name for st in cfg.stages)}: per "
         f"stage {to.close_s:g} s, the first {to.first_close_s:g} s, for the hand to close on its thresholds, then "
         f"{to.stage_s:g} s under the stage's load). The hand closes as `jaxgrasp_hand.closing` models it, at speed "
         f"{to.closing_speed}: fingers start {to.approach_mm:g} mm off the fruit, close after 70 ms at "
         f"{_tip_speed_mm_s(to.closing_speed):.0f} mm/s and stop once their reading (drifting ±30 units) reaches the "
         f"threshold's overshoot; the fruit's stiffness is uniform in {to.stiffness_n_per_mm[0]:g}–"
         f"{to.stiffness_n_per_mm[1]:g} N/mm. Radii{'' if cfg.fruit.shape == 'sphere' else ' (of the sphere of equal volume)'}"
         f" uniform in {to.radius[0] * 100:g}–{to.radius[1] * 100:g} cm, density {to.density:g} kg/m³, true friction "
         f"nominal {cfg.fruit.friction:g} × (1 ± {to.friction_rel_error:g}), fruit centre off the aim point by "
         f"N(0, {to.placement_error_mm:g} mm) per axis.{robust} Optimised: the min-Ψ forces × {to.margin:g}; constant "
         f"{to.constant_force:g} N; both as thresholds. Position control: {to.indentation_mm:g} mm past contact. A pick "
         f"whose plan has an infeasible stage or a threshold above {cfg.fruit.grasp_limit:g} N is refused, and so is a "
         f"robust pick the driver refuses: a closing speed above its plans' or a threshold its gate refuses. Peak grasp force: the fingertip sensor's reading (±{FSR_REPEATABILITY * 100:g} %); "
         f"non-destructive (over the picks run): true peak normal < {cfg.fruit.grasp_limit:g} N and peak tangential < "
         f"{cfg.fruit.manipulation_limit:g} N on every finger.",
         "",
         "| mode | trials | refused (%) | peak grasp force (N) | non-destructive (%) | success (%) | success by radius "
         + " / ".join(f"{a:g}–{b:g}" for a, b in bands) + " cm (%) |"
         + (" seed 1: trials | peak (N) | non-destructive (%) | success (%) |" if peach else ""),
         "|---|---|---|---|---|---|---|" + ("---|---|---|---|" if peach else "")]
    for m in to.modes:
        r, p = s["modes"][m], PAPER[m]
        paper = (f"{p['trials']} | {p['peak_N']:.2f} | {p['non_destructive']:.1f} | {p['success']:.1f}"
                 if m != "robust" else "– | – | – | –")
        L.append(f"| {m} | {to.trials} | {r['refused']:.1f} | {r['peak_N']:.2f} | {r['non_destructive']:.1f} | "
                 f"{r['success']:.1f} | " + " / ".join(f"{r[f'success_{a:g}_{b:g}cm']:.0f}" for a, b in bands)
                 + (f" | {paper} |" if peach else " |"))
    feas = ", ".join(f"{m} {v:.1f} %" for m, v in s["plan_feasible_percent"].items())
    ratio = (f" The robust plans' Ψ is {s['robust_psi_ratio_median']:.2f} × the min-Ψ plans' (median over the "
             f"stages of trials with a robust plan)." if "robust_psi_ratio_median" in s else "")
    lay = ""
    if len(to.lat_offsets_deg) > 1:
        lay = (" Candidate layouts, the config's shifted in latitude by " + ", ".join(
            f"{k}° ({v} trials)" for k, v in s["layouts"].items()) + f"; no candidate holds {s['no_layout_percent']:.1f} % "
               "of the fruit (their picks are refused).")
    L += ["", f"Plans feasible in every stage: {feas} of the trials.{ratio}{lay} "
          f"Simulation: {s['env_steps_per_second']:.3g} environment steps/s on {jax.devices()[0].platform} "
          f"({s['seconds']['simulate']:.0f} s; planning {s['seconds']['plan']:.0f} s).", "",
          "Picking time is not simulated: the paper's times (9.8–10.7 s) are dominated by the arm and vision."]
    fails = s.get("failures", [])
    if fails:
        L += ["", f"Planned picks that failed or bruised ({len(fails)}; the first 20):", "",
              "| mode | trial | radius (cm) | true μ | centre off by (mm) | lost in | max slip (mm) | max rotation (°) | "
              "peak normal (N) | bruised |", "|---|---|---|---|---|---|---|---|---|---|"]
        for f in fails[:20]:
            L.append(f"| {f['mode']} | {f['trial']} | {f['radius'] * 100:.2f} | {f['true_friction']:.3f} | "
                     f"{f['centre_error_mm']:.2f} | {f['failed_stage'] or '–'} | {f['max_slip_mm']:.2f} | "
                     f"{f['max_rotation_deg']:.1f} | {f['peak_normal_N']:.2f} | "
                     f"{'yes' if f['non_destructive'] is False else 'no'} |")
    return "\n".join(L) + "\n"


def _plot(path, records, cfg):
    outputs.save_figure(path, trial_figure(records, cfg), dpi=100)


def trial_figure(records, cfg):
    """``trials.png``: each pick's true peak normal force against radius (f_g dashed), and each mode's success
    rate in six radius bins of the trial's own radii; a marker and line style per mode, both panels with legends."""
    from ..plots import Figure

    fig = Figure(figsize=(10, 3.8))

    axes = fig.subplots(1, 2)
    colors = dict(robust="tab:purple", optimised="tab:blue", constant="tab:orange", position="tab:green")
    styles = dict(robust="s-", optimised="o--", constant="^-.", position="v:")  # lines that coincide stay apart
    for m in dict.fromkeys(x["mode"] for x in records):
        rs = [r for r in records if r["mode"] == m]
        r = np.array([x["radius"] * 100 for x in rs])
        axes[0].scatter(r, [x["peak_normal_N"] for x in rs], s=8, c=colors[m], label=m, alpha=0.7)
        bins = np.linspace(r.min(), r.max() + 1e-9, 7) if len(r) else np.array([0, 1])
        mids, rates = [], []
        for a, b in zip(bins[:-1], bins[1:]):
            sel = [x["success"] for x, rr in zip(rs, r) if a <= rr < b]
            if sel:
                mids.append((a + b) / 2)
                rates.append(100 * np.mean(sel))
        axes[1].plot(mids, rates, styles[m], c=colors[m], label=m, alpha=0.85)
    axes[0].axhline(cfg.fruit.grasp_limit, color="k", ls="--", lw=0.8, label=f"f_g = {cfg.fruit.grasp_limit:g} N")
    axes[0].set_xlabel("radius [cm]")
    axes[0].set_ylabel("true peak normal force [N]")
    axes[0].legend(fontsize=8)
    axes[1].set_xlabel("radius [cm]")
    axes[1].set_ylabel("success [%] (refused picks count as failures)")
    axes[1].set_ylim(-5, 105)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    return fig


def seed1_peach(cfg) -> bool:
    """Whether the trial's fruit is seed 1's peach (a sphere with its bruise limits, 7.5 N and 3.5 N), whose
    Table 3 the report sets beside the rates; for another fruit those columns would compare nothing."""
    fr = cfg.fruit
    return fr.shape == "sphere" and abs(fr.grasp_limit - 7.5) < 1e-9 and abs(fr.manipulation_limit - 3.5) < 1e-9
