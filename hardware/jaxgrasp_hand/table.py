"""Force tables written by ``jaxgrasp export``: loading and choosing a row by radius.

Format ``jaxgrasp-force-table/1`` (JSON)::

    {"format": "jaxgrasp-force-table/1",
     "provenance": {"config_sha256": "...", "jaxgrasp": "0.1.0", "created": "..."},
     "fingers": ["thumb", "index", "middle"],          # one per contact, in contact order
     "channels": ["thumb_bend", "index", "middle"],    # RH56 channel of each finger
     "limits": {"grasp_limit": 7.5, "manipulation_limit": 3.5},
     "rows": [{"radius": 0.062, "stage": "picking", "status": "feasible",
               "normal_force_N": [f_z1, f_z2, f_z3], ...}, ...]}
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from .protocol import CHANNELS

FORMAT = "jaxgrasp-force-table/1"


@dataclass(frozen=True)
class ForceTable:
    fingers: tuple
    channels: tuple
    grasp_limit: float
    manipulation_limit: float
    rows: tuple
    provenance: dict

    @classmethod
    def load(cls, path) -> "ForceTable":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"force table {str(path)!r}: cannot be read as JSON ({e})") from None
        if data.get("format") != FORMAT:
            raise ValueError(f"force table {str(path)!r}: format {data.get('format')!r}, expected {FORMAT!r}")
        ch = tuple(data["channels"])
        for c in ch:
            if c not in CHANNELS:
                raise ValueError(f"force table: channel {c!r} unknown; allowed: {list(CHANNELS)}")
        rows = tuple(data["rows"])
        for i, r in enumerate(rows):
            if len(r["normal_force_N"]) != len(ch):
                raise ValueError(f"force table row {i}: {len(r['normal_force_N'])} forces for {len(ch)} channels")
        lim = data["limits"]
        return cls(tuple(data["fingers"]), ch, float(lim["grasp_limit"]), float(lim["manipulation_limit"]), rows,
                   dict(data.get("provenance", {})))

    def stages(self):
        return sorted({r["stage"] for r in self.rows})

    def forces_for(self, radius: float, stage: str, mode: str = "interpolate") -> dict:
        """Per-channel normal forces (N) for a measured fruit ``radius`` (m) and ``stage``.

        ``mode`` is ``"nearest"`` or ``"interpolate"`` (linear between the two bracketing
        radii). Refuses a radius outside the table's range for that stage, a stage not in
        the table, and rows that are not feasible.
        """
        if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
            raise ValueError(f"radius = {radius!r}: must be a positive number of metres")
        rows = sorted((r for r in self.rows if r["stage"] == stage), key=lambda r: r["radius"])
        if not rows:
            raise ValueError(f"stage {stage!r}: not in the table; stages: {self.stages()}")
        lo, hi = rows[0]["radius"], rows[-1]["radius"]
        tol = 1e-6 * hi  # radii travel through float32 in jaxgrasp
        if not lo - tol <= radius <= hi + tol:
            raise ValueError(f"radius {radius} m is outside the table's range [{lo}, {hi}] m for stage {stage!r}")
        if mode == "nearest":
            pick = [min(rows, key=lambda r: abs(r["radius"] - radius))]
            weights = [1.0]
        elif mode == "interpolate":
            j = next(i for i, r in enumerate(rows) if r["radius"] >= radius - 1e-12)
            if j == 0 or abs(rows[j]["radius"] - radius) < 1e-12:
                pick, weights = [rows[j]], [1.0]
            else:
                a, b = rows[j - 1], rows[j]
                t = (radius - a["radius"]) / (b["radius"] - a["radius"])
                pick, weights = [a, b], [1 - t, t]
        else:
            raise ValueError(f"mode = {mode!r}: allowed 'nearest', 'interpolate'")
        for r in pick:
            if r.get("status") != "feasible":
                raise ValueError(f"table row radius {r['radius']} m, stage {stage!r} is {r.get('status')!r}: "
                                 f"{r.get('reason', 'no feasible forces')}; refusing to grasp")
        forces = [sum(w * r["normal_force_N"][i] for w, r in zip(weights, pick)) for i in range(len(self.channels))]
        return dict(zip(self.channels, forces))
