"""`jaxgrasp solve`: outputs, and bad configs ending with a clear message and exit code 2."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxgrasp.cli import main

ROOT = Path(__file__).resolve().parents[1]
PEACH = (ROOT / "experiments" / "peach_fixed.toml").read_text()


def small(text=PEACH, generations=60):
    return text.replace("population = 120", "population = 40").replace("generations = 2000", f"generations = {generations}")


def write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_solve_writes_documented_outputs(tmp_path):
    cfg = write(tmp_path, small())
    assert main(["solve", str(cfg), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    out = tmp_path / "out"
    rows = list(csv.DictReader(open(out / "forces.csv")))
    assert [r["stage"] for r in rows] == ["pre_picking", "picking", "post_picking"]
    need = ["stage", "radius", "mass", "friction", "status", "psi", "phi", "cv", "equilibrium_residual", "psi_star", "gap"]
    for i in (1, 2, 3):
        need += [f"{c}_{i}" for c in ("lat_deg", "lon_deg", "fx", "fy", "fz", "fruit_fx", "fruit_fy", "fruit_fz")]
    assert all(c in rows[0] for c in need)
    assert all(r["status"] == "feasible" for r in rows)
    pick = rows[1]
    assert abs(float(pick["gap"])) < 0.005
    # The fruit-frame forces balance the stage wrench.
    F = np.array([[float(pick[f"{c}_{i}"]) for c in ("fruit_fx", "fruit_fy", "fruit_fz")] for i in (1, 2, 3)])
    assert np.allclose(F.sum(0), [0, -3, -5.2], atol=1e-4)
    # grasp quality at the row's layout, as seed 2 reports it: recomputed from the row's own contacts
    from jaxgrasp.model.grasp import sphere_grasp_matrix
    from jaxgrasp.model.quality import ferrari_canny

    r = float(pick["radius"])
    G = np.asarray(sphere_grasp_matrix(r, *(np.radians([float(pick[f"{c}_{i}"]) for i in (1, 2, 3)])
                                            for c in ("lat_deg", "lon_deg"))), float)
    G[3:] /= r
    assert float(pick["sigma_min_G"]) == pytest.approx(np.linalg.svd(G, compute_uv=False)[-1], rel=1e-5)
    assert float(pick["ferrari_canny_eps"]) == pytest.approx(ferrari_canny(G, float(pick["friction"])), rel=1e-4)
    assert float(pick["ferrari_canny_eps"]) > 0  # three equatorial contacts at μ 0.51: force closure
    fronts = np.load(out / "fronts.npz")
    assert fronts["objectives"].shape[:2] == (3, 40) and fronts["mask"].any(axis=1).all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["feasible"] == 3 and summary["device"]["platform"] == "cpu"
    assert (out / "fronts.png").stat().st_size > 1000


BAD = [
    ("unknown key", lambda t: t.replace("radius = 0.031", "radius = 0.031\ncolour = 'red'"), "[fruit] colour: unknown key"),
    ("wrong type", lambda t: t.replace("radius = 0.031", "radius = 'big'"), "[fruit] radius = 'big': must be a number"),
    ("negative radius", lambda t: t.replace("radius = 0.031", "radius = -0.031"), "[fruit] radius = -0.031: must be > 0"),
    ("mu <= 0", lambda t: t.replace("friction = 0.51", "friction = 0.0"), "[fruit] friction = 0.0: must be > 0"),
    ("negative limit", lambda t: t.replace("grasp_limit = 7.5", "grasp_limit = -7.5"), "grasp_limit = -7.5: must be > 0"),
    ("nan", lambda t: t.replace("mass = 0.112", "mass = nan"), "[fruit] mass = nan: must be finite"),
    ("wrench length", lambda t: t.replace("wrench = [0, 0, 1.12, 0, 0, 0]", "wrench = [0, 0, 1.12]"),
     "[stages 'post_picking'] wrench: has 3 numbers, needs 6"),
    ("radius in cm", lambda t: t.replace("radius = 0.031", "radius = 3.1"),
     "[fruit] radius = 3.1: must be <= 0.3 m (lengths are in metres: 3.1 cm is 0.031"),
    ("nan wrench", lambda t: t.replace("wrench = [0, 0, 1.12, 0, 0, 0]", "wrench = [0, 0, nan, 0, 0, 0]"), "must be finite"),
    ("coincident", lambda t: t.replace("lon_deg = [0.0, 120.0, 240.0]", "lon_deg = [0.0, 0.0, 240.0]"), "coincide"),
    ("unholdable stage", lambda t: t.replace("wrench = [0, 0, 1.12, 0, 0, 0]", "wrench = [0, 0, 100, 0, 0, 0]"),
     "no layout can hold it"),
    ("bad algorithm", lambda t: t.replace('algorithm = "nsga2"', 'algorithm = "pso"'), "allowed 'nsga2', 'ade'"),
    ("not toml", lambda t: t + "\n[[[", "not valid TOML"),
]


@pytest.mark.parametrize("name,edit,message", BAD, ids=[b[0] for b in BAD])
def test_bad_config_clear_message_exit_2_no_traceback(tmp_path, name, edit, message):
    cfg = write(tmp_path, edit(small()))
    out = tmp_path / "out"
    out.mkdir()
    (out / "forces.csv").write_text("previous results\n")
    r = subprocess.run([sys.executable, "-m", "jaxgrasp.cli", "solve", str(cfg), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert message in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert (out / "forces.csv").read_text() == "previous results\n"  # nothing written is lost


def test_unreachable_hand_layout_is_a_clear_error(tmp_path):
    text = small() + '\n[hand]\nmodel = "seed_three_finger"\nfingers = ["thumb", "index", "middle"]\nposition = [0, 0, 2.0]\n'
    r = subprocess.run([sys.executable, "-m", "jaxgrasp.cli", "solve", str(write(tmp_path, text)), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "unreachable layout" in r.stderr and "Traceback" not in r.stderr


def test_export_refuses_unvalidated_min_psi_plans_unless_flagged_and_the_driver_too(tmp_path, capsys):
    from jaxgrasp_hand.table import ForceTable

    cfg = write(tmp_path, small(generations=20))
    assert main(["solve", str(cfg), "--out", str(tmp_path / "run"), "--quiet", "--no-certificate"]) == 0
    export = ["export", str(tmp_path / "run"), "--out", str(tmp_path / "t.json"), "--quiet"]
    assert main(export) == 2
    assert "holds min-Ψ plans" in capsys.readouterr().err and not (tmp_path / "t.json").exists()
    assert main(export + ["--allow-non-robust"]) == 2
    assert "is not validated (it has no validation.json)" in capsys.readouterr().err
    assert main(export + ["--allow-non-robust", "--allow-unvalidated"]) == 0
    table = ForceTable.load(tmp_path / "t.json")
    assert table.channels == ("thumb_bend", "index", "middle") and table.grasp_limit == 7.5
    assert set(table.allowed) == {"unvalidated", "non_robust"} and len(table.provenance["config_sha256"]) == 64
    assert table.stages() == ["pre_picking", "picking", "post_picking"]
    assert all(not r["robust"] and r["validation"] == "unvalidated" for r in table.rows)
    cal = ROOT / "hardware" / "jaxgrasp_hand" / "examples" / "calibration_public_fit.json"
    grasp = [sys.executable, "-m", "jaxgrasp_hand.cli", "grasp", str(tmp_path / "t.json"), "--radius", "0.031",
             "--stage", "picking", "--calibration", str(cal), "--dry-run"]
    r = subprocess.run(grasp, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--allow-unvalidated" in r.stderr and "would send" not in r.stdout
    r = subprocess.run(grasp + ["--allow-unvalidated", "--allow-non-robust"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("would send") == 5  # thresholds and speeds (each read back), then the closing command


def test_export_takes_the_validation_of_its_own_forces_only(tmp_path, capsys):
    """A validation.json of another forces.csv (the digests differ) does not validate this one."""
    cfg = write(tmp_path, small(generations=20))
    run = tmp_path / "run"
    assert main(["solve", str(cfg), "--out", str(run), "--quiet", "--no-certificate"]) == 0
    (run / "validation.json").write_text(json.dumps({"forces_sha256": "0" * 64, "simulated": 3, "held": 3}))
    assert main(["export", str(run), "--out", str(tmp_path / "t.json"), "--allow-non-robust"]) == 2
    assert "validation.json is of another forces.csv" in capsys.readouterr().err


def test_export_writes_nothing_into_another_runs_directory(tmp_path, capsys):
    cfg = write(tmp_path, small(generations=20))
    run, other = tmp_path / "run", tmp_path / "other"
    for d in (run, other):
        assert main(["solve", str(cfg), "--out", str(d), "--quiet", "--no-certificate"]) == 0
    before = {f.name: f.read_bytes() for f in other.iterdir() if f.is_file()}
    flags = ["--allow-non-robust", "--allow-unvalidated"]
    for target, why in ((other / "forces.csv", "names a run's own file"), (other / "manifest.json", "names a run's own"),
                        (other / "t.json", "another run's directory"), (run, "names a run's own file or a directory")):
        assert main(["export", str(run), "--out", str(target), *flags]) == 2
        assert why in capsys.readouterr().err
    assert {f.name: f.read_bytes() for f in other.iterdir() if f.is_file()} == before
    (tmp_path / "notes.json").write_text('{"mine": 1}')
    assert main(["export", str(run), "--out", str(tmp_path / "notes.json"), *flags]) == 2
    assert "is not a force table" in capsys.readouterr().err and "mine" in (tmp_path / "notes.json").read_text()
    assert main(["export", str(run), "--out", str(tmp_path / "t.json"), *flags, "--quiet"]) == 0
    assert main(["export", str(run), "--out", str(tmp_path / "t.json"), *flags, "--quiet"]) == 0  # its own: replaced
    assert main(["export", str(other), "--out", str(tmp_path / "t.json"), *flags]) == 2
    assert "pass --force" in capsys.readouterr().err
    assert main(["export", str(run), "--out", str(run / "table.json"), *flags, "--quiet"]) == 0  # beside its run


def test_every_swept_input_is_a_key_of_the_table(tmp_path):
    """A sweep over the load scale and the layout's latitude at one radius: four plans per stage, told apart
    only by those keys, which the driver then requires."""
    from jaxgrasp_hand.table import ForceTable

    text = small(generations=20) + "\n[sweep]\nwrench_scale = [0.3, 1.0]\nlat_offset_deg = [0.0, 5.0]\n"
    cfg = write(tmp_path, text)
    run = tmp_path / "run"
    assert main(["sweep", str(cfg), "--out", str(run), "--quiet", "--no-certificate"]) == 0
    assert main(["export", str(run), "--out", str(tmp_path / "t.json"), "--allow-non-robust", "--allow-unvalidated",
                 "--quiet"]) == 0
    t = ForceTable.load(tmp_path / "t.json")
    assert t.keys == ("radius", "wrench_scale", "lat_offset_deg")
    with pytest.raises(ValueError, match="--wrench-scale: the table varies wrench_scale"):
        t.select(0.031, "picking", allow_unvalidated=True, allow_non_robust=True, lat_offset_deg=0.0)
    rows = list(csv.DictReader(open(run / "forces.csv")))
    pick = [r for r in rows if r["stage"] == "picking" and r["status"] == "feasible"]
    scale = {0.3: [r for r in pick if abs(float(r["wz"]) + 0.3 * 5.2) < 1e-4]}
    row = scale[0.3][0]
    lat = 5.0 if abs(float(row["lat_deg_1"]) - 5.0) < 1e-3 else 0.0
    sel = t.select(0.031, "picking", allow_unvalidated=True, allow_non_robust=True, wrench_scale=0.3, lat_offset_deg=lat)
    assert list(sel.forces.values()) == pytest.approx([float(row[f"fz_{i}"]) for i in (1, 2, 3)])


def test_exported_tables_carry_every_input_and_their_digest(tmp_path):
    from jaxgrasp_hand.table import ForceTable, table_digest

    cfg = write(tmp_path, small(generations=20))
    assert main(["solve", str(cfg), "--out", str(tmp_path / "run"), "--quiet", "--no-certificate"]) == 0
    assert main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "t.json"), "--quiet", "--allow-non-robust",
                 "--allow-unvalidated"]) == 0
    data = json.loads((tmp_path / "t.json").read_text())
    assert data["sha256"] == table_digest(data)
    assert data["hand"] == "fingertips" and data["keys"] == ["radius"]
    assert {"radius", "friction", "mass", "grasp_limit", "manipulation_limit", "min_normal"} <= set(data["rows"][0])
    ForceTable.load(tmp_path / "t.json")
    data["rows"][0]["normal_force_N"][0] += 1.0  # a hand edit after export
    (tmp_path / "t.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="do not match its digest"):
        ForceTable.load(tmp_path / "t.json")
    assert main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "t2.json"), "--fingers", "thumb,thumb,index",
                 "--quiet", "--allow-non-robust", "--allow-unvalidated"]) == 2


def test_an_output_directory_of_another_run_is_refused_and_replaced_only_with_force(tmp_path, capsys):
    cfg = write(tmp_path, small(generations=20))
    out = tmp_path / "run"
    assert main(["solve", str(cfg), "--out", str(out), "--quiet", "--no-certificate"]) == 0
    assert json.loads((out / "run.json").read_text())["command"] == "solve"
    assert main(["solve", str(cfg), "--out", str(out), "--quiet", "--no-certificate"]) == 0  # same run again: fine
    (tmp_path / "o").mkdir()
    other = write(tmp_path / "o", small(generations=20).replace("seed = 0", "seed = 1"))  # the same program
    before = (out / "forces.csv").read_text()
    assert main(["solve", str(other), "--out", str(out), "--quiet", "--no-certificate"]) == 2
    assert "holds the results of a `jaxgrasp solve` of another config" in capsys.readouterr().err
    assert (out / "forces.csv").read_text() == before  # nothing replaced
    (out / "sweep_maps.png").write_bytes(b"a plot of an older sweep")
    assert main(["solve", str(other), "--out", str(out), "--quiet", "--no-certificate", "--force"]) == 0
    assert not (out / "sweep_maps.png").exists()  # replaced as a whole, nothing of the old run left beside it
    (out / "notes.txt").write_text("mine")
    assert main(["solve", str(cfg), "--out", str(out), "--quiet", "--no-certificate", "--force"]) == 2
    assert "files jaxgrasp did not write (notes.txt)" in capsys.readouterr().err and (out / "notes.txt").exists()


def test_export_refuses_a_directory_whose_files_come_from_different_runs(tmp_path, capsys):
    cfg = write(tmp_path, small(generations=20))
    out = tmp_path / "run"
    assert main(["solve", str(cfg), "--out", str(out), "--quiet", "--no-certificate"]) == 0
    src = json.loads((out / "config.json").read_text())
    src["fruit"]["friction"] = 0.6
    (out / "config.json").write_text(json.dumps(src))
    assert main(["export", str(out), "--out", str(tmp_path / "t.json")]) == 2
    assert "come from different runs" in capsys.readouterr().err and not (tmp_path / "t.json").exists()


def test_a_population_the_device_cannot_hold_is_refused_up_front(tmp_path, capsys):
    cfg = write(tmp_path, PEACH.replace("population = 120", "population = 100000"))
    assert main(["solve", str(cfg), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "population = 100000" in err and "GiB per scenario" in err and "fits" in err
    assert not (tmp_path / "run").exists()


def test_solve_says_it_ignores_sweep_and_a_directory_of_another_command_is_named_as_such(tmp_path, capsys):
    from jaxgrasp.pipeline.config import ConfigError
    from jaxgrasp.pipeline.outputs import claim_output_dir

    cfg = write(tmp_path, small(generations=20) + "\n[sweep]\nfriction = [0.4, 0.6]\n")
    assert main(["solve", str(cfg), "--out", str(tmp_path / "run"), "--no-certificate"]) == 0
    assert "has a [sweep] section, which solve ignores" in capsys.readouterr().out
    d = tmp_path / "swept"
    d.mkdir()
    (d / "run.json").write_text(json.dumps({"command": "sweep", "config_sha256": "abc"}))
    with pytest.raises(ConfigError, match=r"holds the results of a `jaxgrasp sweep` \(this is a `jaxgrasp solve`\)"):
        claim_output_dir(d, "solve", "abc")
    assert main(["solve", str(cfg), "--out", str(d)]) == 2
    assert capsys.readouterr().err.startswith("jaxgrasp: error: --out")  # a directory problem, not a config error
