"""Fruit that are not spheres (SPEC §12): ellipsoids through the model, the solvers, the certificate
and the MJX validation, against references that do not use the library's geometry."""

import csv
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp.model import problem as P
from jaxgrasp.model.contact import ellipsoid_contacts
from jaxgrasp.pipeline.config import ConfigError, parse_config
from jaxgrasp.sim.scene import SimOptions

FRUIT = """[fruit]
shape = "ellipsoid"
semi_axes = [0.045, 0.04, 0.032]
mass = 0.15
friction = 0.6
grasp_limit = 7.5
manipulation_limit = 3.5
[contacts]
count = 3
lat_deg = [10.0, -15.0, 5.0]
lon_deg = [0.0, 120.0, 240.0]
"""


def reference_grasp(semi_axes, lat, lon):
    """The ellipsoid's grasp matrix written out from SPEC §12 in NumPy, point by point."""
    ax = np.asarray(semi_axes, float)
    blocks = []
    for la, lo in zip(lat, lon):
        d = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
        p = d / np.sqrt(np.sum((d / ax) ** 2))
        n = p / ax**2
        n /= np.linalg.norm(n)
        east = np.array([-np.sin(lo), np.cos(lo), 0.0])
        x = east - (east @ n) * n
        x /= np.linalg.norm(x)
        z = -n
        R = np.stack([x, np.cross(z, x), z], 1)
        px = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
        blocks.append(np.vstack([R, px @ R]))
    return np.hstack(blocks)


def reference_optimum(G, w, mu, fg, fm, fmin=0.0):
    """min Σ f_z² over G f = w, ‖f_t‖ ≤ μ f_z, ‖f_t‖ ≤ f_m, f_min ≤ f_z ≤ f_g (cvxpy, Clarabel)."""
    import cvxpy as cp

    k = G.shape[1] // 3
    f = cp.Variable((k, 3))
    cons = [G @ cp.reshape(f, (3 * k,), order="C") == w, f[:, 2] <= fg, f[:, 2] >= fmin]
    for i in range(k):
        cons += [cp.norm(f[i, :2]) <= mu * f[i, 2], cp.norm(f[i, :2]) <= fm]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(f[:, 2])), cons)
    prob.solve(solver=cp.CLARABEL)
    return prob.status, prob.value


def run_sweep_cli(config_text, d):
    """``jaxgrasp sweep`` of ``config_text``, its entry point called in this process; the run's folder."""
    from entry import call

    from jaxgrasp.cli import main

    (d / "c.toml").write_text(config_text)
    r = call(main, ["sweep", str(d / "c.toml"), "--out", str(d / "run"), "--quiet"])
    assert r.returncode == 0, r.stderr
    return d / "run"


def row_layout(r):
    """A forces.csv row's contact coordinates (rad) and stage wrench."""
    lat = np.radians([float(r[f"lat_deg_{i}"]) for i in (1, 2, 3)])
    lon = np.radians([float(r[f"lon_deg_{i}"]) for i in (1, 2, 3)])
    return lat, lon, np.array([float(r[c]) for c in ("wx", "wy", "wz", "tx", "ty", "tz")])


def holds_then_drops(run, tmp_path):
    """MJX validation of a run's plans: every row held at its forces, none at 30 % of them."""
    from test_validate import scaled_copy

    from jaxgrasp.sim.validate import run_validate

    ok = run_validate(run, log=lambda *a: None)
    assert ok["held"] == 2 and ok["mean_abs_fz_error_N"] < 0.05, ok["failed"]
    scaled_copy(run, tmp_path / "low", 0.3)
    low = run_validate(tmp_path / "low", log=lambda *a: None)
    assert low["held"] == 0 and all("slip" in f["failure"] for f in low["failed"])


def test_ellipsoid_surface_points_normals_and_frames(x64):
    rng = np.random.default_rng(3)
    ax = rng.uniform(0.02, 0.06, 3)
    lat, lon = rng.uniform(-1.4, 1.4, 16), rng.uniform(-np.pi, np.pi, 16)
    p, R = (np.asarray(a) for a in ellipsoid_contacts(jnp.asarray(ax), jnp.asarray(lat), jnp.asarray(lon)))
    assert np.allclose(np.sum((p / ax) ** 2, -1), 1.0, atol=1e-12)  # on the surface
    d = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], -1)
    assert np.allclose(np.cross(p, d), 0.0, atol=1e-15) and np.all(np.sum(p * d, -1) > 0)  # on the ray
    assert np.allclose(np.einsum("kji,kjl->kil", R, R), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(R), 1.0)
    # z = −n: perpendicular to the surface (finite-difference tangents of the ray map)
    h = 1e-6
    for dl, dm in ((h, 0.0), (0.0, h)):
        q = np.asarray(ellipsoid_contacts(jnp.asarray(ax), jnp.asarray(lat + dl), jnp.asarray(lon + dm))[0])
        assert np.max(np.abs(np.sum((q - p) / h * R[..., 2], -1))) < 1e-7
    G = np.asarray(P.fruit_layout(P.make_scenario(radius=1.0, mass=0.1, friction=0.5, grasp_limit=5,
                                                  manipulation_limit=3, wrench=np.zeros(6), lat=lat[:3], lon=lon[:3],
                                                  axis_scale=ax), lat[:3], lon[:3], "ellipsoid")[2])
    assert np.allclose(G, reference_grasp(ax, lat[:3], lon[:3]), atol=1e-14)


def test_a_sphere_given_as_an_ellipsoid_has_the_spheres_optimum(x64):
    """Ψ* at the main job's layout on spheres and on ellipsoids a = b = c, each through the library."""
    from jaxgrasp.solvers.certificate import certify

    lat, lon = np.zeros(3), np.radians([0.0, 120.0, 240.0])
    worst = 0.0
    for r in (0.026, 0.031, 0.05, 0.08):
        for w in ([0, -3, -5.2, 0, -0.1, -0.17], [0, 0, 0.9, 0, 0, 0]):
            sc = P.make_scenario(radius=r, mass=0.1, friction=0.51, grasp_limit=7.5, manipulation_limit=3.5,
                                 wrench=w, lat=lat, lon=lon)
            out = []
            for shape in ("sphere", "ellipsoid"):
                G = np.asarray(P.fruit_layout(sc, sc.lat, sc.lon, shape)[2])
                out.append(certify(G, np.asarray(w, float), 0.51, 7.5, 3.5, 0.0, diagnose=False))
            assert out[0].status == out[1].status
            if out[0].status == "optimal":
                worst = max(worst, abs(out[1].psi_star - out[0].psi_star) / out[0].psi_star)
    assert worst < 1e-9


def test_config_shapes_and_their_errors():
    stage = '[[stages]]\nname = "hold"\nwrench = [0, 0, 0, 0, 0, 0]\n'
    cfg = parse_config(__import__("tomllib").loads(FRUIT + '[[stages]]\nname = "hold"\nwrench = [0, 0, 0, 0, 0, 0]\n'))
    assert cfg.fruit.shape == "ellipsoid"
    assert cfg.fruit.radius == pytest.approx((0.045 * 0.04 * 0.032) ** (1 / 3))
    assert np.allclose(cfg.fruit.semi_axes, (0.045, 0.04, 0.032)) and np.prod(cfg.fruit.axis_scale) == pytest.approx(1)
    dense = parse_config(__import__("tomllib").loads(FRUIT.replace("mass = 0.15", "density = 900.0") + stage))
    assert dense.fruit.mass == pytest.approx(900.0 * 4 / 3 * np.pi * 0.045 * 0.04 * 0.032)
    bad = [
        (FRUIT.replace('"ellipsoid"', '"cube"'), r"\[fruit\] shape = 'cube': allowed 'sphere', 'ellipsoid'"),
        (FRUIT.replace("semi_axes = [0.045, 0.04, 0.032]", "semi_axes = [0.04, 0.04]"), r"semi_axes = .*three lengths"),
        (FRUIT.replace("semi_axes = [0.045, 0.04, 0.032]", "radius = 0.04"), r"\[fruit\] semi_axes: missing"),
        (FRUIT.replace("mass = 0.15", "mass = 0.15\nradius = 0.04"), r"\[fruit\] radius: not a key of shape"),
        (FRUIT.replace("0.032]", "-0.032]"), r"semi_axes\[2\]"),
        (FRUIT.replace("mass = 0.15", "mass = 0.15\ndensity = 900.0"), r"\[fruit\] mass or density: give one"),
        (FRUIT.replace('shape = "ellipsoid"\nsemi_axes = [0.045, 0.04, 0.032]', "radius = 0.04") + stage
         + "[sweep]\naspect_ratio = [0.7, 1.4]\n", r"aspect_ratio: needs \[fruit\] shape = 'ellipsoid'"),
    ]
    import tomllib

    from jaxgrasp.pipeline.config import expand_sweep

    for text, msg in bad:
        with pytest.raises(ConfigError, match=msg):
            c = parse_config(tomllib.loads(text if "[[stages]]" in text else text + stage))
            expand_sweep(c)


@pytest.fixture(scope="module")
def ellipsoid_sweep(tmp_path_factory):
    """A random sweep over size, aspect ratio and friction of an ellipsoid fruit (one compiled chunk)."""
    return run_sweep_cli(FRUIT + """[[stages]]
name = "pull"
wrench = [0.3, -1.0, -1.5, 0, 0.01, -0.02]
include_gravity = true
[solver]
population = 48
generations = 150
certificate = "off"
[sweep]
mode = "random"
samples = 12
seed = 5
radius = {low = 0.025, high = 0.05}
aspect_ratio = {low = 0.7, high = 1.4}
friction = {low = 0.5, high = 0.9}
""", tmp_path_factory.mktemp("ellipsoids"))


def test_random_ellipsoids_are_solved_to_the_independent_convex_optimum(ellipsoid_sweep):
    """Every feasible row within 0.5 % of the optimum at its layout, computed from the row's own
    semi-axes and contact coordinates by :func:`reference_grasp` and cvxpy."""
    rows = list(csv.DictReader(open(ellipsoid_sweep / "forces.csv")))
    shapes = {round(float(r["semi_axis_c"]) / float(r["semi_axis_a"]), 3) for r in rows}
    assert len(shapes) == len(rows)  # every row another aspect ratio
    feasible = 0
    for r in rows:
        ax = [float(r[c]) for c in ("semi_axis_a", "semi_axis_b", "semi_axis_c")]
        assert float(r["radius"]) ** 3 == pytest.approx(np.prod(ax), rel=1e-5)  # the volume kept
        lat, lon, w = row_layout(r)
        status, opt = reference_optimum(reference_grasp(ax, lat, lon), w, float(r["friction"]), 7.5, 3.5)
        if r["status"] == "feasible":
            feasible += 1
            assert status == "optimal" and float(r["psi"]) <= opt * 1.005 + 1e-9, (r["psi"], opt)
            assert float(r["psi"]) >= opt * (1 - 1e-4)  # and not below it: the plan is feasible
    assert feasible >= len(rows) // 2


def test_an_ellipsoids_table_carries_its_shape_to_the_driver(ellipsoid_sweep, tmp_path):
    from jaxgrasp.pipeline.export import export_table

    table = export_table(ellipsoid_sweep, tmp_path / "t.json", allow_unvalidated=True, allow_non_robust=True)
    rows = list(csv.DictReader(open(ellipsoid_sweep / "forces.csv")))
    assert table["shape"] == "ellipsoid"
    for t, r in zip(table["rows"], rows):
        assert t["aspect_ratio"] == pytest.approx(float(r["semi_axis_c"]) / float(r["semi_axis_a"]), rel=1e-6)
        assert t["equatorial_ratio"] == pytest.approx(1.0, rel=1e-6)  # the sweep's spheroids: a = b
    from jaxgrasp_hand.table import ForceTable

    feasible = next(r for r in table["rows"] if r["status"] == "feasible")
    # a random sweep: every row its own size, shape and friction, each a key the driver requires
    assert table["keys"] == ["radius", "friction", "aspect_ratio"] and table["shape"] == "ellipsoid"
    sel = ForceTable.load(tmp_path / "t.json").select(feasible["radius"], "pull", aspect_ratio=feasible["aspect_ratio"],
                                                      friction=feasible["friction"], allow_unvalidated=True,
                                                      allow_non_robust=True)
    assert list(sel.forces.values()) == pytest.approx(feasible["normal_force_N"])


def test_an_ellipsoids_robust_plan_holds_in_mjx_and_the_same_at_30_percent_drops(tmp_path):

    from jaxgrasp.cli import main

    (tmp_path / "c.toml").write_text(FRUIT + """[[stages]]
name = "carry"
wrench = [0, 0, 0, 0, 0, 0]
include_gravity = true
[[stages]]
name = "pull"
wrench = [0, -1.0, -1.5, 0, 0, -0.02]
[robust]
friction_rel_error = 0.2
force_headroom = 0.05
[solver]
population = 40
generations = 60
""")
    assert main(["solve", str(tmp_path / "c.toml"), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    table = list(csv.DictReader(open(tmp_path / "run" / "forces.csv")))
    assert [r["status"] for r in table] == ["feasible", "feasible"]
    assert [float(table[0][c]) for c in ("semi_axis_a", "semi_axis_b", "semi_axis_c")] == [0.045, 0.04, 0.032]
    holds_then_drops(tmp_path / "run", tmp_path)


def test_the_ellipsoid_scene_is_the_fruits_shape():
    import mujoco

    from jaxgrasp.sim.scene import scene_xml

    ax = np.array([0.045, 0.04, 0.032])
    lat, lon = np.radians([10.0, -15.0, 5.0]), np.radians([0.0, 120.0, 240.0])
    G = reference_grasp(ax, lat, lon)
    n = -np.stack([G[:3, 3 * i + 2] for i in range(3)])
    d = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], -1)
    pts = d / np.linalg.norm(d / ax, axis=-1, keepdims=True)
    m = mujoco.MjModel.from_xml_string(scene_xml(0.039, 0.15, 0.6, n, semi_axes=ax, points=pts))
    assert m.geom_type[0] == mujoco.mjtGeom.mjGEOM_ELLIPSOID and np.allclose(m.geom_size[0], ax)
    dx = mujoco.MjData(m)
    mujoco.mj_forward(m, dx)
    for i in range(3):  # each pad touches the fruit at its planned point, its slide along the normal
        assert np.allclose(dx.xpos[2 + i], pts[i] + 0.005 * n[i], atol=1e-9)
        assert np.allclose(m.jnt_axis[1 + i], -n[i], atol=1e-9)
    inertia = 0.2 * 0.15 * (np.sum(ax**2) - ax**2)
    assert np.allclose(m.body_inertia[1], inertia, rtol=1e-6)


# ------------------------------------------------------------------ meshes

PEAR = Path(__file__).resolve().parents[1] / "experiments" / "pear_mesh.toml"


def reference_mesh_grasp(path, scale, radius, lat, lon):
    """A mesh fruit's grasp matrix from trimesh's own centroid, volume, face planes, barycentric
    coordinates and vertex normals: the ray from the centroid cut with each face's plane, the face
    whose triangle holds the cut kept (SPEC §12)."""
    import trimesh

    m = trimesh.load(path, force="mesh")
    m.apply_scale(scale)
    m.apply_translation(-m.center_mass)
    m.apply_scale(radius / (3 * m.volume / (4 * np.pi)) ** (1 / 3))
    tris, fn = m.triangles, m.face_normals
    blocks = []
    for la, lo in zip(lat, lon):
        d = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
        t = np.sum(tris[:, 0] * fn, 1) / np.where(np.abs(fn @ d) > 1e-12, fn @ d, np.nan)
        cut = t[:, None] * d
        bary = trimesh.triangles.points_to_barycentric(tris, cut)
        inside = np.where(t > 0, np.min(bary, 1), -np.inf)
        j = int(np.nanargmax(inside))
        p, face, bary = cut[j], m.faces[j], bary[j]
        n = bary @ m.vertex_normals[face]
        n /= np.linalg.norm(n)
        east = np.array([-np.sin(lo), np.cos(lo), 0.0])
        x = east - (east @ n) * n
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(-n, x), -n], 1)
        px = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
        blocks.append(np.vstack([R, px @ R]))
    return np.hstack(blocks)


def test_meshes_that_are_no_fruit_surface_are_refused(tmp_path):
    import tomllib

    import trimesh

    from jaxgrasp.model.mesh import MeshError, load_mesh

    box = trimesh.creation.box((0.04, 0.04, 0.04))
    trimesh.Trimesh(box.vertices, box.faces[:-2]).export(tmp_path / "open.stl")  # two triangles missing
    with pytest.raises(MeshError, match="not closed"):
        load_mesh(tmp_path / "open.stl")
    # closed, but a ring: rays from its centroid (in the hole) meet the surface twice
    trimesh.creation.torus(0.03, 0.01).export(tmp_path / "ring.stl")
    with pytest.raises(MeshError, match="not star-shaped"):
        load_mesh(tmp_path / "ring.stl")
    # two nested shells: each closed and star-shaped about the centroid, together no fruit surface
    outer, inner = trimesh.creation.icosphere(2, 0.04), trimesh.creation.icosphere(2, 0.03)
    inner.invert()
    trimesh.util.concatenate([outer, inner]).export(tmp_path / "nested.stl")
    with pytest.raises(MeshError, match="2 separate shells"):
        load_mesh(tmp_path / "nested.stl")
    trimesh.creation.icosphere(6, 0.04).export(tmp_path / "fine.stl")  # 81,920 faces
    with pytest.raises(MeshError, match="81,920 faces, above the 50,000"):
        load_mesh(tmp_path / "fine.stl")
    (tmp_path / "x.stl").write_text("solid nothing\nendsolid nothing\n")
    with pytest.raises(MeshError):
        load_mesh(tmp_path / "x.stl")
    text = PEAR.read_text().replace('mesh = "meshes/pear.stl"', f'mesh = "{tmp_path / "open.stl"}"')
    with pytest.raises(ConfigError, match=r"\[fruit\] mesh: .*not closed"):
        parse_config(tomllib.loads(text))
    with pytest.raises(ConfigError, match=r"\[fruit\] mesh: .*no such file"):
        parse_config(tomllib.loads(PEAR.read_text()))  # relative to the working directory without the file's folder


def test_a_fine_mesh_of_a_sphere_has_the_spheres_optimum_to_its_discretisation(tmp_path, x64):
    """Icospheres of 1,280 / 5,120 / 20,480 faces give 1.9e-3 / 3.0e-4 / 7.3e-5 (measured): O(h²)."""
    import trimesh

    from jaxgrasp.model.mesh import load_mesh
    from jaxgrasp.solvers.certificate import certify

    trimesh.creation.icosphere(subdivisions=4, radius=1.0).export(tmp_path / "ball.stl")
    mesh = load_mesh(tmp_path / "ball.stl")
    lat, lon = np.zeros(3), np.radians([0.0, 120.0, 240.0])
    worst = 0.0
    for r in (0.026, 0.031, 0.05, 0.08):
        for w in ([0, -3, -5.2, 0, -0.1, -0.17], [0, 0, 0.9, 0, 0, 0]):
            sc = P.make_scenario(radius=r, mass=0.1, friction=0.51, grasp_limit=7.5, manipulation_limit=3.5,
                                 wrench=w, lat=lat, lon=lon)
            ref, got = (certify(np.asarray(P.fruit_layout(sc, sc.lat, sc.lon, shape)[2]), np.asarray(w, float), 0.51,
                                7.5, 3.5, 0.0, diagnose=False) for shape in ("sphere", mesh))
            assert ref.status == got.status
            if ref.status == "optimal":
                worst = max(worst, abs(got.psi_star - ref.psi_star) / ref.psi_star)
    assert 1e-5 < worst < 5e-4


def test_the_pears_plans_are_the_convex_optimum_and_hold_in_mjx_and_drop_at_30_percent(tmp_path):
    """experiments/pear_mesh.toml end to end: its robust plans, their Ψ* against an optimum computed
    from trimesh's own geometry, MJX validation of them and of the same at 30 %."""
    from jaxgrasp.cli import main

    cfg = tmp_path / "pear.toml"
    cfg.write_text(PEAR.read_text().replace('"meshes/pear.stl"', f'"{PEAR.parent / "meshes" / "pear.stl"}"')
                   .replace("generations = 400", "generations = 150"))
    assert main(["solve", str(cfg), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    table = list(csv.DictReader(open(tmp_path / "run" / "forces.csv")))
    assert [r["status"] for r in table] == ["feasible", "feasible"]
    for r in table:  # the certificate's Ψ* is the optimum at this layout, computed without jaxgrasp's geometry
        lat, lon, w = row_layout(r)
        G = reference_mesh_grasp(PEAR.parent / "meshes" / "pear.stl", 0.001, float(r["radius"]), lat, lon)
        status, opt = reference_optimum(G, w, 0.5, 8.0, 3.5, 0.5)
        assert status == "optimal" and float(r["psi_star"]) == pytest.approx(opt, rel=1e-4)
    holds_then_drops(tmp_path / "run", tmp_path)


def test_pears_of_every_size_and_friction_are_solved_to_the_independent_convex_optimum(tmp_path):
    """A random sweep of the shipped pear (size and friction): every feasible row's Ψ within 0.5 % of
    the optimum at its layout from :func:`reference_mesh_grasp` and cvxpy."""
    text = PEAR.read_text().replace('"meshes/pear.stl"', f'"{PEAR.parent / "meshes" / "pear.stl"}"')
    text = text[:text.index("[robust]")] + """[solver]
population = 48
generations = 200
certificate = "off"
[sweep]
mode = "random"
samples = 6
seed = 2
radius = {low = 0.028, high = 0.042}
friction = {low = 0.4, high = 0.8}
density = 1000.0
"""
    rows = list(csv.DictReader(open(run_sweep_cli(text, tmp_path) / "forces.csv")))
    feasible = 0
    for r in rows:
        lat, lon, w = row_layout(r)
        G = reference_mesh_grasp(PEAR.parent / "meshes" / "pear.stl", 0.001, float(r["radius"]), lat, lon)
        status, opt = reference_optimum(G, w, float(r["friction"]), 8.0, 3.5, 0.5)
        if r["status"] == "feasible":
            feasible += 1
            assert status == "optimal" and opt * (1 - 1e-4) <= float(r["psi"]) <= opt * 1.005 + 1e-9, (r["psi"], opt)
    assert feasible >= len(rows) // 2


def test_a_searched_population_on_an_ellipsoid_is_evaluated_as_each_individual_alone(x64):
    """The batched path (contacts of the whole population at once, the squeeze forces between three
    contacts as the null space) against :func:`evaluate` one individual at a time."""
    from jaxgrasp.model.grasp import grasp_matrix, internal_forces

    rng = np.random.default_rng(0)
    lat, lon = jnp.asarray(rng.uniform(-0.6, 0.6, (5, 3))), jnp.asarray(rng.uniform(-3, 3, (5, 3)))
    p, R = ellipsoid_contacts(jnp.array([0.04, 0.03, 0.025]), lat, lon)
    span = internal_forces(p, R)
    assert np.abs(np.asarray(jnp.einsum("nij,njk->nik", grasp_matrix(p, R), span))).max() < 1e-15
    assert all(np.linalg.matrix_rank(np.asarray(s)) == 3 for s in span)
    sc = P.make_scenario(radius=0.033, mass=0.1, friction=0.6, grasp_limit=7.5, manipulation_limit=3.5,
                         wrench=[0.2, -1, 1.5, 0, 0.01, -0.02], lat=np.zeros(3), lon=np.zeros(3),
                         lat_bounds=(-0.7, 0.7), lon_bounds=(-3.14, 3.14), min_separation=0.5,
                         axis_scale=[1.2, 1.0, 1 / 1.2])
    spec = P.Spec(num_contacts=3, search_layout=True, shape="ellipsoid")
    lo, hi = P.bounds(sc, spec)
    X = jnp.asarray(rng.uniform(np.asarray(lo), np.asarray(hi), (16, lo.shape[0])))
    a = P.evaluate_population(X, sc, None, spec)
    b = jax.vmap(lambda x: P.evaluate(x, sc, None, spec))(X)
    assert np.allclose(a.force_contact, b.force_contact, atol=1e-12) and np.allclose(a.cv, b.cv, atol=1e-12)


# ------------------------------------------------------------------ placement errors, trials and the hand


def test_where_displaced_fingers_touch_a_sphere_an_ellipsoid_and_the_pear(x64):
    """Fingers closing along their planned axes on a fruit off the aim point: on a sphere (given as an
    ellipsoid) the closed form of the robust module; on an ellipsoid and on the pear, a surface point
    whose pad centre, one pad radius out along the surface normal, lies on the finger's axis."""
    import trimesh

    from jaxgrasp.model.contact import displaced_contacts
    from jaxgrasp.model.layout import surface_layout
    from jaxgrasp.model.mesh import load_mesh
    from jaxgrasp.model.uncertainty import displaced_normals

    pad, rng = 0.005, np.random.default_rng(11)
    lat, lon = np.radians([-20.0, 10.0, 35.0]), np.radians([0.0, 120.0, 250.0])
    centre = rng.normal(0.0, 0.002, (40, 3))
    d = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], -1)
    la, lo, _, ok = displaced_contacts(lambda a, b: surface_layout(0.031, np.ones(3), a, b, "ellipsoid"), lat, lon,
                                       centre, pad)
    n = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], -1)
    assert np.all(ok) and np.allclose(n, displaced_normals(d, centre, 0.031, pad), atol=1e-12)

    ax = np.array([0.045, 0.04, 0.032])
    la, lo, tips, ok = displaced_contacts(lambda a, b: surface_layout(1.0, ax, a, b, "ellipsoid"), lat, lon, centre, pad)
    u = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], -1)
    p = u / np.linalg.norm(u / ax, axis=-1, keepdims=True)  # on x²/a² + y²/b² + z²/c² = 1
    g = p / ax**2
    g /= np.linalg.norm(g, axis=-1, keepdims=True)
    p0 = d / np.linalg.norm(d / ax, axis=-1, keepdims=True)
    n0 = p0 / ax**2
    n0 /= np.linalg.norm(n0, axis=-1, keepdims=True)
    q = centre[:, None] + p + pad * g  # the pad's centre, in the frame the fingers aim in
    off_axis = (q - p0 - pad * n0) - np.sum((q - p0 - pad * n0) * n0, -1, keepdims=True) * n0
    assert np.all(ok) and np.abs(off_axis).max() < 1e-12 and np.allclose(q, tips, atol=1e-12)

    mesh = load_mesh(PEAR.parent / "meshes" / "pear.stl", 0.001)
    ref = trimesh.load(PEAR.parent / "meshes" / "pear.stl", force="mesh")
    ref.apply_scale(0.001)
    ref.apply_translation(-ref.center_mass)
    ref.apply_scale(0.035 / (3 * ref.volume / (4 * np.pi)) ** (1 / 3))
    surf = lambda a, b: surface_layout(0.035, np.ones(3), a, b, mesh)  # noqa: E731
    la, lo, tips, ok = displaced_contacts(surf, lat, lon, centre[:10], pad)
    pts, frames = surf(jnp.asarray(la), jnp.asarray(lo))
    tris, fn = ref.triangles, ref.face_normals
    for x in np.asarray(pts).reshape(-1, 3):  # on one of trimesh's triangles: in its plane, inside its edges
        plane = np.abs(np.sum((x - tris[:, 0]) * fn, 1))
        bary = trimesh.triangles.points_to_barycentric(tris, np.broadcast_to(x, (len(tris), 3)))
        assert np.min(np.where(np.min(bary, 1) > -1e-9, plane, np.inf)) < 1e-9
    assert np.all(ok)
    p0, R0 = surf(jnp.asarray(lat), jnp.asarray(lon))
    n0 = -np.asarray(R0)[..., 2]
    q = centre[:10, None] + np.asarray(pts) - pad * np.asarray(frames)[..., 2]
    rel = q - (np.asarray(p0) + pad * n0)
    assert np.abs(rel - np.sum(rel * n0, -1, keepdims=True) * n0).max() < 1e-9  # on the finger's axis


def test_a_sphere_given_as_an_ellipsoid_has_the_spheres_robust_plan_under_placement_error():
    from jaxgrasp.model.uncertainty import RobustSpec, realisations
    from jaxgrasp.solvers.robust import solve_robust

    spec = RobustSpec(friction_rel_error=0.2, placement_error=0.0015, wrench_margin=(0.2,) * 3 + (0.005,) * 3,
                      force_headroom=0.05, samples=120, seed=1)
    lat, lon, w = np.radians([-20.0, -20.0, -20.0]), np.radians([0.0, 120.0, 240.0]), np.array([0, 0, 1.1, 0, 0, 0.005])
    sphere = solve_robust(realisations(0.031, lat, lon, w, 0.6, spec), 10.0, 3.5)
    ellipsoid = solve_robust(realisations(0.031, lat, lon, w, 0.6, spec, "ellipsoid", (1.0, 1.0, 1.0)), 10.0, 3.5)
    assert sphere.status == ellipsoid.status == "optimal"
    assert ellipsoid.psi == pytest.approx(sphere.psi, rel=1e-9) and np.allclose(ellipsoid.fz, sphere.fz, atol=1e-8)
    oblate = realisations(0.031, lat, lon, w, 0.6, spec, "ellipsoid", (1.05, 1.05, 1 / 1.05**2))
    assert not np.allclose(oblate.lat[len(oblate.lat) - 120:], realisations(0.031, lat, lon, w, 0.6, spec).lat[-120:])


def _trial_config() -> str:
    """tests/test_trial.py's config on an ellipsoid of 950 kg/m³, its robust plans and its trials with
    a 1.5 mm placement error, 5 % friction error and two modes."""
    from test_trial import CONFIG

    edits = (("radius = 0.031\nmass = 0.112\n", 'shape = "ellipsoid"\nsemi_axes = [0.034, 0.033, 0.0265]\n'
              "density = 950.0\n"),
             ("friction_rel_error = 0.1\nclosing_speed = 100", "friction_rel_error = 0.1\nclosing_speed = 100\n"
              "placement_error_mm = 1.5\nsamples = 100"),
             ("radius = [0.03, 0.035]", "radius = [0.028, 0.034]"),
             ("placement_error_mm = 0.0", "placement_error_mm = 1.5"),
             ("friction_rel_error = 0.0", "friction_rel_error = 0.05"),
             ("batch = 16", 'modes = ["robust", "constant"]\nbatch = 8'))
    text = CONFIG
    for old, new in edits:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return text


def test_trial_fingers_start_touching_the_displaced_ellipsoid_and_its_robust_picks_hold(tmp_path):
    """`jaxgrasp trial` on an ellipsoid off the aim point by 1.5 mm: in every trial's scene each pad
    starts touching the fruit (MuJoCo's own collision distance), and the robust plans hold."""
    import json
    import tomllib

    import mujoco

    from jaxgrasp.cli import main
    from jaxgrasp.sim.scene import SimOptions, scene_xml
    from jaxgrasp.sim.trial import _scenes, draw, trial_options

    cfg = parse_config(tomllib.loads(_trial_config()))
    fruits = draw(cfg, trial_options(cfg))
    lat = np.zeros((3, 3))
    lon = np.tile(np.radians([0.0, 120.0, 240.0]), (3, 1))
    scenes = _scenes(cfg, fruits, lat, lon, SimOptions().pad_radius)
    for t, sc in enumerate(scenes):
        assert np.allclose(sc["semi_axes"], fruits["radius"][t] * np.array(cfg.fruit.axis_scale))
        m = mujoco.MjModel.from_xml_string(scene_xml(fruits["radius"][t], fruits["mass"][t], 0.6, sc["normals"],
                                                     centre=fruits["centre"][t], semi_axes=sc["semi_axes"],
                                                     points=sc["points"], tips=sc["tips"]))
        assert m.geom_type[0] == mujoco.mjtGeom.mjGEOM_ELLIPSOID
        m.geom_margin[:] = 1e-3  # report contacts within 1 mm, with their signed distance
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        dist = sorted(float(c.dist) for c in d.contact[:d.ncon])
        assert d.ncon == 3 and max(abs(x) for x in dist) < 2e-6, dist
    (tmp_path / "c.toml").write_text(_trial_config())
    assert main(["trial", str(tmp_path / "c.toml"), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    s = json.loads((tmp_path / "out" / "trials.json").read_text())
    assert s["modes"]["robust"]["refused"] == 0.0 and s["modes"]["robust"]["success"] == 100.0, s["failures"]
    assert s["modes"]["constant"]["success"] == 100.0


def test_the_hand_holds_its_robust_plan_on_an_ellipsoid_and_drops_it_scaled_down(tmp_path):
    """experiments/peach_hand.toml on an oblate fruit, robust to friction and a 1 mm placement error:
    the hand's scene has the ellipsoid, posed by IK to the surface's points; it holds the plans and
    drops them at 30 %."""
    import re

    import mujoco
    from test_validate import scaled_copy

    from jaxgrasp.cli import main
    from jaxgrasp.sim.validate import run_validate
    from jaxgrasp.sim.validate_hand import HandSetup

    text = (Path(__file__).parents[1] / "experiments" / "peach_hand.toml").read_text()
    text = re.sub(r"radius = 0.035[^\n]*\n", 'shape = "ellipsoid"\nsemi_axes = [0.037, 0.036, 0.032]\n', text)
    text = text.replace("population = 120", "population = 32").replace("generations = 2000", "generations = 100")
    (tmp_path / "c.toml").write_text(text + "\n[robust]\nfriction_rel_error = 0.2\nplacement_error_mm = 1.0\n"
                                            "samples = 40\n")
    run = tmp_path / "run"
    assert main(["solve", str(tmp_path / "c.toml"), "--out", str(run), "--quiet"]) == 0
    assert [r["status"] for r in csv.DictReader(open(run / "forces.csv"))] == ["feasible"] * 3
    import json

    setup = HandSetup(json.loads((run / "config.json").read_text()))
    m = mujoco.MjModel.from_xml_string(setup.xml(dict(radius=0.035, mass=0.16, friction=0.5,
                                                      semi_axes=(0.037, 0.036, 0.032)), SimOptions()))
    assert m.geom_type[setup.fruit_geom] == mujoco.mjtGeom.mjGEOM_ELLIPSOID
    ok = run_validate(run, log=lambda *a: None)
    assert ok["scene"] == "seed_three_finger" and ok["held"] == 3 and ok["mean_abs_fz_error_N"] < 0.01, ok
    scaled_copy(run, tmp_path / "low", 0.3)
    assert run_validate(tmp_path / "low", log=lambda *a: None)["held"] < 3


def test_meshes_of_several_sizes_are_simulated_in_one_batch_as_each_alone():
    """MJX models of the pear at two sizes stack (their hulls share one structure) and each row's
    outcome in the batch is its outcome alone."""
    from jaxgrasp.model.layout import surface_layout
    from jaxgrasp.model.mesh import load_mesh
    from jaxgrasp.sim.scene import validate_rows

    mesh = load_mesh(PEAR.parent / "meshes" / "pear.stl", 0.001)
    lat, lon = np.radians([-25.0, -25.0, -25.0]), np.radians([0.0, 120.0, 240.0])

    def row(r):
        p, R = (np.asarray(a) for a in surface_layout(r, np.ones(3), lat, lon, mesh))
        return dict(radius=r, mass=0.18, friction=0.5, normals=-R[:, :, 2], points=p, mesh=mesh, fz=np.full(3, 3.0),
                    wrench=np.zeros(6))

    opt = SimOptions(hold_s=0.02)
    both = validate_rows([row(0.033), row(0.037)], opt)
    alone = validate_rows([row(0.037)], opt)
    assert both[1]["held"] and alone[0]["held"]
    assert np.allclose(both[1]["sim_fz"], alone[0]["sim_fz"], atol=1e-4)
    assert abs(both[1]["slip_mm"] - alone[0]["slip_mm"]) < 1e-4
