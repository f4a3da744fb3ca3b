"""``jaxgrasp verify RUN_DIR``: every certificate of a run checked by code that shares nothing with the solvers.

A solve or sweep writes, beside ``forces.csv``, ``certificates.npz``: for every row, the inputs its
certificate was computed from (float64, as the solver held them) and the certificate, in the
Lagrangian of the fixed-layout program of SPEC §6 (docs/outputs.md gives the layout)

    L(x; y, z) = Σ Q_i f_zi² + yᵀ(G x − w) − Σ_j z_j · s_j(x),

with x the contact forces, G the grasp matrix with its torque rows divided by the radius, and the
constraint slacks s_j(x), each in its cone K_j: ``f_g − f_z``, ``f_z − f_min``, ``e − E f`` and
``e + E f`` (≥ 0), the friction cone ``(μ f_z, f_x, f_y)`` and the cap ``(f_m, f_x, f_y)`` (‖(b, c)‖ ≤ a).

This module rebuilds each row's grasp matrix from its radius (or semi-axes) and contact angles in
float64 NumPy (SPEC §3 and §12: its own frames, not the solvers'), and proves:

* **optimal** rows: for any y and any z in the dual cone, ``min over the box B of L`` is a lower bound on
  Ψ* (B = {|f_x|, |f_y| ≤ f_m, f_min ≤ f_z ≤ f_g} holds every feasible force, and on a feasible force
  L ≤ Ψ). z is projected into the cone here, so the bound holds whatever the solver's accuracy. The
  row's primal point is checked to meet equilibrium and every constraint to :data:`PRIMAL_TOL`; then
  ``bound ≤ Ψ* ≤ Ψ(x)``, and the row's ``psi_star`` must lie in that interval, which is at most
  :data:`GAP_TOL` wide (relative, absolute below 1 N²);
* **infeasible** rows: the ray (y, z), z projected, scaled to unit size, has
  ``min over B of yᵀ(G x − w) − Σ z_j · s_j(x) > MARGIN_TOL``: for a feasible force the bracket is ≤ 0,
  so no force can be feasible;
* **feasible** rows: the written forces meet equilibrium, the friction cones, the caps, the bruise
  limits and the actuator limits to :data:`FORCE_TOL` (forces are written in float32).

An actuator map E (the hand's Jacobians at the layout) and a mesh's contact points and frames are read
from the file, not derived again; everything else is derived here from the row's inputs.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

PRIMAL_TOL = 1e-6  # N: the certificate's primal point meets every constraint to this
GAP_TOL = 1e-6  # Ψ(x) − bound ≤ GAP_TOL · max(1 N², Ψ)
MARGIN_TOL = 1e-9  # N: a unit-size Farkas ray's margin above this proves infeasibility
FORCE_TOL = 1e-5  # N: the written (float32) forces of a feasible row meet every constraint to this
KINDS = ("none", "dual", "farkas")


def _frames(lat, lon, semi_axes=None):
    """Contact points ``(S, k, 3)`` and frames ``R (S, k, 3, 3)`` (columns x, y, z = −n) on the ellipsoid of
    ``semi_axes (S, 3)`` (m), or (None) on the unit sphere."""
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    d = np.stack([cl * co, cl * so, sl], -1)  # the sphere's outward normal
    east = np.stack([-so, co, np.zeros_like(so)], -1)
    if semi_axes is None:
        p, n = d, d
    else:
        ax = semi_axes[:, None, :]
        p = d / np.linalg.norm(d / ax, axis=-1, keepdims=True)
        n = p / ax**2
        n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    x = east - np.sum(east * n, -1, keepdims=True) * n
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    z = -n
    return p, np.stack([x, np.cross(z, x), z], -1)


def grasp_matrices(p, R, radius):
    """``G (S, 6, 3k)`` of contacts at ``p (S, k, 3)`` with frames ``R (S, k, 3, 3)``, the torque rows divided
    by ``radius (S,)``: block i is ``[R_i; (p_i ×) R_i / r]``."""
    S, k = p.shape[:2]
    torque = np.cross(p[..., :, None, :], np.swapaxes(R, -1, -2))  # p × (each column of R): (S, k, 3, 3)
    blocks = np.concatenate([R, np.swapaxes(torque, -1, -2) / radius[:, None, None, None]], -2)  # (S, k, 6, 3)
    return np.swapaxes(blocks, 1, 2).reshape(S, 6, 3 * k)


def _project_soc(z):
    """Each row of ``z (…, 3)`` projected onto the second-order cone {‖(b, c)‖ ≤ a}."""
    t, v = z[..., 0], z[..., 1:]
    nv = np.linalg.norm(v, axis=-1)
    a = (t + nv) / 2.0
    scale = np.where(nv > 0, a / np.where(nv > 0, nv, 1.0), 0.0)
    proj = np.concatenate([a[..., None], v * scale[..., None]], -1)
    inside = (nv <= t)[..., None]
    dead = (nv <= -t)[..., None]
    return np.where(inside, z, np.where(dead, 0.0, proj))


def _box_min(P, g, lo, hi):
    """Σ_j min over lo_j ≤ x_j ≤ hi_j of ½ P_j x_j² + g_j x_j (per row, closed form)."""
    xq = np.clip(-g / np.where(P > 0, P, 1.0), lo, hi)
    xl = np.where(g >= 0, lo, hi)
    x = np.where(P > 0, xq, xl)
    return np.sum(0.5 * P * x**2 + g * x, -1)


class Rows:
    """The rows' inputs from ``certificates.npz`` and the geometry derived from them (float64)."""

    def __init__(self, d: dict):
        self.d = d
        self.S, self.k = d["lat"].shape
        self.radius = d["radius"]
        if "contact_pos" in d:  # a mesh: its contacts as the solver found them on the surface
            p, R = d["contact_pos"], d["contact_frame"]
        else:
            semi = d.get("semi_axes")
            p, R = _frames(d["lat"], d["lon"], None if semi is None else semi)
            if semi is None:
                p = p * self.radius[:, None, None]
        self.G = grasp_matrices(p, R, self.radius)
        self.w = np.array(d["wrench"], float)
        self.w[:, 3:] /= self.radius[:, None]
        self.mu, self.fg, self.fm, self.fmin = (d[c] for c in ("friction", "grasp_limit", "manipulation_limit",
                                                             "min_normal"))
        self.E = d["effort_map"]  # (S, k, a, 3)
        self.e = d["effort_limit"]  # (S, k, a)
        self.Q = d["weights"]  # (S, k)
        k = self.k
        self.P = np.zeros((self.S, 3 * k))
        self.P[:, 2::3] = 2.0 * self.Q
        fm = np.repeat(self.fm[:, None], k, 1)
        self.lo = np.stack([-fm, -fm, np.repeat(self.fmin[:, None], k, 1)], -1).reshape(self.S, 3 * k)
        self.hi = np.stack([fm, fm, np.repeat(self.fg[:, None], k, 1)], -1).reshape(self.S, 3 * k)

    def lagrangian(self, y, z_l, z_q):
        """``(g, const)`` with ``L(x) = ½ xᵀ diag(P) x + gᵀx + const``, z projected into the cone first."""
        S, k = self.S, self.k
        a = self.E.shape[2]
        live = np.isfinite(self.e).reshape(S, k * a)
        z_l = np.maximum(z_l, 0.0)
        z_q = _project_soc(z_q)
        z_g, z_min = z_l[:, :k], z_l[:, k:2 * k]
        g = np.einsum("smn,sm->sn", self.G, y)
        const = -np.sum(y * self.w, -1) - np.sum(z_g, -1) * self.fg + np.sum(z_min, -1) * self.fmin
        g[:, 2::3] += z_g - z_min
        if z_l.shape[1] > 2 * k:  # the actuator rows e − E f ≥ 0, then e + E f ≥ 0; rows of no limit dropped
            zp = np.where(live, z_l[:, 2 * k:2 * k + k * a], 0.0).reshape(S, k, a)
            zm = np.where(live, z_l[:, 2 * k + k * a:], 0.0).reshape(S, k, a)
            g += np.einsum("skaj,ska->skj", self.E, zp - zm).reshape(S, 3 * k)
            e = np.where(np.isfinite(self.e), self.e, 0.0)
            const -= np.sum((zp + zm) * e, (1, 2))
        fr, cap = z_q[:, :k], z_q[:, k:]
        g[:, 2::3] -= self.mu[:, None] * fr[..., 0]
        g[:, 0::3] -= fr[..., 1] + cap[..., 1]
        g[:, 1::3] -= fr[..., 2] + cap[..., 2]
        const -= np.sum(cap[..., 0], -1) * self.fm
        size = np.sum(np.abs(y), -1) + np.sum(z_l, -1) + np.sum(z_q[..., 0], -1)
        return g, const, size

    def standing(self, f, scaled: bool):
        """``(residual, violation)`` of forces ``f (S, 3k)``: ‖G f − w‖∞ (torque rows divided by the radius
        when ``scaled``, else in N·m) and the largest violation of a cone, cap, bound or actuator limit (N)."""
        diff = np.einsum("smn,sn->sm", self.G, f) - self.w
        if not scaled:
            diff[:, 3:] *= self.radius[:, None]
        res = np.max(np.abs(diff), -1)
        F = f.reshape(self.S, self.k, 3)
        ft = np.linalg.norm(F[..., :2], axis=-1)
        viol = [ft - self.mu[:, None] * F[..., 2], ft - self.fm[:, None], F[..., 2] - self.fg[:, None],
                self.fmin[:, None] - F[..., 2]]
        act = np.abs(np.einsum("skaj,skj->ska", self.E, F)) - self.e
        out = np.max(np.stack(viol, -1), (1, 2))
        if act.size:
            out = np.maximum(out, np.max(np.where(np.isfinite(self.e), act, -np.inf), (1, 2)))
        return res, out


def check_certificates(d: dict) -> dict:
    """Every row's certificate checked (NumPy arrays per row): ``kind``, ``ok``, ``bound`` (optimal: the
    proven lower bound on Ψ*), ``psi_x`` (the primal point's Ψ), ``margin`` (infeasible: the unit-size
    ray's margin), ``residual`` and ``violation`` of the primal point, and ``why`` (text, "" when it holds)."""
    rows = Rows(d)
    kind = np.asarray(d["kind"])
    g, const, size = rows.lagrangian(d["y"], d["z_l"], d["z_q"])
    bound = _box_min(rows.P, g, rows.lo, rows.hi) + const
    margin = (_box_min(np.zeros_like(rows.P), g, rows.lo, rows.hi) + const) / np.maximum(size, 1e-300)
    x = d["x"][:, :3 * rows.k]
    psi_x = np.sum(0.5 * rows.P * x * x, -1)
    residual, violation = rows.standing(x, scaled=True)
    psi_star = d["psi_star"]
    width = GAP_TOL * np.maximum(1.0, np.abs(psi_x))
    dual, farkas = kind == KINDS.index("dual"), kind == KINDS.index("farkas")
    tests = [(~(residual <= PRIMAL_TOL), lambda s: f"primal point off equilibrium by {residual[s]:.3g}"),
             (~(violation <= PRIMAL_TOL), lambda s: f"primal point violates a constraint by {violation[s]:.3g} N"),
             (~(psi_x - bound <= width),
              lambda s: f"dual bound {bound[s]:.9g} is {psi_x[s] - bound[s]:.3g} N² below the primal Ψ"),
             (~((bound - width <= psi_star) & (psi_star <= psi_x + width)),
              lambda s: f"psi_star {psi_star[s]:.9g} outside the proven [{bound[s]:.9g}, {psi_x[s]:.9g}]")]
    why = np.full(rows.S, "", dtype=object)
    for s in np.flatnonzero(dual & np.any([bad for bad, _ in tests], axis=0)):  # the failing rows only
        why[s] = "; ".join(say(s) for bad, say in tests if bad[s])
    for s in np.flatnonzero(farkas & ~(margin > MARGIN_TOL)):
        why[s] = f"Farkas margin {margin[s]:.3g} is not above {MARGIN_TOL:g}"
    return {"kind": kind, "ok": why == "", "bound": bound, "psi_x": psi_x, "margin": margin,
            "residual": residual, "violation": violation, "why": why.tolist()}


def load_certificates(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# forces.csv's columns and the certificate file's inputs they must match (float32 as written)
_MATCH = ("radius", "friction", "grasp_limit", "manipulation_limit", "min_normal")


def _csv_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _num(v: str) -> float:
    return float(v) if v not in ("", None) else math.nan


def _same(text, value, rtol: float = 1e-8) -> bool:
    """A forces.csv value (9 significant digits) is the file's float64 ``value``."""
    return bool(np.isclose(_num(text) if isinstance(text, str) else text, value, rtol=rtol, atol=1e-12))


def verify_run(run_dir, log=print) -> dict:
    """Check every certificate of a run (``forces.csv`` + ``certificates.npz``) and every feasible row's
    written forces; returns the report (``ok`` and the counts) and prints what holds."""
    from .pipeline.config import ConfigError

    run = Path(run_dir)
    table, cert_path = run / "forces.csv", run / "certificates.npz"
    if not table.is_file():
        raise ConfigError(f"{run}: no forces.csv (not a solve or sweep output)")
    if not cert_path.is_file():
        raise ConfigError(f"{run}: no certificates.npz (a run with the certificate off, or written before certificates "
                          "were kept: rerun it)")
    csv_rows = _csv_rows(table)
    try:
        d = load_certificates(cert_path)
    except (OSError, ValueError, KeyError) as e:
        raise ConfigError(f"{cert_path}: cannot be read ({e})") from None
    need = ("row", "kind", "x", "y", "z_l", "z_q", "psi_star", "lat", "lon", "radius", "wrench", *_MATCH[1:],
            "weights", "effort_map", "effort_limit")
    missing = [k for k in need if k not in d]
    if missing:
        raise ConfigError(f"{cert_path}: missing {', '.join(missing)}")
    S = len(d["row"])
    failures = []
    if S != len(csv_rows) or not np.array_equal(d["row"], np.arange(S)):
        raise ConfigError(f"{cert_path}: {S} certificates for the {len(csv_rows)} rows of forces.csv")
    # The file describes the rows of forces.csv: the same inputs, layouts, verdicts and Ψ*.
    for s, r in enumerate(csv_rows):
        bad = [c for c in _MATCH if not _same(r[c], d[c][s], 1e-6)]  # inputs: float32, 7 digits
        bad += [f"{c}_deg_{i + 1}" for c in ("lat", "lon") for i in range(d[c].shape[1])
                if not _same(r[f"{c}_deg_{i + 1}"], math.degrees(d[c][s, i]))]
        cols = ("wx", "wy", "wz", "tx", "ty", "tz")
        bad += [c for j, c in enumerate(cols) if not _same(r[c], d["wrench"][s, j], 1e-6)]
        want = {"optimal": "dual", "infeasible": "farkas"}.get(r["certificate"], "none")
        if KINDS[d["kind"][s]] != want:
            bad.append(f"certificate ({r['certificate']} in forces.csv, {KINDS[d['kind'][s]]} in the file)")
        ps = _num(r["psi_star"])
        if want == "dual" and not _same(ps, d["psi_star"][s]):
            bad.append("psi_star")
        if bad:
            failures.append((s, r, f"forces.csv and certificates.npz disagree on {', '.join(bad)}"))
    chk = check_certificates(d)
    for s in np.flatnonzero(~chk["ok"]):
        failures.append((int(s), csv_rows[s], chk["why"][s]))
    # The written forces of every feasible row, against the grasp matrix built here.
    rows = Rows(d)
    k = rows.k
    feas = np.array([r["status"] == "feasible" for r in csv_rows])
    f = np.array([[_num(r[f"{c}_{i}"]) for i in range(1, k + 1) for c in ("fx", "fy", "fz")] for r in csv_rows])
    res_f, viol_f = rows.standing(np.nan_to_num(f), scaled=False)
    for s in np.flatnonzero(feas):
        if not (res_f[s] <= FORCE_TOL and viol_f[s] <= FORCE_TOL):
            failures.append((int(s), csv_rows[s], f"feasible, but its written forces are off equilibrium by "
                                                  f"{res_f[s]:.3g} and violate a constraint by {viol_f[s]:.3g} N"))
    kinds = [KINDS[i] for i in d["kind"]]
    report = {
        "rows": S, "optimal_checked": int(sum((k_ == "dual") & o for k_, o in zip(kinds, chk["ok"]))),
        "infeasible_checked": int(sum((k_ == "farkas") & o for k_, o in zip(kinds, chk["ok"]))),
        "uncertified": int(sum(k_ == "none" for k_ in kinds)), "feasible": int(feas.sum()),
        "max_gap_N2": float(np.max(np.where(d["kind"] == 1, chk["psi_x"] - chk["bound"], 0.0), initial=0.0)),
        "min_farkas_margin": float(np.min(np.where(d["kind"] == 2, chk["margin"], np.inf), initial=np.inf)),
        "max_forces_residual": float(np.max(np.where(feas, res_f, 0.0), initial=0.0)),
        "max_forces_violation_N": float(np.max(np.where(feas, viol_f, -np.inf), initial=-np.inf)),
        "failures": [{"row": s, "scenario": r["scenario"], "stage": r["stage"], "why": why} for s, r, why in failures],
    }
    report["ok"] = not failures
    log(f"jaxgrasp verify {run}: {S} rows; {report['optimal_checked']} optima proven (dual bound within "
        f"{report['max_gap_N2']:.2g} N² of a point feasible to {PRIMAL_TOL:g} N), {report['infeasible_checked']} "
        f"infeasibilities proven" + (f" (Farkas margin ≥ {report['min_farkas_margin']:.3g})"
                                     if report["infeasible_checked"] else "") + f", {report['uncertified']} without "
        f"a certificate; {report['feasible']} feasible rows' forces meet every constraint to "
        f"{max(report['max_forces_residual'], report['max_forces_violation_N'], 0.0):.2g} N")
    for fl in report["failures"][:20]:
        log(f"  FAILS row {fl['row']} (scenario {fl['scenario']}, {fl['stage']}): {fl['why']}")
    if len(failures) > 20:
        log(f"  … and {len(failures) - 20} more")
    log("  every certificate checks" if report["ok"] else f"  {len(failures)} row(s) fail")
    return report
