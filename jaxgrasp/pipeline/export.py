"""``jaxgrasp export DIR --out TABLE.json``: a solve/sweep output as the hand driver's force table.

The table (format ``jaxgrasp-force-table/1``, read by ``jaxgrasp_hand.table``) holds, per
fruit radius and stage, the planned normal force of each finger, the finger-to-channel
mapping, the fruit's limits and the provenance (config hash, library version). Rows
keep their status: the driver refuses to grasp with a row that is not feasible.
"""

from __future__ import annotations

import csv
import datetime
import json
from pathlib import Path

from .. import __version__
from .config import ConfigError

FINGER_CHANNEL = {"thumb": "thumb_bend", "index": "index", "middle": "middle", "ring": "ring", "little": "little"}
DEFAULT_FINGERS = ("thumb", "index", "middle", "ring", "little")


def export_table(run_dir, out_path, fingers=None) -> dict:
    run = Path(run_dir)
    csv_path = run / "forces.csv"
    if not csv_path.is_file():
        raise ConfigError(f"export: {str(csv_path)!r} not found; run `jaxgrasp solve` or `jaxgrasp sweep` first")
    rows = list(csv.DictReader(open(csv_path, newline="")))
    if not rows:
        raise ConfigError(f"export: {str(csv_path)!r} has no rows")
    k = sum(1 for c in rows[0] if c.startswith("fz_"))
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else {}
    cfg = json.loads((run / "config.json").read_text()) if (run / "config.json").is_file() else {}
    if fingers is None:
        fingers = cfg.get("hand", {}).get("fingers") or list(DEFAULT_FINGERS[:k])
    if len(fingers) != k:
        raise ConfigError(f"export: {len(fingers)} fingers given for {k} contacts")
    for f in fingers:
        if f not in FINGER_CHANNEL:
            raise ConfigError(f"export: finger {f!r} has no RH56 channel; allowed: {list(FINGER_CHANNEL)}")
    table_rows = []
    for r in rows:
        table_rows.append({
            "radius": float(r["radius"]), "stage": r["stage"], "status": r["status"], "reason": r.get("reason", ""),
            "friction": float(r["friction"]), "mass": float(r["mass"]),
            "normal_force_N": [float(r[f"fz_{i}"]) for i in range(1, k + 1)],
            "tangential_force_N": [((float(r[f"fx_{i}"]) ** 2 + float(r[f"fy_{i}"]) ** 2) ** 0.5) for i in range(1, k + 1)],
            "psi": float(r["psi"]), "psi_star": float(r["psi_star"]) if r["psi_star"] not in ("", "nan") else None,
        })
    grasp = {float(r["grasp_limit"]) for r in rows}
    manip = {float(r["manipulation_limit"]) for r in rows}
    table = {
        "format": "jaxgrasp-force-table/1",
        "provenance": {"config_sha256": summary.get("config_sha256"), "jaxgrasp": __version__,
                       "source": str(run.resolve()), "created": datetime.datetime.now(datetime.timezone.utc).isoformat()},
        "fingers": list(fingers), "channels": [FINGER_CHANNEL[f] for f in fingers],
        # The strictest limit over the table: the driver checks every command against it.
        "limits": {"grasp_limit": min(grasp), "manipulation_limit": min(manip)},
        "rows": table_rows,
    }
    out = Path(out_path)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(table, indent=1))
    tmp.replace(out)
    return table
