"""Force tables written by ``jaxgrasp export``: loading, checking and choosing rows.

Format ``jaxgrasp-force-table/2`` (JSON)::

    {"format": "jaxgrasp-force-table/2",
     "sha256": "...",          # SHA-256 of every other field as canonical JSON: checked on load
     "provenance": {"config_sha256": "...", "forces_sha256": "...", "jaxgrasp": "0.1.0", "created": "...", ...},
     "hand": "rh56dfx" | "fingertips", "shape": "sphere" | "ellipsoid" | "mesh",
     "fingers": ["thumb", "index", "middle"],          # one per contact, in contact order
     "channels": ["thumb_bend", "index", "middle"],    # RH56 channel of each finger
     "limits": {"grasp_limit": 7.5, "manipulation_limit": 3.5},   # the strictest of the rows'
     "stages": ["hold", "twist_and_pull", "carry"],   # in the order of a pick
     "keys": ["radius", "friction"],                   # every input that varies across rows
     "allowed": {"unvalidated": false, "non_robust": false},  # what export was told to let through
     "rows": [{"radius": 0.031, "friction": 0.51, "mass": 0.112, "grasp_limit": 7.5, ..., "stage": "picking",
               "status": "feasible", "robust": true, "validation": "held",
               "normal_force_N": [f_z1, f_z2, f_z3], ...}, ...]}

The digest covers the whole table (limits, channels, fingers, keys, rows): an edit after export is
refused on load. It detects edits, not a forger who recomputes it; the driver's own hard ceiling and
gate (:mod:`jaxgrasp_hand.safety`) hold whatever a table says.

:meth:`ForceTable.select` interpolates along the radius only, and only between rows that agree on
every other key; every key but the radius must be given as measured and must match a row's value
(the ellipsoid's ratios within :data:`SHAPE_TOL`), and any other input given must lie inside the
table's range. A row is used only when it is feasible, robust and held in simulation
(``validation = "held"``), unless the table was exported with the matching flag *and* the driver
is told so too.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

from .protocol import CHANNELS

FORMAT = "jaxgrasp-force-table/2"
# The inputs a row may carry. aspect_ratio (c / a) and equatorial_ratio (b / a): an ellipsoid fruit's shape;
# wrench_scale and the layout offsets: sweep inputs that choose between plans for one fruit.
INPUTS = ("radius", "friction", "mass", "grasp_limit", "manipulation_limit", "min_normal", "aspect_ratio",
          "equatorial_ratio", "wrench_scale", "lat_offset_deg", "lon_offset_deg")
SHAPES = ("sphere", "ellipsoid", "mesh")
VALIDATIONS = ("held", "dropped", "not simulated", "unvalidated")
# Radii and the other inputs travel through float32 in jaxgrasp.
REL_TOL = 1e-6
# A measured ellipsoid's c / a and b / a match a table's value within 2 % (1 mm of caliper on 5 cm).
SHAPE_TOL = 0.02
RATIOS = ("aspect_ratio", "equatorial_ratio")


def table_digest(data: dict) -> str:
    """SHA-256 of a table's canonical JSON (sorted keys, no spaces), its own ``sha256`` field left out."""
    body = {k: v for k, v in data.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()).hexdigest()


def seal(data: dict) -> dict:
    """``data`` with its ``sha256`` set: what ``jaxgrasp export`` writes."""
    return {**data, "sha256": table_digest(data)}


def _number(v, what):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{what} = {v!r}: must be a finite number")
    return float(v)


def _tol(key: str, v: float) -> float:
    """How far a measured ``key`` may lie from a table's value: :data:`SHAPE_TOL` for a shape's ratio, else float32
    rounding (:data:`REL_TOL`)."""
    return SHAPE_TOL * abs(v) if key in RATIOS else REL_TOL * max(abs(v), 1.0)


def _flag(key: str) -> str:
    return "--" + key.replace("_", "-")


def semi_axes_inputs(semi_axes) -> dict:
    """A measured ellipsoid's table inputs from its semi-axes (m): ``[a, c]`` (a caliper's equatorial and
    stem-axis half-widths, b = a) or ``[a, b, c]`` (x, y, z of the fruit frame, z along the stem). The radius
    is the sphere of equal volume's, ``(a b c)^(1/3)``."""
    ax = list(semi_axes)
    if len(ax) not in (2, 3):
        raise ValueError(f"--semi-axes {','.join(map(str, ax))}: give two (a, c: equatorial and along the stem) or "
                         "three (a, b, c) semi-axes in metres")
    ax = [_number(v, "--semi-axes") for v in ax]
    if any(v <= 0 or v > 0.3 for v in ax):
        raise ValueError(f"--semi-axes {','.join(f'{v:g}' for v in ax)}: each a half-width in metres, in (0, 0.3]"
                         + (" (these look like centimetres or millimetres)" if max(ax) > 0.3 else ""))
    a, b, c = (ax[0], ax[0], ax[1]) if len(ax) == 2 else ax
    return {"radius": (a * b * c) ** (1.0 / 3.0), "aspect_ratio": c / a, "equatorial_ratio": b / a}


@dataclass(frozen=True)
class Selection:
    """What :meth:`ForceTable.select` chose: per-channel forces (N), the limit the gate must apply (the
    strictest of the table's and the rows'), and the rows with their interpolation weights."""
    stage: str
    forces: dict
    grasp_limit: float
    rows: tuple
    weights: tuple


@dataclass(frozen=True)
class ForceTable:
    fingers: tuple
    channels: tuple
    grasp_limit: float
    manipulation_limit: float
    rows: tuple
    provenance: dict
    keys: tuple = ("radius",)
    hand: str = ""
    stage_order: tuple = ()
    shape: str = "sphere"
    allowed: tuple = ()  # "unvalidated", "non_robust": what export let through

    @classmethod
    def load(cls, path) -> "ForceTable":
        path = Path(path)
        name = f"force table {str(path)!r}"
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{name}: cannot be read as JSON ({e})") from None
        return cls.from_dict(data, name)

    @classmethod
    def from_dict(cls, data, name: str = "force table") -> "ForceTable":
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            got = data.get("format") if isinstance(data, dict) else type(data).__name__
            old = " (an older table, whose digest covers its rows only): re-export it with `jaxgrasp export`" \
                if got == "jaxgrasp-force-table/1" else ""
            raise ValueError(f"{name}: format {got!r}, expected {FORMAT!r}{old}")
        if "sha256" not in data:
            raise ValueError(f"{name}: no sha256; re-export it with `jaxgrasp export`")
        try:
            digest = table_digest(data)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name}: not a table jaxgrasp wrote ({e}); re-export it") from None
        if data["sha256"] != digest:
            raise ValueError(f"{name}: its contents do not match its digest (sha256): the file was changed after "
                             "export; re-export it")
        for key in ("channels", "fingers", "limits", "rows", "stages", "keys", "allowed"):
            if key not in data:
                raise ValueError(f"{name}: missing {key!r}; re-export it with `jaxgrasp export`")
        ch = data["channels"]
        if not (isinstance(ch, list) and ch and all(isinstance(c, str) for c in ch)):
            raise ValueError(f"{name}: channels = {ch!r}: a non-empty list of channel names")
        for c in ch:
            if c not in CHANNELS:
                raise ValueError(f"{name}: channel {c!r} unknown; allowed: {list(CHANNELS)}")
        dup = sorted({c for c in ch if ch.count(c) > 1})
        if dup:
            raise ValueError(f"{name}: channels {dup} appear more than once; each contact needs its own finger")
        fingers = data["fingers"]
        if not (isinstance(fingers, list) and len(fingers) == len(ch) and all(isinstance(f, str) for f in fingers)):
            raise ValueError(f"{name}: fingers = {fingers!r}: one name per channel ({len(ch)})")
        lim = data["limits"]
        if not isinstance(lim, dict):
            raise ValueError(f"{name}: limits must be an object with grasp_limit and manipulation_limit")
        try:
            fg = _number(lim["grasp_limit"], f"{name}: limits.grasp_limit")
            fm = _number(lim["manipulation_limit"], f"{name}: limits.manipulation_limit")
        except KeyError as e:
            raise ValueError(f"{name}: limits needs {e.args[0]!r}") from None
        if fg <= 0 or fm <= 0:
            raise ValueError(f"{name}: limits must be positive (grasp_limit {fg}, manipulation_limit {fm})")
        keys = data["keys"]
        if not (isinstance(keys, list) and keys and keys[0] == "radius" and all(k in INPUTS for k in keys)
                and len(set(keys)) == len(keys)):
            raise ValueError(f"{name}: keys = {keys!r}: 'radius' first, then names from {list(INPUTS[1:])}")
        stages = data["stages"]
        if not (isinstance(stages, list) and stages and all(isinstance(s, str) for s in stages)
                and len(set(stages)) == len(stages)):
            raise ValueError(f"{name}: stages = {stages!r}: a list of distinct stage names, in the order of a pick")
        allowed = data["allowed"]
        if not (isinstance(allowed, dict) and set(allowed) == {"unvalidated", "non_robust"}
                and all(isinstance(v, bool) for v in allowed.values())):
            raise ValueError(f"{name}: allowed = {allowed!r}: {{'unvalidated': bool, 'non_robust': bool}}")
        shape = data.get("shape", "sphere")
        if shape not in SHAPES:
            raise ValueError(f"{name}: shape = {shape!r}; allowed: {list(SHAPES)}")
        rows = data["rows"]
        if not isinstance(rows, list) or not rows:
            raise ValueError(f"{name}: rows must be a non-empty list")
        prov = data.get("provenance", {})
        if not isinstance(prov, dict):
            raise ValueError(f"{name}: provenance must be an object")
        for i, r in enumerate(rows):
            cls._check_row(r, i, name, len(ch), keys, stages, allowed)
        strictest = min(float(r["grasp_limit"]) for r in rows)
        if abs(fg - strictest) > REL_TOL * max(fg, 1.0):
            raise ValueError(f"{name}: limits.grasp_limit = {fg:g} N disagrees with its rows' strictest grasp_limit "
                             f"{strictest:g} N; re-export it")
        return cls(tuple(fingers), tuple(ch), fg, fm, tuple(rows), dict(prov), tuple(keys),
                   str(data.get("hand", "")), tuple(stages), shape,
                   tuple(k for k in ("unvalidated", "non_robust") if allowed[k]))

    @staticmethod
    def _check_row(r, i, name, k, keys, stages, allowed):
        if not isinstance(r, dict):
            raise ValueError(f"{name}: row {i} must be an object")
        for key in ("radius", "grasp_limit", "stage", "status", "normal_force_N", "robust", "validation"):
            if key not in r:
                raise ValueError(f"{name}: row {i} has no {key!r}; re-export it with `jaxgrasp export`")
        for key in INPUTS:
            if key in r:
                _number(r[key], f"{name}: row {i} {key}")
        for key in keys:
            if key not in r:
                raise ValueError(f"{name}: row {i} has no {key!r}, one of the table's keys")
        if r["radius"] <= 0 or r["grasp_limit"] <= 0:
            raise ValueError(f"{name}: row {i}: radius and grasp_limit must be positive")
        if r["stage"] not in stages:
            raise ValueError(f"{name}: row {i} stage = {r['stage']!r}: not one of stages {stages}")
        if r["status"] not in ("feasible", "infeasible", "unsolved"):
            raise ValueError(f"{name}: row {i} status = {r['status']!r}; allowed: feasible, infeasible, unsolved")
        f = r["normal_force_N"]
        if r["status"] == "feasible":
            if not isinstance(f, list) or len(f) != k:
                raise ValueError(f"{name}: row {i}: normal_force_N must list {k} forces, one per channel")
            for j, v in enumerate(f):
                _number(v, f"{name}: row {i} normal_force_N[{j}]")
        elif f is not None:
            raise ValueError(f"{name}: row {i} is {r['status']} and must carry no forces (normal_force_N null)")
        if not isinstance(r["robust"], bool):
            raise ValueError(f"{name}: row {i} robust = {r['robust']!r}: true or false")
        if r["validation"] not in VALIDATIONS:
            raise ValueError(f"{name}: row {i} validation = {r['validation']!r}; allowed: {list(VALIDATIONS)}")
        if r["validation"] == "unvalidated" and r["status"] == "feasible" and not allowed["unvalidated"]:
            raise ValueError(f"{name}: row {i} is unvalidated, but the table was not exported with "
                             "--allow-unvalidated")
        if not r["robust"] and r["status"] == "feasible" and not allowed["non_robust"]:
            raise ValueError(f"{name}: row {i} is not robust, but the table was not exported with --allow-non-robust")
        cs = r.get("closing_speed")
        if cs is not None and not (isinstance(cs, int) and not isinstance(cs, bool) and 1 <= cs <= 1000):
            raise ValueError(f"{name}: row {i} closing_speed = {cs!r}: an integer in 1..1000")

    def stages(self):
        return list(self.stage_order)

    @property
    def closing_speed(self):
        """The slowest closing speed any row was planned for (robust plans' headroom covers its overshoot), or
        None where no row names one."""
        speeds = [r["closing_speed"] for r in self.rows if r.get("closing_speed") is not None]
        return min(speeds) if speeds else None

    def measured_from_semi_axes(self, semi_axes) -> dict:
        """:func:`semi_axes_inputs`, refused for a table that is not an ellipsoid's."""
        if self.shape != "ellipsoid":
            raise ValueError(f"--semi-axes: the table is for a {self.shape}; give --radius")
        return semi_axes_inputs(semi_axes)

    def forces_for(self, radius: float, stage: str, mode: str = "interpolate", **measured) -> dict:
        """Per-channel normal forces (N): :meth:`select`'s."""
        return self.select(radius, stage, mode, **measured).forces

    def select(self, radius: float, stage: str, mode: str = "interpolate", *, allow_unvalidated: bool = False,
               allow_non_robust: bool = False, **measured) -> Selection:
        """The forces for a measured fruit ``radius`` (m) at ``stage``.

        ``mode``: ``"nearest"`` or ``"interpolate"`` (linear between the two bracketing radii).
        ``measured``: the other inputs (``friction=…``, ``mass=…``, ``aspect_ratio=…``). Every key of the
        table but the radius must be given and match a row's value; any other input given must lie in the
        table's range. Refuses a radius outside the range, a stage not in the table, and rows that are not
        feasible, that dropped the fruit or were not simulated, or that are unvalidated or not robust
        (those two only pass with ``allow_unvalidated`` / ``allow_non_robust`` *and* a table exported so).
        """
        if isinstance(radius, bool) or not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
            raise ValueError(f"--radius {radius!r}: must be a positive number of metres")
        if radius > 0.3:
            raise ValueError(f"--radius {radius:g}: above 0.3 m, no fruit this hand picks; the radius is in metres "
                             f"({radius:g} cm is --radius {radius / 100:g})")
        if mode not in ("nearest", "interpolate"):
            raise ValueError(f"--mode {mode!r}: allowed 'nearest', 'interpolate'")
        rows = [r for r in self.rows if r["stage"] == stage]
        if not rows:
            raise ValueError(f"--stage {stage!r}: not in the table; stages: {self.stages()}")
        given = {}
        for key, v in measured.items():
            if key not in INPUTS[1:]:
                raise ValueError(f"{key}: not a table input; allowed: {list(INPUTS[1:])}")
            if v is not None:
                given[key] = _number(v, _flag(key))
        for key in self.keys[1:]:
            values = sorted({float(r[key]) for r in rows})
            listed = ", ".join(f"{x:g}" for x in values)
            if key not in given:
                raise ValueError(f"{_flag(key)}: the table varies {key} ({listed}); give the measured value")
            v = given[key]
            near = min(values, key=lambda x: abs(x - v))
            if abs(near - v) > _tol(key, v):
                raise ValueError(f"{_flag(key)} {v:g}: the table has rows at {listed} only; it neither blends nor "
                                 f"extrapolates forces planned for another {key}")
            rows = [r for r in rows if float(r[key]) == near]
        for key, v in given.items():
            if key in self.keys:
                continue
            have = [float(r[key]) for r in rows if key in r]
            if len(have) < len(rows):
                raise ValueError(f"{_flag(key)}: the table does not record {key}; leave it out")
            lo, hi = min(have), max(have)
            tol = _tol(key, v)
            if not lo - tol <= v <= hi + tol:
                span = f"{lo:g}" if lo == hi else f"[{lo:g}, {hi:g}]"
                raise ValueError(f"{_flag(key)} {v:g}: outside the table's {key} ({span}) for stage {stage!r}: "
                                 "it was not planned for this fruit")
        rows = sorted(rows, key=lambda r: r["radius"])
        lo, hi = rows[0]["radius"], rows[-1]["radius"]
        tol = REL_TOL * hi
        if not lo - tol <= radius <= hi + tol:
            raise ValueError(f"--radius {radius:g} m is outside the table's range [{lo:g}, {hi:g}] m for stage {stage!r}")
        if mode == "nearest":
            pick, weights = [min(rows, key=lambda r: abs(r["radius"] - radius))], [1.0]
        else:
            j = next((i for i, r in enumerate(rows) if r["radius"] >= radius - tol), len(rows) - 1)
            if j == 0 or abs(rows[j]["radius"] - radius) <= tol:
                pick, weights = [rows[j]], [1.0]
            else:
                a, b = rows[j - 1], rows[j]
                t = (radius - a["radius"]) / (b["radius"] - a["radius"])
                pick, weights = [a, b], [1 - t, t]
        for r in pick:
            self._usable(r, stage, allow_unvalidated, allow_non_robust)
        forces = [sum(w * float(r["normal_force_N"][i]) for w, r in zip(weights, pick)) for i in range(len(self.channels))]
        limit = min([self.grasp_limit] + [float(r["grasp_limit"]) for r in pick])
        return Selection(stage, dict(zip(self.channels, forces)), limit, tuple(pick), tuple(weights))

    @staticmethod
    def _usable(r, stage, allow_unvalidated, allow_non_robust):
        where = f"table row radius {r['radius']:g} m, stage {stage!r}"
        if r["status"] != "feasible":
            raise ValueError(f"{where} is {r['status']!r}: {r.get('reason') or 'no feasible forces'}; refusing to grasp")
        v = r["validation"]
        if v == "dropped":
            raise ValueError(f"{where} did not hold the fruit in simulation ({r.get('validation_failure') or 'dropped'})"
                             "; refusing to grasp")
        if v == "not simulated":
            raise ValueError(f"{where} could not be simulated ({r.get('validation_failure') or 'no reason recorded'});"
                             " refusing to grasp")
        if v == "unvalidated" and not allow_unvalidated:
            raise ValueError(f"{where} was not validated in simulation (exported with --allow-unvalidated); "
                             "pass --allow-unvalidated to use it anyway")
        if not r["robust"] and not allow_non_robust:
            raise ValueError(f"{where} is a min-Ψ plan on the friction cones' edge, not a robust one (exported with "
                             "--allow-non-robust); pass --allow-non-robust to use it anyway")
