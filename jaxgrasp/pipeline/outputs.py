"""Every file a command writes: the forces table's schema and atomic writers for CSV, Parquet, NPZ, JSON and PNG.

A file is written to ``NAME.tmp`` beside its target and renamed into place, so a reader (or a resumed
run) never sees half a file. ``solve``, ``sweep``, ``validate`` and ``trial`` write through here. JAX is
imported by the two functions that use it: the figures' processes (:mod:`jaxgrasp.plot_workers`) write through
this module and start without it (1.3 s a process on a CPU).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import platform
from pathlib import Path

import numpy as np

from .. import __version__

WRENCH_COLUMNS = ("wx", "wy", "wz", "tx", "ty", "tz")  # the stage wrench in the fruit frame (N, N·m)


RUN_MARK = "run.json"
# Everything a jaxgrasp command writes into an output directory (--force deletes only these).
KNOWN_OUTPUTS = ("forces.csv", "forces.parquet", "certificates.npz", "fronts.npz", "fronts.png", "summary.json", "config.json",
                 "manifest.json", "checkpoints", "validation.csv", "validation.json", "validation.md",
                 "validation.png", "trials.csv", "trials.json", "trials.md", "trials.png", RUN_MARK)


def _known(name: str) -> bool:
    return name in KNOWN_OUTPUTS or (name.startswith("sweep_") and name.endswith(".png")) or name.endswith(".tmp")


def claim_output_dir(out: Path, command: str, digest: str, *, force: bool = False, log=None) -> Path:
    """Make ``out`` this run's output directory, or refuse one that holds another run's results.

    A directory that is empty, missing, or marked (``run.json``) by the same command with the same
    config is used as it is. Anything else is refused with a one-line error, unless ``force``:
    then, if it holds nothing but jaxgrasp's own outputs, it is emptied first; files jaxgrasp did
    not write are never deleted.
    """
    import shutil

    from .config import ConfigError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r}: exists and is not a directory")
    entries = sorted(e.name for e in out.iterdir() if not e.name.startswith(".")) if out.exists() else []
    if entries:
        mark = {}
        try:
            mark = json.loads((out / RUN_MARK).read_text()) if (out / RUN_MARK).is_file() else {}
        except (OSError, ValueError):
            mark = {}
        same = isinstance(mark, dict) and mark.get("command") == command and mark.get("config_sha256") == digest
        if force or not same:
            if isinstance(mark, dict) and mark.get("command") == command:
                what = f"the results of a `jaxgrasp {command}` of another config"
            elif isinstance(mark, dict) and mark.get("command"):
                what = f"the results of a `jaxgrasp {mark['command']}` (this is a `jaxgrasp {command}`)"
            else:
                what = "a sweep" if "manifest.json" in entries else "other files"
            unknown = [e for e in entries if not _known(e)]
            if not force:
                raise ConfigError(f"--out {str(out)!r} holds {what} ({', '.join(entries[:4])}"
                                  f"{' …' if len(entries) > 4 else ''}); choose another directory, or pass --force to "
                                  "replace it")
            if unknown:
                raise ConfigError(f"--force: {str(out)!r} holds files jaxgrasp did not write ({', '.join(unknown[:4])}); "
                                  "refusing to delete them: choose another directory")
            shutil.rmtree(out)
            if log:
                log(f"  --force: removed the previous results in {out}")
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / RUN_MARK, {"command": command, "config_sha256": digest, "jaxgrasp": __version__})
    except OSError as e:
        raise ConfigError(f"--out {str(out)!r}: cannot write there ({e.strerror})") from None
    return out


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes: validation.json names the forces.csv it validated, and export checks it."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def atomic_write(path: Path, write) -> None:
    """``write(tmp)`` to ``path.tmp``, then rename it to ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    tmp.replace(path)


def write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


def json_safe(data):
    """``data`` with every non-finite float (NaN, ±inf) as None: JSON has no NaN, and strict parsers reject it."""
    if isinstance(data, dict):
        return {k: json_safe(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [json_safe(v) for v in data]
    if isinstance(data, (float, np.floating)):
        return float(data) if math.isfinite(data) else None
    if isinstance(data, np.integer):
        return int(data)
    if isinstance(data, np.ndarray):
        return json_safe(data.tolist())
    return data


def write_json(path: Path, data, indent: int = 1) -> None:
    """Strict JSON (no NaN: a missing number is null)."""
    write_text(path, json.dumps(json_safe(data), indent=indent, default=float, allow_nan=False))


def _text(col) -> list:
    """One column's CSV fields: floats with 9 significant digits, the rest as ``str`` (a missing value empty)."""
    import pyarrow as pa

    if isinstance(col, (pa.Array, pa.ChunkedArray)):
        import pyarrow.compute as pc

        if pa.types.is_floating(col.type):  # Python's % over the list: the text of np.char.mod, in 2/5 of its time
            return ["%.9g" % v for v in col.to_numpy(zero_copy_only=False).astype(np.float64).tolist()]
        if pa.types.is_boolean(col.type):
            return np.where(col.to_numpy(zero_copy_only=False), "True", "False").tolist()
        if pa.types.is_integer(col.type) and not col.null_count:
            return col.to_numpy().astype(str).tolist()
        return pc.fill_null(col.cast(pa.string()), "").to_pylist()
    return ["" if v is None else f"{v:.9g}" if isinstance(v, float) else str(v) for v in col]


def write_csv(path: Path, table) -> None:
    """A table as CSV in one pass over its columns: an Arrow table (:func:`force_table`), or rows (dicts with the
    same keys, in column order); floats with 9 significant digits."""
    if isinstance(table, list):
        names = list(table[0])
        cols = [_text([row[c] for row in table]) for c in names]
    else:
        names = table.column_names
        cols = [_text(table.column(c)) for c in names]

    def w(tmp):
        with open(tmp, "w", newline="") as fh:
            wr = csv.writer(fh)
            wr.writerow(names)
            wr.writerows(zip(*cols))
    atomic_write(path, w)


# The unit of each forces.csv column (docs/outputs.md), by name or by name before its contact index.
UNITS = {"radius": "m", "semi_axis_a": "m", "semi_axis_b": "m", "semi_axis_c": "m", "mass": "kg", "friction": "1",
         "grasp_limit": "N", "manipulation_limit": "N", "min_normal": "N", "wx": "N", "wy": "N", "wz": "N",
         "tx": "N m", "ty": "N m", "tz": "N m", "psi": "N^2", "psi_star": "N^2", "dual_bound": "N^2", "farkas_margin": "N", "psi_evolution": "N^2", "phi": "1",
         "cv": "N", "equilibrium_residual": "N", "gap": "1", "lat_deg": "deg", "lon_deg": "deg", "fx": "N", "fy": "N",
         "fz": "N", "fruit_fx": "N", "fruit_fy": "N", "fruit_fz": "N", "placement_error_mm": "mm",
         "load_headroom_N": "N", "psi_nominal": "N^2", "robust_dual_gap": "N^2", "robust_residual_N": "N",
         "robust_cone_violation_N": "N", "robust_cap_margin_N": "N", "force_headroom": "1", "robust_cost": "1", "sigma_min_G": "1",
         "ferrari_canny_eps": "1"}


def column_unit(name: str) -> str:
    """``name``'s unit ("" where it has none: names, statuses, counts)."""
    if name in UNITS:
        return UNITS[name]
    head, _, tail = name.rpartition("_")
    return UNITS.get(head, "") if tail.isdigit() else ""


def write_parquet(path: Path, t) -> None:
    """An Arrow table (:func:`force_table`) as Parquet; the schema's metadata ``units`` maps each column to its unit
    (JSON)."""
    import pyarrow.parquet as pq

    units = {c: column_unit(c) for c in t.column_names if column_unit(c)}
    t = t.replace_schema_metadata({**(t.schema.metadata or {}), b"units": json.dumps(units).encode()})
    atomic_write(path, lambda tmp: pq.write_table(t, tmp))


def write_npz(path: Path, **arrays) -> None:
    def w(tmp):
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    atomic_write(path, w)


def certificate_arrays(scenarios, lat, lon, rows, proof, spec) -> dict:
    """What ``certificates.npz`` holds: every row's certificate and the inputs it was computed from (float64), what
    ``jaxgrasp verify`` checks (:mod:`jaxgrasp.verify`; docs/outputs.md gives the layout). ``kind``: 1 the
    dual point of a proven optimum, 2 a Farkas ray, 0 none (certificate inaccurate, error or off)."""
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    info = _record_columns(rows, ROW_DEFAULTS)
    n = len(info["certificate"])
    cert = info["certificate"].to_numpy(zero_copy_only=False).astype(str)
    kind = np.select([cert == "optimal", cert == "infeasible"], [1, 2], 0).astype(np.int8)
    keep = lambda a: np.where((kind > 0).reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0)  # noqa: E731
    arrays = {"row": np.arange(n), "kind": kind,
              "psi_star": f64(info["psi_star"].to_numpy(zero_copy_only=False)),
              "prover": info["prover"].to_numpy(zero_copy_only=False).astype(str),
              **{key: keep(f64(proof[key])) for key in ("x", "y", "z_l", "z_q")},
              "lat": f64(lat), "lon": f64(lon),
              **{key: f64(getattr(scenarios, key)) for key in ("radius", "wrench", "friction", "grasp_limit",
                                                                "manipulation_limit", "min_normal", "weights",
                                                                "effort_map", "effort_limit")}}
    if spec.shape == "ellipsoid":
        arrays["semi_axes"] = arrays["radius"][:, None] * f64(scenarios.axis_scale)
    elif spec.shape != "sphere":  # a mesh: the contacts as the solver placed them on its surface
        import jax

        from ..model.layout import surface_layout

        with jax.enable_x64(True):
            pos, frame = surface_layout(arrays["radius"], f64(scenarios.axis_scale), arrays["lat"], arrays["lon"],
                                        spec.surface)
        arrays["contact_pos"], arrays["contact_frame"] = f64(pos), f64(frame)
    return arrays


def check_rows(arrays: dict, rows):
    """Each certified row's certificate checked by :mod:`jaxgrasp.verify` (its own float64 grasp matrix) before the
    row is written; returns the rows (an Arrow table, :func:`jaxgrasp.pipeline.solve.classify`'s) with
    ``dual_bound`` (an optimum's proven lower bound on Ψ*, N²) and ``farkas_margin`` (an infeasibility's unit-size
    ray's margin) as the checker recomputes them. A certificate that does not check is claimed by nothing: its
    row's certificate becomes ``unchecked`` (its ``kind`` 0 in ``arrays``), an optimum's Ψ* and gap are left
    empty, and an infeasible row becomes ``unsolved``."""
    import pyarrow as pa

    from ..verify import check_certificates

    chk = check_certificates(arrays)
    kind = np.array(arrays["kind"])
    cols = dict(zip(rows.column_names, rows.columns))
    get = lambda c, t: np.asarray(cols[c].to_numpy(zero_copy_only=False), t).copy()  # noqa: E731
    status, reason, cert = (get(c, object) for c in ("status", "reason", "certificate"))
    psi_star, gap = get("psi_star", float), get("gap", float)
    why = np.asarray(chk["why"], dtype=str).astype(object)
    bad = (kind > 0) & ~np.asarray(chk["ok"], bool)
    arrays["kind"][bad] = 0
    cert[bad], psi_star[bad], gap[bad] = "unchecked", math.nan, math.nan
    gone = bad & (status == "infeasible")
    status[gone] = "unsolved"
    reason[gone] = "its infeasibility certificate does not check: " + why[gone]
    rest = bad & ~gone
    reason[rest] = np.where(reason[rest] != "", reason[rest] + "; ", "") + "its certificate does not check: " + why[rest]
    cols.update(status=status.astype(str), reason=reason.astype(str), certificate=cert.astype(str), psi_star=psi_star,
                gap=gap, dual_bound=np.where(kind == 1, np.asarray(chk["bound"], float), math.nan),
                farkas_margin=np.where(kind == 2, np.asarray(chk["margin"], float), math.nan))
    return pa.table({c: v if isinstance(v, (pa.Array, pa.ChunkedArray)) else pa.array(v) for c, v in cols.items()})


STATUSES = ("feasible", "infeasible", "unsolved")  # a row's status


def status_counts(table) -> dict:
    """How many rows of a table have each of :data:`STATUSES`."""
    status = table.column("status").to_numpy(zero_copy_only=False).astype(str)
    return {st: int(np.sum(status == st)) for st in STATUSES}


def write_certificates(path: Path, arrays: dict) -> None:
    """``certificates.npz`` from :func:`certificate_arrays` (after :func:`check_rows`)."""
    write_npz(path, **arrays)


def save_figure(path: Path, fig, dpi: int = 110) -> None:
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))


def device_info() -> dict:
    import jax

    d = jax.devices()[0]
    return {"platform": d.platform, "device": str(d.device_kind), "count": jax.device_count(),
            "host": platform.node(), "jax": jax.__version__, "jaxgrasp": __version__}


def f32(v):
    """Inputs held in float32, written back at float32 precision (0.062, not 0.061999999): a float, or an array."""
    if np.ndim(v) == 0:
        return float(f"{float(v):.7g}")
    return np.char.mod("%.7g", np.asarray(v, np.float64)).astype(np.float64)


SEMI_AXIS_COLUMNS = ("semi_axis_a", "semi_axis_b", "semi_axis_c")  # an ellipsoid's, m, after the radius
ROW_DEFAULTS = {"certificate": "off", "prover": "", "dual_bound": math.nan, "farkas_margin": math.nan}


def _record_columns(records, defaults=None) -> dict:
    """A table's columns (the classified rows, the robust columns: an Arrow table, or dicts with shared keys in
    first-seen key order), with ``defaults`` for the columns it lacks or leaves empty."""
    import pyarrow as pa

    t = records if isinstance(records, pa.Table) else pa.Table.from_pylist(records)
    cols = {c: t.column(c) for c in t.column_names}
    for c, v in (defaults or {}).items():
        if c not in cols:
            cols[c] = pa.array([v] * t.num_rows)
        elif cols[c].null_count:
            cols[c] = cols[c].fill_null(v)
    return cols


def force_table(scenarios, res, rows, stage_names, k: int, scenario_index=None, extra=None, shape="sphere",
                surface=None):
    """``forces.csv`` as an Arrow table (column order fixed; docs/outputs.md), built column by column.

    ``rows``: the rows' classification (:func:`jaxgrasp.pipeline.solve.classify`'s table: status, reason, Ψ*, gap,
    certificate, prover, dual bound, Farkas margin). ``extra``: a table of further columns (robust plans) placed
    before the forces. ``shape = "ellipsoid"``: the semi-axes follow the radius (of the sphere of equal
    volume). ``surface``: the fruit's surface (:attr:`Spec.surface`); given, each row's grasp quality at its layout
    (σ_min(G) and the Ferrari–Canny ε, :func:`jaxgrasp.model.quality.layout_quality`) is written.
    """
    import pyarrow as pa

    ev = res.evaluation
    info = _record_columns(rows, ROW_DEFAULTS)
    n = len(info["status"])
    radius = np.asarray(scenarios.radius, np.float64)
    wrench = np.asarray(scenarios.wrench, np.float64)
    obj = np.asarray(ev.objectives, np.float64)
    cols = {"scenario": np.arange(n) if scenario_index is None else np.asarray(scenario_index, np.int64),
            "stage": pa.array(list(stage_names), pa.string()), "radius": f32(radius)}
    if shape == "ellipsoid":
        semi = radius[:, None] * np.asarray(scenarios.axis_scale, np.float64)
        cols.update({c: f32(semi[:, i]) for i, c in enumerate(SEMI_AXIS_COLUMNS)})
    cols.update({c: f32(getattr(scenarios, c)) for c in ("mass", "friction", "grasp_limit", "manipulation_limit",
                                                         "min_normal")})
    cols.update({c: f32(wrench[:, i]) for i, c in enumerate(WRENCH_COLUMNS)})
    cols.update({"status": info["status"], "psi": obj[:, 0], "phi": obj[:, 1], "cv": np.asarray(ev.cv, np.float64),
                 "equilibrium_residual": np.asarray(ev.residual, np.float64),
                 **{c: info[c] for c in ("psi_star", "gap", "certificate", "prover", "dual_bound", "farkas_margin")},
                 "psi_evolution": np.asarray(res.psi_evolution, np.float64), "refined": np.asarray(res.refined, bool),
                 "reason": info["reason"]})
    if surface is not None:
        from ..model.quality import layout_quality

        cols["sigma_min_G"], cols["ferrari_canny_eps"] = layout_quality(scenarios.radius, scenarios.axis_scale,
                                                                        ev.lat, ev.lon, scenarios.friction, surface)
    if extra is not None:
        cols.update(_record_columns(extra))
    lat, lon = np.degrees(np.asarray(ev.lat, np.float64)), np.degrees(np.asarray(ev.lon, np.float64))
    planned = (np.asarray(info["status"].to_numpy(zero_copy_only=False)) == "feasible")[:, None]
    # the search's best violation is no plan: a row without one gets no forces
    fc = np.where(planned[..., None], np.asarray(ev.force_contact, np.float64), np.nan)
    ff = np.where(planned[..., None], np.asarray(ev.force_fruit, np.float64), np.nan)
    for i in range(k):  # over the contacts
        j = i + 1
        cols.update({f"lat_deg_{j}": lat[:, i], f"lon_deg_{j}": lon[:, i],
                     **{f"{a}_{j}": fc[:, i, d] for d, a in enumerate(("fx", "fy", "fz"))},
                     **{f"fruit_{a}_{j}": ff[:, i, d] for d, a in enumerate(("fx", "fy", "fz"))}})
    return pa.table({c: v if isinstance(v, (pa.Array, pa.ChunkedArray)) else pa.array(np.asarray(v))
                     for c, v in cols.items()})

