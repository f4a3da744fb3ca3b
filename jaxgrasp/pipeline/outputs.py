"""Every file a command writes: the forces table's schema and atomic writers for CSV, Parquet, NPZ, JSON and PNG.

A file is written to ``NAME.tmp`` beside its target and renamed into place, so a reader (or a resumed
run) never sees half a file. ``solve``, ``sweep``, ``validate`` and ``trial`` write through here.
"""

from __future__ import annotations

import csv
import json
import math
import platform
from pathlib import Path

import jax
import numpy as np

from .. import __version__

WRENCH_COLUMNS = ("wx", "wy", "wz", "tx", "ty", "tz")  # the stage wrench in the fruit frame (N, N·m)


def atomic_write(path: Path, write) -> None:
    """``write(tmp)`` to ``path.tmp``, then rename it to ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    tmp.replace(path)


def write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


def write_json(path: Path, data, indent: int = 1) -> None:
    write_text(path, json.dumps(data, indent=indent, default=float))


def write_csv(path: Path, table) -> None:
    """Rows (dicts with the same keys, in column order) as CSV; floats with 9 significant digits."""
    def w(tmp):
        with open(tmp, "w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=list(table[0]))
            wr.writeheader()
            for row in table:
                wr.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
    atomic_write(path, w)


def write_parquet(path: Path, table) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    atomic_write(path, lambda tmp: pq.write_table(pa.Table.from_pylist(table), tmp))


def write_npz(path: Path, **arrays) -> None:
    def w(tmp):
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    atomic_write(path, w)


def save_figure(path: Path, fig, dpi: int = 110) -> None:
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))


def device_info() -> dict:
    d = jax.devices()[0]
    return {"platform": d.platform, "device": str(d.device_kind), "count": jax.device_count(),
            "host": platform.node(), "jax": jax.__version__, "jaxgrasp": __version__}


def f32(v) -> float:
    """An input held in float32, written back at float32 precision (0.062, not 0.061999999)."""
    return float(f"{float(v):.7g}")


def force_table(scenarios, res, rows, stage_names, k: int, scenario_index=None, extra=None):
    """The rows of ``forces.csv`` (list of dicts, column order fixed; docs/outputs.md).

    ``extra``: per row, a dict of further columns (robust plans) placed before the forces.
    """
    ev = res.evaluation
    out = []
    for s, info in enumerate(rows):
        row = {
            "scenario": int(s if scenario_index is None else scenario_index[s]),
            "stage": stage_names[s],
            "radius": f32(scenarios.radius[s]), "mass": f32(scenarios.mass[s]),
            "friction": f32(scenarios.friction[s]), "grasp_limit": f32(scenarios.grasp_limit[s]),
            "manipulation_limit": f32(scenarios.manipulation_limit[s]), "min_normal": f32(scenarios.min_normal[s]),
            **{c: f32(v) for c, v in zip(WRENCH_COLUMNS, np.asarray(scenarios.wrench[s]))},
            "status": info["status"],
            "psi": float(ev.objectives[s, 0]), "phi": float(ev.objectives[s, 1]), "cv": float(ev.cv[s]),
            "equilibrium_residual": float(ev.residual[s]),
            "psi_star": info["psi_star"], "gap": info["gap"],
            "psi_evolution": float(res.psi_evolution[s]), "refined": bool(res.refined[s]),
            "reason": info["reason"],
        }
        if extra is not None:
            row.update(extra[s])
        for i in range(k):
            j = i + 1
            row[f"lat_deg_{j}"] = math.degrees(float(ev.lat[s, i]))
            row[f"lon_deg_{j}"] = math.degrees(float(ev.lon[s, i]))
            row[f"fx_{j}"], row[f"fy_{j}"], row[f"fz_{j}"] = (float(v) for v in ev.force_contact[s, i])
            row[f"Fx_{j}"], row[f"Fy_{j}"], row[f"Fz_{j}"] = (float(v) for v in ev.force_fruit[s, i])
        out.append(row)
    return out
