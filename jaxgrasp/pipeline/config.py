"""The TOML config of ``jaxgrasp solve``: parsing and validation at the boundary.

Every problem with a config raises :class:`ConfigError` (a ``ValueError``) whose
message names the section and key, the value given and what is allowed. Units: SI;
angles in degrees where the key ends in ``_deg``. See ``docs/config.md``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..model.problem import SHAPES


class ConfigError(ValueError):
    """A config value is missing, unknown, of the wrong type or out of range."""


CERTIFICATES = ("auto", "jax", "clarabel", "off")  # [solver] certificate


def number(section, key, value, *, lo=None, hi=None, lo_open=False, integer=False, unit=""):
    """``value`` checked as a number of ``[section] key`` within its range; a one-line ConfigError otherwise."""
    where = f"[{section}] {key} = {value!r}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: must be a {'whole ' if integer else ''}number{' (' + unit + ')' if unit else ''}")
    if integer and not float(value).is_integer():
        raise ConfigError(f"{where}: must be a whole number")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise ConfigError(f"{where}: must be {'>' if lo_open else '>='} {lo}{' ' + unit if unit else ''}")
    if hi is not None and value > hi:
        hint = ""
        if unit == "m":  # a fruit's size in cm or mm
            hint = f" (lengths are in metres: {value:g} cm is {value / 100:g}, {value:g} mm is {value / 1000:g})"
        raise ConfigError(f"{where}: must be <= {hi}{' ' + unit if unit else ''}{hint}")
    return int(value) if integer else float(value)


def _list(section, key, value, n=None, **kw):
    if not isinstance(value, list):
        raise ConfigError(f"[{section}] {key} = {value!r}: must be a list of numbers")
    if n is not None and len(value) != n:
        raise ConfigError(f"[{section}] {key}: has {len(value)} numbers, needs {n}")
    return [number(section, f"{key}[{i}]", v, **kw) for i, v in enumerate(value)]


def _check_keys(section, table, allowed):
    if not isinstance(table, dict):
        raise ConfigError(f"[{section}]: must be a table")
    for key in table:
        if key not in allowed:
            raise ConfigError(f"[{section}] {key}: unknown key; allowed: {', '.join(sorted(allowed))}")


@dataclass(frozen=True)
class Fruit:
    radius: float  # the sphere's; for an ellipsoid the radius of the sphere of equal volume, (a b c)^(1/3)
    mass: float
    friction: float
    grasp_limit: float
    manipulation_limit: float
    min_normal: float = 0.0
    shape: str = "sphere"
    axis_scale: tuple = (1.0, 1.0, 1.0)  # semi-axes over radius (an ellipsoid's; the sphere's ones)
    mesh: object = field(default=None, compare=False)  # shape "mesh": its jaxgrasp.model.mesh.FruitMesh

    @property
    def semi_axes(self) -> tuple:
        return tuple(self.radius * s for s in self.axis_scale)

    @property
    def surface(self):
        """The shape as :func:`jaxgrasp.model.layout.surface_layout` takes it: a name, or the mesh."""
        return self.mesh if self.shape == "mesh" else self.shape


@dataclass(frozen=True)
class Contacts:
    count: int
    lat_deg: tuple = ()
    lon_deg: tuple = ()
    search: bool = False
    lat_bounds_deg: tuple = (-60.0, 60.0)
    lon_bounds_deg: tuple = (-180.0, 180.0)
    min_separation_deg: float = 30.0


@dataclass(frozen=True)
class Stage:
    name: str
    wrench: tuple
    include_gravity: bool = False


@dataclass(frozen=True)
class Solver:
    algorithm: str = "nsga2"
    population: int = 120
    generations: int = 2000
    crossover_prob: float = 0.8
    mutation_prob: float = 0.5
    seed: int = 0
    select: str = "min_psi"
    formulation: str = "nullspace"
    certificate: str = "auto"  # "auto" (jax on accelerators, clarabel on CPU), "jax", "clarabel" or "off"
    refine: bool = True
    layout_search: str = "joint"  # searched layouts: "joint" (coordinates and forces) or "bilevel" (forces exact)
    selection: str = "auto"  # NSGA-II's selection: "auto" (one kernel a scenario on an NVIDIA GPU) or "xla"


LAYOUT_SEARCHES = ("joint", "bilevel")
SELECTIONS = ("auto", "xla")


@dataclass(frozen=True)
class HandConfig:
    model: str
    fingers: tuple
    position: tuple = (0.0, 0.0, 0.0)
    rpy_deg: tuple = (0.0, 0.0, 0.0)
    parameters: tuple = ()  # (name, value) overrides of the hand file's [parameters]


@dataclass(frozen=True)
class Config:
    fruit: Fruit
    contacts: Contacts
    stages: tuple
    weights: tuple
    solver: Solver
    hand: HandConfig | None = None
    robust: object | None = None  # jaxgrasp.model.uncertainty.RobustSpec of the [robust] section
    source: dict = field(default_factory=dict, compare=False, hash=False)

    def digest(self) -> str:
        """SHA-256 of the config's canonical JSON and of its fruit mesh, if any (identifies results)."""
        mesh = self.fruit.mesh.digest if self.fruit.mesh is not None else ""
        return hashlib.sha256((json.dumps(self.source, sort_keys=True) + mesh).encode()).hexdigest()


MAX_RADIUS_M = 0.3  # no fruit a hand picks is larger: a bigger number is a size in cm or mm
SECTIONS = {"fruit", "contacts", "stages", "objective", "solver", "hand", "sweep", "trial", "output", "robust"}


def _ellipsoid(semi_axes):
    """``(radius of equal volume, semi-axes over it)`` of ``[fruit] semi_axes = [a, b, c]`` (m)."""
    if not (isinstance(semi_axes, list) and len(semi_axes) == 3):
        raise ConfigError(f"[fruit] semi_axes = {semi_axes!r}: three lengths [a, b, c] in m (x, y, z of the fruit frame)")
    ax = [number("fruit", f"semi_axes[{i}]", v, lo=0, lo_open=True, hi=MAX_RADIUS_M, unit="m")
          for i, v in enumerate(semi_axes)]
    if max(ax) > 4 * min(ax):
        raise ConfigError(f"[fruit] semi_axes = {ax}: the longest may be at most 4x the shortest")
    r = float(np.prod(ax)) ** (1.0 / 3.0)
    return r, tuple(a / r for a in ax)


def _fruit_mesh(fr: dict, base):
    """``[fruit] mesh`` (a path, relative to the config file's folder) and ``scale``: the checked mesh,
    and its absolute path for the run's copy of the config."""
    from ..model.mesh import MeshError, load_mesh

    if not isinstance(fr["mesh"], str):
        raise ConfigError(f"[fruit] mesh = {fr['mesh']!r}: a file path (STL, OBJ or PLY)")
    path = Path(fr["mesh"]).expanduser()
    if not path.is_absolute():
        path = Path(base or ".") / path
    scale = number("fruit", "scale", fr.get("scale", 1.0), lo=0, lo_open=True, hi=10.0)
    try:
        mesh = load_mesh(path.resolve(), scale)
    except MeshError as e:
        raise ConfigError(f"[fruit] mesh: {e}") from None
    if not 1e-3 <= mesh.radius <= 1.0:
        raise ConfigError(f"[fruit] mesh: its size (radius of equal volume {mesh.radius:.4g} m after scale = {scale:g}) "
                          "is outside 1 mm .. 1 m; give scale = 0.001 for a mesh in mm")
    return mesh, str(path.resolve())


def parse_config(data: dict, base=None) -> Config:
    """Validate a parsed TOML document and build a :class:`Config` (``base``: the folder relative paths
    in it start from, the config file's)."""
    _check_keys("top level", data, SECTIONS)
    for sec in ("fruit", "contacts", "stages"):
        if sec not in data:
            raise ConfigError(f"[{sec}]: missing section (required: [fruit], [contacts], [[stages]])")

    fr = data["fruit"]
    _check_keys("fruit", fr, {"radius", "mass", "density", "friction", "grasp_limit", "manipulation_limit", "min_normal",
                              "shape", "semi_axes", "mesh", "scale"})
    if ("mass" in fr) == ("density" in fr):
        raise ConfigError("[fruit] mass or density: give one (density in kg/m³ sets the mass from the fruit's volume)")
    shape = fr.get("shape", "sphere")
    if shape not in SHAPES:
        raise ConfigError(f"[fruit] shape = {shape!r}: allowed {', '.join(map(repr, SHAPES))}")
    size = {"sphere": "radius", "ellipsoid": "semi_axes", "mesh": "mesh"}[shape]
    for key in (size, "friction", "grasp_limit", "manipulation_limit"):
        if key not in fr:
            raise ConfigError(f"[fruit] {key}: missing (required for shape = {shape!r})")
    other = ({"radius", "semi_axes", "mesh", "scale"} - {size} - ({"scale"} if shape == "mesh" else set())) & set(fr)
    if other:
        raise ConfigError(f"[fruit] {other.pop()}: not a key of shape = {shape!r} (its size is {size})")
    mesh = None
    if shape == "mesh":
        mesh, where = _fruit_mesh(fr, base)
        data = {**data, "fruit": {**fr, "mesh": where}}  # the run's config.json names the file it used
        radius, scale = mesh.radius, (1.0, 1.0, 1.0)
    else:
        radius, scale = (fr["radius"], (1.0, 1.0, 1.0)) if shape == "sphere" else _ellipsoid(fr["semi_axes"])
    fruit = Fruit(
        radius=number("fruit", "radius" if shape == "sphere" else f"radius (of the {shape} of equal volume)", radius,
                      lo=0, lo_open=True, hi=MAX_RADIUS_M, unit="m"),
        mass=(number("fruit", "mass", fr["mass"], lo=0, lo_open=True, unit="kg") if "mass" in fr else
              number("fruit", "density", fr["density"], lo=0, lo_open=True, unit="kg/m³")
              * 4.0 / 3.0 * math.pi * float(radius) ** 3),
        friction=number("fruit", "friction", fr["friction"], lo=0, lo_open=True, hi=10.0),
        grasp_limit=number("fruit", "grasp_limit", fr["grasp_limit"], lo=0, lo_open=True, unit="N"),
        manipulation_limit=number("fruit", "manipulation_limit", fr["manipulation_limit"], lo=0, lo_open=True, unit="N"),
        min_normal=number("fruit", "min_normal", fr.get("min_normal", 0.0), lo=0, unit="N"),
        shape=shape, axis_scale=scale, mesh=mesh,
    )
    if fruit.min_normal > fruit.grasp_limit:
        raise ConfigError(f"[fruit] min_normal = {fruit.min_normal}: must be <= grasp_limit = {fruit.grasp_limit} N")

    ct = data["contacts"]
    _check_keys("contacts", ct, {"count", "lat_deg", "lon_deg", "search", "lat_bounds_deg", "lon_bounds_deg",
                                 "min_separation_deg"})
    if "count" not in ct:
        raise ConfigError("[contacts] count: missing (required, >= 2)")
    k = number("contacts", "count", ct["count"], lo=2, hi=10, integer=True)
    search = ct.get("search", False)
    if not isinstance(search, bool):
        raise ConfigError(f"[contacts] search = {search!r}: must be true or false")
    if search:
        latb = _list("contacts", "lat_bounds_deg", ct.get("lat_bounds_deg", [-60.0, 60.0]), 2, lo=-90, hi=90, unit="deg")
        lonb = _list("contacts", "lon_bounds_deg", ct.get("lon_bounds_deg", [-180.0, 180.0]), 2, lo=-360, hi=360, unit="deg")
        if not (latb[0] < latb[1] and lonb[0] < lonb[1]):
            raise ConfigError("[contacts] lat_bounds_deg / lon_bounds_deg: each must be [lower, upper] with lower < upper")
        sep = number("contacts", "min_separation_deg", ct.get("min_separation_deg", 30.0), lo=0, hi=180, unit="deg")
        contacts = Contacts(k, search=True, lat_bounds_deg=tuple(latb), lon_bounds_deg=tuple(lonb),
                            min_separation_deg=sep)
    else:
        for key in ("lat_deg", "lon_deg"):
            if key not in ct:
                raise ConfigError(f"[contacts] {key}: missing; give lat_deg and lon_deg lists of {k}, or search = true")
        lat = _list("contacts", "lat_deg", ct["lat_deg"], k, lo=-90, hi=90, unit="deg")
        lon = _list("contacts", "lon_deg", ct["lon_deg"], k, lo=-360, hi=360, unit="deg")
        _check_distinct(lat, lon)
        contacts = Contacts(k, lat_deg=tuple(lat), lon_deg=tuple(lon))

    st = data["stages"]
    if not isinstance(st, list) or not st:
        raise ConfigError("[[stages]]: must be one or more [[stages]] tables")
    stages, names = [], set()
    for i, s in enumerate(st):
        # a stage is named by its name (its number, from 1, until the name is known)
        sec = f"stages number {i + 1}"
        if isinstance(s, dict) and isinstance(s.get("name"), str) and s["name"]:
            sec = f"stages {s['name']!r}"
        _check_keys(sec, s, {"name", "wrench", "include_gravity"})
        name = s.get("name", f"stage{i + 1}")
        if not isinstance(name, str) or not name or name in names:
            raise ConfigError(f"[[stages]] number {i + 1}: name = {name!r}: must be a non-empty string, unique among "
                              "stages")
        names.add(name)
        if "wrench" not in s:
            raise ConfigError(f"[{sec}] wrench: missing; 6 numbers (fx, fy, fz in N, tx, ty, tz in N·m), fruit frame")
        w = _list(sec, "wrench", s["wrench"], 6)
        g = s.get("include_gravity", False)
        if not isinstance(g, bool):
            raise ConfigError(f"[{sec}] include_gravity = {g!r}: must be true or false")
        stages.append(Stage(name, tuple(w), g))

    ob = data.get("objective", {})
    _check_keys("objective", ob, {"weights"})
    weights = tuple(_list("objective", "weights", ob.get("weights", [1.0] * k), k, lo=0, lo_open=True))

    sv = data.get("solver", {})
    _check_keys("solver", sv, set(Solver.__dataclass_fields__))
    d = Solver()
    algorithm = sv.get("algorithm", d.algorithm)
    if algorithm not in ("nsga2", "ade"):
        raise ConfigError(f"[solver] algorithm = {algorithm!r}: allowed 'nsga2', 'ade'")
    select = sv.get("select", d.select)
    if select not in ("min_psi", "knee", "min_phi"):
        raise ConfigError(f"[solver] select = {select!r}: allowed 'min_psi', 'knee', 'min_phi'")
    formulation = sv.get("formulation", d.formulation)
    if formulation not in ("nullspace", "penalty"):
        raise ConfigError(f"[solver] formulation = {formulation!r}: allowed 'nullspace', 'penalty'")
    if not isinstance(sv.get("refine", True), bool):
        raise ConfigError(f"[solver] refine = {sv['refine']!r}: must be true or false")
    certificate = sv.get("certificate", "auto")
    if isinstance(certificate, bool):
        certificate = "auto" if certificate else "off"
    if certificate not in CERTIFICATES:
        raise ConfigError(f"[solver] certificate = {sv['certificate']!r}: allowed 'auto' (the default), 'jax', "
                          "'clarabel', 'off', true (= 'auto') or false (= 'off')")
    layout_search = sv.get("layout_search", d.layout_search)
    if layout_search not in LAYOUT_SEARCHES:
        raise ConfigError(f"[solver] layout_search = {layout_search!r}: allowed 'joint', 'bilevel'")
    if layout_search == "bilevel" and not search:
        raise ConfigError("[solver] layout_search = 'bilevel': needs [contacts] search = true (a fixed layout's "
                          "forces are the convex optimum already)")
    selection = sv.get("selection", d.selection)
    if selection not in SELECTIONS:
        raise ConfigError(f"[solver] selection = {selection!r}: allowed 'auto' (the kernel on an NVIDIA GPU), 'xla'")
    solver = Solver(
        algorithm=algorithm,
        population=number("solver", "population", sv.get("population", d.population), lo=8, hi=100000, integer=True),
        generations=number("solver", "generations", sv.get("generations", d.generations), lo=1, hi=10**6, integer=True),
        crossover_prob=number("solver", "crossover_prob", sv.get("crossover_prob", d.crossover_prob), lo=0, hi=1),
        mutation_prob=number("solver", "mutation_prob", sv.get("mutation_prob", d.mutation_prob), lo=0, hi=1),
        seed=number("solver", "seed", sv.get("seed", d.seed), lo=0, hi=2**31 - 1, integer=True),
        select=select, formulation=formulation,
        certificate=certificate, refine=sv.get("refine", True), layout_search=layout_search,
        selection=selection,
    )

    hand = None
    if "hand" in data:
        hd = data["hand"]
        _check_keys("hand", hd, {"model", "fingers", "position", "rpy_deg", "parameters"})
        if "model" not in hd or not isinstance(hd["model"], str):
            raise ConfigError("[hand] model: missing; a shipped hand ('rh56dfx', 'seed_three_finger') or a TOML path")
        fingers = hd.get("fingers")
        if not isinstance(fingers, list) or len(fingers) != k or not all(isinstance(f, str) for f in fingers):
            raise ConfigError(f"[hand] fingers = {fingers!r}: must list {k} finger names, one per contact")
        if len(set(fingers)) != k:
            raise ConfigError(f"[hand] fingers = {fingers!r}: a finger can hold only one contact")
        if search:
            raise ConfigError("[hand] with [contacts] search = true: actuator limits need a fixed layout "
                              "(IK per candidate layout is not supported); give lat_deg/lon_deg")
        params = hd.get("parameters", {})
        _check_keys("hand.parameters", params, set(params))
        hand = HandConfig(
            model=hd["model"], fingers=tuple(fingers),
            position=tuple(_list("hand", "position", hd.get("position", [0.0, 0.0, 0.0]), 3, unit="m")),
            rpy_deg=tuple(_list("hand", "rpy_deg", hd.get("rpy_deg", [0.0, 0.0, 0.0]), 3, unit="deg")),
            parameters=tuple(sorted((n, number("hand.parameters", n, v)) for n, v in params.items())),
        )
    robust = parse_robust(data["robust"], k, solver.seed, search, fruit.grasp_limit) if "robust" in data else None
    return Config(fruit, contacts, tuple(stages), weights, solver, hand, robust, source=data)


ROBUST_KEYS = {"friction_rel_error", "placement_error_mm", "wrench_margin", "force_headroom", "samples", "confidence",
               "pad_radius", "seed", "closing_speed", "load_headroom"}


def parse_robust(rb: dict, k: int, seed: int, search: bool, grasp_limit: float = 7.5):
    """The ``[robust]`` section as a :class:`~jaxgrasp.model.uncertainty.RobustSpec` (docs/config.md).

    ``force_headroom`` defaults to what ``closing_speed`` (default 25) needs at ``grasp_limit``: the
    overshoot of the closing hand and its sensor's drift (:func:`jaxgrasp_hand.closing.headroom`)."""
    try:
        from jaxgrasp_hand import closing
    except ImportError:
        raise ConfigError("[robust]: needs the hand's closing model, jaxgrasp_hand.closing: pip install ./hardware") from None

    from ..model.uncertainty import DEFAULT_CONFIDENCE, DEFAULT_EPSILON, RobustSpec, default_samples

    _check_keys("robust", rb, ROBUST_KEYS)
    delta = number("robust", "friction_rel_error", rb.get("friction_rel_error", 0.0), lo=0, hi=0.9)
    sigma = number("robust", "placement_error_mm", rb.get("placement_error_mm", 0.0), lo=0, hi=20, unit="mm")
    margin = _list("robust", "wrench_margin", rb.get("wrench_margin", [0.0] * 6), 6, lo=0)
    speed = number("robust", "closing_speed", rb.get("closing_speed", 25), lo=1, hi=1000, integer=True)
    head = number("robust", "force_headroom", rb.get("force_headroom", closing.headroom(speed, grasp_limit)), lo=0,
                  hi=0.9)
    conf = number("robust", "confidence", rb.get("confidence", DEFAULT_CONFIDENCE), lo=0.5, hi=1 - 1e-9)
    if "samples" in rb:
        n = number("robust", "samples", rb["samples"], lo=0, hi=100000, integer=True)
    else:
        n = default_samples(k, DEFAULT_EPSILON, conf) if sigma > 0 else 0
    if sigma > 0 and n < k:
        raise ConfigError(f"[robust] samples = {n}: placement_error_mm > 0 needs at least {k} samples (one per "
                          f"normal force); the default, {default_samples(k, DEFAULT_EPSILON, conf)}, guarantees a "
                          f"violation probability ≤ {DEFAULT_EPSILON} at confidence {conf}")
    pad = number("robust", "pad_radius", rb.get("pad_radius", 0.005), lo=0, hi=0.05, unit="m")
    sd = number("robust", "seed", rb.get("seed", seed), lo=0, hi=2**31 - 1, integer=True)
    load = rb.get("load_headroom", True)
    if not isinstance(load, bool):
        raise ConfigError(f"[robust] load_headroom = {load!r}: must be true or false")
    return RobustSpec(delta, sigma * 1e-3, tuple(margin), head, n if sigma > 0 else 0, conf, pad, sd, speed, load)


def _check_distinct(lat, lon):
    from math import cos, radians, sin

    def n(a, b):
        a, b = radians(a), radians(b)
        return (cos(a) * cos(b), cos(a) * sin(b), sin(a))

    normals = [n(a, b) for a, b in zip(lat, lon)]
    for i in range(len(normals)):
        for j in range(i):
            d = sum((x - y) ** 2 for x, y in zip(normals[i], normals[j])) ** 0.5
            if d < 1e-6:
                raise ConfigError(f"[contacts] contacts {j + 1} and {i + 1} coincide "
                                  f"(lat {lat[j]}/{lat[i]}, lon {lon[j]}/{lon[i]} deg): contacts must be distinct")


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML config file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r}: not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {str(path)!r}: not valid TOML ({e})") from None
    return parse_config(data, base=path.parent)


# ------------------------------------------------------------------ [sweep]

FRUIT_KEYS = ("radius", "mass", "friction", "grasp_limit", "manipulation_limit", "min_normal")
GRID_KEYS = FRUIT_KEYS + ("aspect_ratio", "wrench_scale", "lat_offset_deg", "lon_offset_deg")
SWEEP_KEYS = set(GRID_KEYS) | {"mode", "samples", "chunk", "seed", "density", "confirm_large"}
MAX_ROWS = 10**6  # more rows than this need [sweep] confirm_large = true
RANGES = {"radius": (0, MAX_RADIUS_M, True), "mass": (0, None, True), "friction": (0, 10.0, True),
          "grasp_limit": (0, None, True), "manipulation_limit": (0, None, True), "min_normal": (0, None, False),
          "aspect_ratio": (0.25, 4.0, False), "wrench_scale": (None, None, False), "lat_offset_deg": (-90, 90, False), "lon_offset_deg": (-360, 360, False)}


def _values(key, spec):
    lo, hi, lo_open = RANGES[key]
    kw = dict(lo=lo, hi=hi, lo_open=lo_open)
    if isinstance(spec, list):
        if not spec:
            raise ConfigError(f"[sweep] {key}: empty list")
        return [number("sweep", f"{key}[{i}]", v, **kw) for i, v in enumerate(spec)]
    if isinstance(spec, dict) and set(spec) == {"start", "stop", "num"}:
        n = number("sweep", f"{key}.num", spec["num"], lo=1, hi=10**7, integer=True)
        a = number("sweep", f"{key}.start", spec["start"], **kw)
        b = number("sweep", f"{key}.stop", spec["stop"], **kw)
        if a > b:
            raise ConfigError(f"[sweep] {key}: start = {a} must be <= stop = {b}")
        return list(np.linspace(a, b, n))
    raise ConfigError(f"[sweep] {key} = {spec!r}: a grid value is a list or {{start, stop, num}}")


def expand_sweep(cfg: Config) -> list[dict]:
    """The ``[sweep]`` section as one dict of ``[fruit]`` (and layout, wrench-scale) overrides per
    scenario, in a fixed order: a grid's cartesian product, or ``mode = "random"`` samples."""
    sw = cfg.source.get("sweep")
    if not isinstance(sw, dict):
        raise ConfigError("[sweep]: missing; `jaxgrasp sweep` needs a [sweep] section (see docs/config.md)")
    for key in sw:
        if key not in SWEEP_KEYS:
            raise ConfigError(f"[sweep] {key}: unknown key; allowed: {', '.join(sorted(SWEEP_KEYS))}")
    if "aspect_ratio" in sw and cfg.fruit.shape != "ellipsoid":
        raise ConfigError(f"[sweep] aspect_ratio: needs [fruit] shape = 'ellipsoid' (shape = {cfg.fruit.shape!r})")
    if cfg.contacts.search and ("lat_offset_deg" in sw or "lon_offset_deg" in sw):
        raise ConfigError("[sweep] lat_offset_deg/lon_offset_deg: need a fixed layout (contacts.search = false)")
    mode = sw.get("mode", "grid")
    keys = [k for k in GRID_KEYS if k in sw]
    confirm = sw.get("confirm_large", False)
    if not isinstance(confirm, bool):
        raise ConfigError(f"[sweep] confirm_large = {confirm!r}: must be true or false")
    if mode == "grid":
        grids = [_values(k, sw[k]) for k in keys]
        rows = math.prod(len(g) for g in grids) * len(cfg.stages)
        if rows > MAX_ROWS and not confirm:
            raise ConfigError(f"[sweep] the grid has {rows:,} rows (scenarios × stages), above {MAX_ROWS:,}: "
                              f"set confirm_large = true to run it")
        combos = [dict(zip(keys, c)) for c in itertools.product(*grids)] if keys else [{}]
    elif mode == "random":
        n = number("sweep", "samples", sw.get("samples", 0), lo=1, hi=10**9, integer=True)
        if n * len(cfg.stages) > MAX_ROWS and not confirm:
            raise ConfigError(f"[sweep] samples = {n:,} gives {n * len(cfg.stages):,} rows, above {MAX_ROWS:,}: "
                              f"set confirm_large = true to run it")
        rng = np.random.default_rng(number("sweep", "seed", sw.get("seed", cfg.solver.seed), lo=0, integer=True))
        cols = {}
        for k in keys:
            r = sw[k]
            if not (isinstance(r, dict) and set(r) == {"low", "high"}):
                raise ConfigError(f"[sweep] {k} = {r!r}: in random mode each key is {{low, high}}")
            lo, hi = (number("sweep", f"{k}.{b}", r[b], lo=RANGES[k][0], hi=RANGES[k][1], lo_open=RANGES[k][2])
                      for b in ("low", "high"))
            if not lo <= hi:
                raise ConfigError(f"[sweep] {k}: low = {lo} must be <= high = {hi}")
            cols[k] = rng.uniform(lo, hi, n)
        combos = [{k: float(cols[k][i]) for k in keys} for i in range(n)]
    else:
        raise ConfigError(f"[sweep] mode = {mode!r}: allowed 'grid', 'random'")
    if "density" in sw:
        rho = number("sweep", "density", sw["density"], lo=0, lo_open=True, unit="kg/m³")
        if "mass" in sw:
            raise ConfigError("[sweep] density and mass: give one (density sets the mass from the radius)")
        for c in combos:
            r = c.get("radius", cfg.fruit.radius)
            c["mass"] = rho * 4.0 / 3.0 * math.pi * r**3
    for c in combos:
        fmin = c.get("min_normal", cfg.fruit.min_normal)
        if fmin > c.get("grasp_limit", cfg.fruit.grasp_limit):
            raise ConfigError(f"[sweep] a scenario has min_normal = {fmin} above its grasp_limit")
    return combos
