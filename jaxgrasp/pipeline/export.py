"""``jaxgrasp export DIR --out TABLE.json``: a solve/sweep output as the hand driver's force table.

The table (format ``jaxgrasp-force-table/2``, read by ``jaxgrasp_hand.table``) holds, per row
(fruit and stage), the planned normal force of each finger, whether the plan is robust and what
its validation in MJX found, every input that varies across rows as a key, the finger-to-channel
mapping, the fruit's limits and the provenance; one SHA-256 covers all of it.

Only validated, robust plans go to the hand by default: a run without a ``validation.json`` of its
own ``forces.csv`` is refused unless ``allow_unvalidated``, and one planned without ``[robust]``
unless ``allow_non_robust``; either flag is recorded in the table, and the driver refuses such rows
unless it is told so as well. Rows that dropped the fruit in simulation are kept with their
verdict, and the driver never uses them.
"""

from __future__ import annotations

import csv
import datetime
import functools
import hashlib
import json
import math
from pathlib import Path

from jaxgrasp_hand.table import FORMAT, INPUTS, seal

from .. import __version__
from .config import ConfigError
from .outputs import KNOWN_OUTPUTS, RUN_MARK, file_sha256, json_safe

FINGER_CHANNEL = {"thumb": "thumb_bend", "index": "index", "middle": "middle", "ring": "ring", "little": "little"}
DEFAULT_FINGERS = ("thumb", "index", "middle", "ring", "little")
# Sweep inputs that are not columns of forces.csv: read from the sweep's scenarios.
SCENARIO_INPUTS = ("wrench_scale", "lat_offset_deg", "lon_offset_deg")


def _combos(cfg: dict) -> list[dict]:
    """The sweep's scenarios, as the sweep expanded them (its config parsed again; random modes are seeded)."""
    from .config import expand_sweep, parse_config

    return expand_sweep(parse_config(cfg))


def _shape_inputs(cfg: dict, rows, get_combos) -> list[dict]:
    """Each ellipsoid row's ``aspect_ratio = c / a`` and ``equatorial_ratio = b / a`` (none for another shape),
    from the config: the swept spheroid's c / a (a = b), else ``[fruit] semi_axes``. (The float32 semi-axes of
    forces.csv would give ratios that differ in their 7th digit.)"""
    fr = cfg.get("fruit", {})
    if fr.get("shape") != "ellipsoid" or "semi_axis_a" not in rows[0]:
        return [{} for _ in rows]
    sw = cfg.get("sweep") if isinstance(cfg.get("sweep"), dict) else {}
    if "aspect_ratio" in sw:
        combos = get_combos()
        return [{"aspect_ratio": float(f"{combos[int(r['scenario'])]['aspect_ratio']:.7g}"), "equatorial_ratio": 1.0}
                for r in rows]
    a, b, c = (float(v) for v in fr["semi_axes"])
    shape = {"aspect_ratio": float(f"{c / a:.7g}"), "equatorial_ratio": float(f"{b / a:.7g}")}
    return [dict(shape) for _ in rows]


def _read_json(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"export: {str(path)!r} cannot be read as JSON ({e}); rerun the command that wrote it") from None
    if not isinstance(data, dict):
        raise ConfigError(f"export: {str(path)!r} is not a JSON object; rerun the command that wrote it")
    return data


def _check_consistent(run: Path, rows, summary: dict, cfg: dict, mark: dict) -> None:
    """The files of a run directory must come from one run: the same config digest everywhere."""
    digests = {}
    if cfg:
        digests["config.json"] = hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()
    for name, d in (("summary.json", summary), ("run.json", mark)):
        if d.get("config_sha256"):
            digests[name] = d["config_sha256"]
    if len(set(digests.values())) > 1:
        raise ConfigError(f"export: the files in {str(run)!r} come from different runs (config digests: "
                          + ", ".join(f"{n} {v[:12]}" for n, v in digests.items())
                          + "); rerun the solve or sweep into an empty directory")
    if summary.get("rows") is not None and summary["rows"] != len(rows):
        raise ConfigError(f"export: {str(run)!r}: forces.csv has {len(rows)} rows, summary.json says {summary['rows']}; "
                          "rerun the solve or sweep into an empty directory")


def _check_out(out: Path, run: Path, force: bool) -> None:
    """``--out`` may not land in another run's directory, replace a file jaxgrasp writes there, or replace a
    file that is not a force table; a table exported from another run is replaced only with ``force``."""
    if out.name in KNOWN_OUTPUTS or out.is_dir():
        raise ConfigError(f"export --out {str(out)!r}: names a run's own file or a directory; give a new file name "
                          "such as table.json")
    home = out.parent
    if home.resolve() != run.resolve() and any((home / f).exists() for f in (RUN_MARK, "manifest.json", "forces.csv")):
        raise ConfigError(f"export --out {str(out)!r}: {str(home)!r} is another run's directory; write the table "
                          f"into {str(run)!r} or a directory of its own")
    if out.exists():
        try:
            old = json.loads(out.read_text())
        except (OSError, ValueError):
            old = None
        if not (isinstance(old, dict) and str(old.get("format", "")).startswith("jaxgrasp-force-table/")):
            raise ConfigError(f"export --out {str(out)!r}: exists and is not a force table; refusing to replace it")
        source = (old.get("provenance") or {}).get("source") if isinstance(old.get("provenance"), dict) else None
        if source != str(run.resolve()) and not force:
            raise ConfigError(f"export --out {str(out)!r}: holds a table exported from {source!r}; pass --force to "
                              "replace it, or choose another name")


def _validation(run: Path, rows, forces_sha256: str) -> tuple[list, dict | None]:
    """Each row's verdict (``held``, ``dropped``, ``not simulated``) and its failure, from ``validation.csv``
    when ``validation.json`` names this ``forces.csv`` by its digest; ``(None, why)`` otherwise."""
    summary = _read_json(run / "validation.json")
    if not summary:
        return None, "it has no validation.json"
    if summary.get("forces_sha256") != forces_sha256:
        return None, "its validation.json is of another forces.csv (the digests differ)"
    try:
        vrows = list(csv.DictReader(open(run / "validation.csv", newline="")))
    except OSError as e:
        return None, f"its validation.csv cannot be read ({e.strerror})"
    if len(vrows) != len(rows) or any(v.get("stage") != r["stage"] or v.get("scenario") != r["scenario"]
                                      for v, r in zip(vrows, rows)):
        return None, "its validation.csv does not list forces.csv's rows"
    out = []
    for v in vrows:
        held = v.get("held", "")
        verdict = "held" if held == "True" else "dropped" if held == "False" else "not simulated"
        out.append((verdict, v.get("failure") or v.get("error") or ""))
    return out, {k: summary.get(k) for k in ("simulated", "held", "scene", "steps")}


def _scenario_inputs(cfg: dict, rows, get_combos) -> list[dict]:
    """Per row, the sweep inputs that are not columns of forces.csv (wrench scale, layout offsets); ``get_combos``:
    a function giving the sweep's scenarios (:func:`_combos`, called only where needed)."""
    sw = cfg.get("sweep") if isinstance(cfg.get("sweep"), dict) else {}
    swept = [k for k in SCENARIO_INPUTS if k in sw]
    if not swept:
        return [{} for _ in rows]
    combos = get_combos()
    return [{k: float(f"{combos[int(r['scenario'])][k]:.7g}") for k in swept} for r in rows]


def export_table(run_dir, out_path, fingers=None, *, allow_unvalidated: bool = False,
                 allow_non_robust: bool = False, force: bool = False) -> dict:
    run = Path(run_dir)
    csv_path = run / "forces.csv"
    if not csv_path.is_file():
        raise ConfigError(f"export: {str(csv_path)!r} not found; run `jaxgrasp solve` or `jaxgrasp sweep` first")
    rows = list(csv.DictReader(open(csv_path, newline="")))
    if not rows:
        raise ConfigError(f"export: {str(csv_path)!r} has no rows")
    k = sum(1 for c in rows[0] if c.startswith("fz_"))
    summary, cfg, mark = (_read_json(run / name) for name in ("summary.json", "config.json", "run.json"))
    _check_consistent(run, rows, summary, cfg, mark)
    out = Path(out_path)
    _check_out(out, run, force)
    if fingers is None:
        fingers = cfg.get("hand", {}).get("fingers") or list(DEFAULT_FINGERS[:k])
    if len(fingers) != k:
        raise ConfigError(f"export --fingers: {len(fingers)} fingers given for {k} contacts")
    dup = sorted({f for f in fingers if list(fingers).count(f) > 1})
    if dup:
        raise ConfigError(f"export --fingers: {dup} given more than once; each contact needs its own finger")
    for f in fingers:
        if f not in FINGER_CHANNEL:
            raise ConfigError(f"export --fingers: finger {f!r} has no RH56 channel; allowed: {list(FINGER_CHANNEL)}")
    robust = cfg.get("robust")
    if not isinstance(robust, dict) and not allow_non_robust:
        raise ConfigError(f"export: {str(run)!r} holds min-Ψ plans (its config has no [robust]): they sit on the "
                          "friction cones' edge and slip at the first error in μ or placement. Plan with [robust] "
                          "(docs/config.md), or pass --allow-non-robust to export them marked as such")
    forces_sha256 = file_sha256(csv_path)
    verdicts, vinfo = _validation(run, rows, forces_sha256)
    if verdicts is None and not allow_unvalidated:
        raise ConfigError(f"export: {str(run)!r} is not validated ({vinfo}); run `jaxgrasp validate {run}` first, "
                          "or pass --allow-unvalidated to export it marked as such")
    # Robust plans are made for a closing speed (their headroom covers its overshoot): each row carries it,
    # and the driver refuses to close faster.
    speed = int(robust.get("closing_speed", 25)) if isinstance(robust, dict) else None
    get_combos = functools.cache(lambda: _combos(cfg))  # parsed once, where a swept input needs it
    extra = _scenario_inputs(cfg, rows, get_combos)
    shapes = _shape_inputs(cfg, rows, get_combos)
    table_rows = []
    for i, r in enumerate(rows):
        feasible = r["status"] == "feasible"
        verdict, failure = verdicts[i] if verdicts is not None else ("unvalidated", "")
        table_rows.append({
            "scenario": int(r["scenario"]), "radius": float(r["radius"]), "stage": r["stage"], "status": r["status"],
            "reason": r.get("reason", ""),
            **{key: float(r[key]) for key in INPUTS[1:] if key in r}, **shapes[i], **extra[i],
            "robust": isinstance(robust, dict), "closing_speed": speed,
            "validation": verdict, "validation_failure": failure,
            # an infeasible row's forces are the search's best violation, not a plan: none is written
            "normal_force_N": [float(r[f"fz_{j}"]) for j in range(1, k + 1)] if feasible else None,
            "tangential_force_N": [math.hypot(float(r[f"fx_{j}"]), float(r[f"fy_{j}"])) for j in range(1, k + 1)]
            if feasible else None,
            "psi": float(r["psi"]) if feasible else None,
            "psi_star": float(r["psi_star"]) if r["psi_star"] not in ("", "nan") else None,
        })
    # Every input that varies across rows is a key the driver requires, except a mass set from the radius
    # by [sweep] density (the driver then checks a measured mass against the table's range).
    derived = {"mass"} if isinstance(cfg.get("sweep"), dict) and "density" in cfg["sweep"] else set()
    keys = ["radius"] + [key for key in INPUTS[1:] if key not in derived
                         and len({r[key] for r in table_rows if key in r}) > 1]
    stages = list(dict.fromkeys(r["stage"] for r in rows))
    table = {
        "format": FORMAT,
        "provenance": {"config_sha256": summary.get("config_sha256") or mark.get("config_sha256"),
                       "forces_sha256": forces_sha256, "validation": vinfo if verdicts is not None else None,
                       "jaxgrasp": __version__, "source": str(run.resolve()),
                       "created": datetime.datetime.now(datetime.timezone.utc).isoformat(),
                       **({"mesh": cfg["fruit"]["mesh"]} if "mesh" in cfg.get("fruit", {}) else {})},
        "hand": (cfg.get("hand") or {}).get("model", "fingertips"),
        "shape": cfg.get("fruit", {}).get("shape", "sphere"),
        "fingers": list(fingers), "channels": [FINGER_CHANNEL[f] for f in fingers],
        # The strictest limit over the table: the driver checks every command against it and the row's own.
        "limits": {"grasp_limit": min(r["grasp_limit"] for r in table_rows),
                   "manipulation_limit": min(r["manipulation_limit"] for r in table_rows)},
        "stages": stages, "keys": keys,
        "allowed": {"unvalidated": verdicts is None, "non_robust": not isinstance(robust, dict)},
        "rows": table_rows,
    }
    table = seal(json_safe(table))
    tmp = out.with_name(out.name + ".tmp")
    try:
        tmp.write_text(json.dumps(table, indent=1, allow_nan=False))
        tmp.replace(out)
    except OSError as e:
        raise ConfigError(f"export --out {str(out)!r}: cannot write there ({e.strerror})") from None
    return table
