"""Force tables built by hand for the driver's tests, in the format ``jaxgrasp export`` writes."""

import json

from jaxgrasp_hand.table import FORMAT, seal

ROW = {"grasp_limit": 7.5, "manipulation_limit": 3.5, "status": "feasible", "robust": True, "validation": "held"}


def make_table(rows, *, seal_it=True, **fields) -> dict:
    """A ``jaxgrasp-force-table/2`` of ``rows`` (each completed with :data:`ROW`'s defaults; infeasible rows carry
    no forces); ``fields`` replace the table's own (keys, limits, allowed, ...)."""
    rows = [{**ROW, **r} for r in rows]
    for r in rows:
        if r["status"] != "feasible":
            r["normal_force_N"] = None
    t = {"format": FORMAT, "provenance": {"config_sha256": "x"}, "hand": "rh56dfx", "shape": "sphere",
         "fingers": ["thumb", "index", "middle"], "channels": ["thumb_bend", "index", "middle"],
         "limits": {"grasp_limit": min(r["grasp_limit"] for r in rows), "manipulation_limit": 3.5},
         "stages": list(dict.fromkeys(r["stage"] for r in rows if isinstance(r["stage"], str))), "keys": ["radius"],
         "allowed": {"unvalidated": False, "non_robust": False}, "rows": rows}
    t.update(fields)
    return seal(t) if seal_it else t


def write_table(path, rows, **fields):
    path.write_text(json.dumps(make_table(rows, **fields)))
    return path
