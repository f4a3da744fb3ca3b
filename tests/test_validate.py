"""MJX validation: the known-margin test, and `jaxgrasp validate` on a solved table."""

import csv

import numpy as np
import pytest

from jaxgrasp.sim.validate import SimOptions, scene_xml, validate_rows

MU, N = 0.5, 2.0


def antipodal(load_fraction):
    """Two contacts squeezing with N each along ±x; the load pulls the fruit along −z.

    Coulomb: the pair holds a load up to 2 μ N. ``load_fraction`` is the load over that bound.
    """
    load = 2 * MU * N * load_fraction
    return dict(radius=0.03, mass=0.1, friction=MU, normals=np.array([[1.0, 0, 0], [-1.0, 0, 0]]), fz=[N, N],
                wrench=np.array([0, 0, load, 0, 0, 0.0]))


def test_scene_is_valid_mjcf():
    import mujoco

    m = mujoco.MjModel.from_xml_string(scene_xml(0.03, 0.1, 0.5, np.eye(3)))
    assert m.nbody == 5 and m.nu == 3 and m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC


def test_known_coulomb_margin_holds_and_drops_below():
    fractions = (0.5, 0.9, 1.1, 1.5)
    out = validate_rows([antipodal(f) for f in fractions], SimOptions())
    held = [o["held"] for o in out]
    assert held == [True, True, False, False], [(f, o["slip_mm"]) for f, o in zip(fractions, out)]
    for o in out[:2]:  # while held, the simulated normal force is the commanded one
        assert np.allclose(o["sim_fz"], N, rtol=1e-3)
        assert o["slip_mm"] < 0.5


def scaled_copy(run, out, factor):
    """``run``'s outputs with every planned force of forces.csv times ``factor`` (the stage wrench unchanged)."""
    import shutil

    shutil.copytree(run, out)
    rows = list(csv.DictReader(open(run / "forces.csv")))
    for r in rows:
        for c in list(r):
            if c.rsplit("_", 1)[0] in ("fx", "fy", "fz", "fruit_fx", "fruit_fy", "fruit_fz"):
                r[c] = str(float(r[c]) * factor)
    with open(out / "forces.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_robust_table_holds_against_its_stage_and_the_same_at_30_percent_does_not(tmp_path):
    """Validation simulates the stage's own wrench: under-forcing drops the fruit, at every row."""
    from jaxgrasp.cli import main
    from jaxgrasp.sim.validate import run_validate

    cfg = tmp_path / "c.toml"
    cfg.write_text("""
[fruit]
radius = 0.04
mass = 0.15
friction = 0.6
grasp_limit = 7.5
manipulation_limit = 3.5
[contacts]
count = 3
lat_deg = [0.0, 0.0, 0.0]
lon_deg = [0.0, 120.0, 240.0]
[[stages]]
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
    assert main(["solve", str(cfg), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    table = list(csv.DictReader(open(tmp_path / "run" / "forces.csv")))
    assert [r["status"] for r in table] == ["feasible", "feasible"]
    assert all(float(r["robust_cost"]) > 1.0 for r in table)  # robustness costs squeeze over Ψ*
    ok = run_validate(tmp_path / "run", log=lambda *a: None)
    rows = list(csv.DictReader(open(tmp_path / "run" / "validation.csv")))
    assert ok["held"] == 2 and [r["held"] for r in rows] == ["True", "True"], ok["failed"]
    assert ok["mean_abs_fz_error_N"] < 0.05
    scaled_copy(tmp_path / "run", tmp_path / "low", 0.3)
    low = run_validate(tmp_path / "low", log=lambda *a: None)
    assert low["held"] == 0 and len(low["failed"]) == 2
    assert all("slip" in f["failure"] for f in low["failed"])
    assert "| carry |" in (tmp_path / "low" / "validation.md").read_text()  # failing rows named


def test_a_second_batch_of_other_radii_does_not_recompile():
    from jaxgrasp.sim.scene import rollout_fn

    opt = SimOptions(hold_s=0.01)
    fn = rollout_fn(opt, 2)
    validate_rows([dict(antipodal(0.5), radius=0.03)] * 2, opt)
    n = fn._cache_size()
    validate_rows([dict(antipodal(0.5), radius=r) for r in (0.041, 0.052)], opt)
    assert fn._cache_size() == n


def test_a_batchs_models_are_each_rows_own_mjx_model(monkeypatch):
    """batch_models reads each row's MJX model from its MjModel, without put_model: every leaf is
    what put_model gives that row (spheres off their aim points, other sizes and frictions, an
    ellipsoid), and a row of another structure (fewer fingers) is refused as put_model's would be."""
    import jax
    import mujoco
    from mujoco import mjx

    from jaxgrasp.model.layout import surface_layout
    from jaxgrasp.sim.scene import batch_models

    opt = SimOptions()
    lat, lon = np.radians([0.0, 0.0, 0.0]), np.radians([0.0, 120.0, 240.0])
    axes = np.stack([np.cos(lon), np.sin(lon), np.zeros(3)], 1)
    rows = [dict(radius=r, mass=m, friction=mu, normals=-axes, centre=np.array(c) * 1e-3)
            for r, m, mu, c in ((0.03, 0.1, 0.5, (0, 0, 0)), (0.041, 0.2, 0.8, (1.0, -0.5, 0.3)),
                                (0.022, 0.05, 0.3, (-1.2, 0.4, 0)))]
    scale = np.array([1.0, 0.8, 1.2])
    for r in (0.03, 0.036):
        p, R = (np.asarray(a) for a in surface_layout(r, scale, lat, lon, "ellipsoid"))
        rows.append(dict(radius=r, mass=0.1, friction=0.5, normals=-R[:, :, 2], points=p, semi_axes=r * scale))
    put, calls = mjx.put_model, []
    monkeypatch.setattr(mjx, "put_model", lambda *a, **kw: calls.append(1) or put(*a, **kw))
    for part in (rows[:3], rows[3:]):
        calls.clear()
        mx, _ = batch_models(part, opt)
        assert len(calls) == 1  # the first row's, for the structure
        got = jax.tree.leaves(mx)
        with jax.default_device(jax.devices("cpu")[0]):
            each = [jax.tree.leaves(mjx.put_model(mujoco.MjModel.from_xml_string(scene_xml(
                r["radius"], r["mass"], r["friction"], r["normals"], opt, centre=r.get("centre"),
                semi_axes=r.get("semi_axes"), points=r.get("points"))), impl="jax")) for r in part]
        assert len(got) == len(each[0]) == 124
        for i, leaf in enumerate(got):
            ref = np.stack([np.asarray(e[i]) for e in each])
            assert leaf.dtype == ref.dtype and np.array_equal(np.asarray(leaf), ref), i
    with pytest.raises(ValueError):
        batch_models([rows[0], dict(rows[1], normals=-axes[:2])], opt)


def test_malformed_rows_get_per_row_errors_and_the_rest_is_simulated(tmp_path):
    from jaxgrasp.pipeline.config import ConfigError
    from jaxgrasp.sim.validate import run_validate

    cols = ["scenario", "stage", "radius", "mass", "friction", "status", "wx", "wy", "wz", "tx", "ty", "tz"] + [
        f"{c}_{i}" for i in (1, 2) for c in ("lat_deg", "lon_deg", "fz", "fruit_fx", "fruit_fy", "fruit_fz")]

    def row(**kw):
        r = dict(scenario=0, stage="s", radius=0.03, mass=0.1, friction=0.5, status="feasible", wx=0, wy=0, wz=0.5,
                 tx=0, ty=0, tz=0, lat_deg_1=0,
                 lon_deg_1=0, fz_1=2.0, fruit_fx_1=-2.0, fruit_fy_1=0, fruit_fz_1=0.25, lat_deg_2=0, lon_deg_2=180, fz_2=2.0, fruit_fx_2=2.0,
                 fruit_fy_2=0, fruit_fz_2=0.25)
        r.update(kw)
        return r

    rows = [row(), row(fz_2="nan"), row(lon_deg_2=5.0), row()]
    d = tmp_path / "run"
    d.mkdir()
    with open(d / "forces.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    s = run_validate(d, log=lambda *a: None)
    out = list(csv.DictReader(open(d / "validation.csv")))
    assert [r["error"] != "" for r in out] == [False, True, True, False]
    assert "fz_2" in out[1]["error"] and "overlap" in out[2]["error"]
    assert s["simulated"] == 2 and s["held"] == 2
    (d / "forces.csv").write_text("scenario,stage\n0,s\n")
    with pytest.raises(ConfigError, match="lacks columns"):
        run_validate(d, log=lambda *a: None)


def test_the_hand_itself_holds_its_robust_plan_and_drops_it_scaled_down(tmp_path):
    """With a [hand], validate simulates that hand (IK posture, planned efforts on its tendons)."""
    import json
    from pathlib import Path

    from jaxgrasp.cli import main
    from jaxgrasp.sim.validate import run_validate

    text = (Path(__file__).parents[1] / "experiments" / "peach_hand.toml").read_text()
    text = text.replace("population = 120", "population = 40").replace("generations = 2000", "generations = 150")
    (tmp_path / "c.toml").write_text(text + "\n[robust]\nfriction_rel_error = 0.2\n")
    run = tmp_path / "run"
    assert main(["solve", str(tmp_path / "c.toml"), "--out", str(run), "--quiet"]) == 0
    ok = run_validate(run, log=lambda *a: None)
    assert ok["scene"] == "seed_three_finger" and ok["simulated"] == 3
    assert ok["held"] == 3 and ok["mean_abs_fz_error_N"] < 0.01, ok
    scaled_copy(run, tmp_path / "low", 0.3)
    low = run_validate(tmp_path / "low", log=lambda *a: None)
    assert low["held"] < 3
    # A hand pose from which the fingers cannot reach: every row gets its reason, nothing is simulated.
    cfg = json.loads((run / "config.json").read_text())
    cfg["hand"]["position"] = [0.0, 0.0, 0.5]
    (run / "config.json").write_text(json.dumps(cfg))
    far = run_validate(run, log=lambda *a: None)
    rows = list(csv.DictReader(open(run / "validation.csv")))
    assert far["simulated"] == 0 and all("cannot reach" in r["error"] for r in rows)
