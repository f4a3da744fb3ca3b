"""``jaxgrasp verify``: the independent checker passes every certificate a run writes, and fails bent ones."""

import csv
import os
import shutil
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from jaxgrasp import verify
from jaxgrasp.pipeline.config import parse_config

CONFIG = """
[fruit]
radius = 0.031
mass = 0.112
friction = 0.51
grasp_limit = 7.5
manipulation_limit = 3.5
[contacts]
count = 3
lat_deg = [0.0, 0.0, 0.0]
lon_deg = [0.0, 120.0, 240.0]
[[stages]]
name = "picking"
wrench = [0, -3, -5.2, 0, -0.1, -0.17]
[[stages]]
name = "post_picking"
wrench = [0, 0, 0, 0, 0, 0]
include_gravity = true
[solver]
population = 8
generations = 5
certificate = "jax"
[sweep]
radius = {start = 0.026, stop = 0.08, num = 4}
friction = [0.3, 0.45, 0.61]
density = 900.0
chunk = 24
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from jaxgrasp.pipeline.sweep import run_sweep

    out = tmp_path_factory.mktemp("verify") / "jax"
    run_sweep(parse_config(tomllib.loads(CONFIG)), out, log=lambda *a: None)
    return out


def cli(*args):
    """``jaxgrasp verify ARGS`` in a process of its own, its output block-buffered as in any pipe (no
    PYTHONUNBUFFERED): what it prints must reach the pipe before the command ends its process."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    return subprocess.run([sys.executable, "-m", "jaxgrasp.cli", "verify", *map(str, args)], capture_output=True,
                          text=True, timeout=300, env=env)


def rows(run_dir):
    return list(csv.DictReader(open(run_dir / "forces.csv")))


def test_every_certificate_of_the_interior_point_checks(run):
    table = rows(run)
    rep = verify.verify_run(run, log=lambda *a: None)
    assert rep["ok"], rep["failures"]
    assert {r["prover"] for r in table} == {"jax interior point"}
    assert rep["optimal_checked"] == sum(r["certificate"] == "optimal" for r in table) > 0
    assert rep["infeasible_checked"] == sum(r["certificate"] == "infeasible" for r in table) > 0
    assert rep["uncertified"] == 0 and rep["max_forces_residual"] < verify.FORCE_TOL
    r = cli(run)
    assert r.returncode == 0 and "every certificate checks" in r.stdout, r.stdout + r.stderr


def _bent(run, tmp_path, edit_npz=None, edit_csv=None):
    bent = tmp_path / "bent"
    shutil.copytree(run, bent)
    d = verify.load_certificates(bent / "certificates.npz")
    table = rows(bent)
    if edit_npz:
        edit_npz(d, table)
        np.savez(bent / "certificates.npz", **d)
    if edit_csv:
        edit_csv(table)
        with open(bent / "forces.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(table[0]))
            w.writeheader()
            w.writerows(table)
    return verify.verify_run(bent, log=lambda *a: None), d, table


def _first(d, kind):
    return int(np.flatnonzero(d["kind"] == kind)[0])


def test_a_claimed_optimum_off_its_proof_fails(run, tmp_path):
    def raise_psi(d, table):  # Ψ* 1 % higher in both files: above the primal point's Ψ
        s = _first(d, 1)
        d["psi_star"][s] *= 1.01
        table[s]["psi_star"] = f"{d['psi_star'][s]:.9g}"

    rep, d, table = _bent(run, tmp_path, raise_psi, lambda t: None)
    assert not rep["ok"] and "outside the proven" in rep["failures"][0]["why"]


def test_forces_csv_disagreeing_with_its_certificates_fails(run, tmp_path):
    def edit(table):
        s = next(i for i, r in enumerate(table) if r["certificate"] == "optimal")
        table[s]["psi_star"] = str(float(table[s]["psi_star"]) * 0.99)
        table[s]["friction"] = "0.9"

    rep, _, _ = _bent(run, tmp_path, edit_csv=edit)
    assert not rep["ok"] and "disagree on friction, psi_star" in rep["failures"][0]["why"]


def test_a_weakened_dual_point_or_a_moved_primal_point_fails(run, tmp_path):
    def weaken(d, table):
        first, second = np.flatnonzero(d["kind"] == 1)[:2]
        d["y"][first] *= 1.5  # a valid dual point still, but its bound far below Ψ*
        d["x"][second] += 1e-3  # the primal point 1 mN off

    rep, d, _ = _bent(run, tmp_path, weaken)
    whys = [f["why"] for f in rep["failures"]]
    assert not rep["ok"] and any("below the primal" in w for w in whys) and any("equilibrium" in w for w in whys)


def test_a_feasible_row_claimed_infeasible_has_no_ray_that_checks(run, tmp_path):
    """A row with a feasible force admits no Farkas ray: its dual point, any scaling of it, or a random ray."""
    def claim(d, table):
        opt = np.flatnonzero(d["kind"] == 1)[:3]
        rng = np.random.default_rng(0)
        for j, s in enumerate(opt):
            d["kind"][s] = 2
            table[s]["certificate"] = "infeasible"
            if j == 2:
                d["y"][s], d["z_l"][s], d["z_q"][s] = (rng.normal(size=d[k][s].shape) for k in ("y", "z_l", "z_q"))

    rep, _, _ = _bent(run, tmp_path, claim, lambda t: None)
    assert len(rep["failures"]) == 3 and all("Farkas margin" in f["why"] for f in rep["failures"])


def test_verify_refuses_what_is_not_a_certified_run(tmp_path):
    (tmp_path / "forces.csv").write_text("scenario\n0\n")
    r = cli(tmp_path)
    assert r.returncode == 2 and "no certificates.npz" in r.stderr and "Traceback" not in r.stderr
    r = cli(tmp_path / "nowhere")
    assert r.returncode == 2 and "no forces.csv" in r.stderr


def test_the_checkers_grasp_matrix_is_the_models():
    """Its own frames and G (sphere and ellipsoid) against jaxgrasp.model's, and SPEC §3's facts."""
    import jax.numpy as jnp

    from jaxgrasp.model.contact import ellipsoid_contacts
    from jaxgrasp.model.grasp import grasp_matrix

    rng = np.random.default_rng(1)
    lat, lon = rng.uniform(-1, 1, (5, 3)), rng.uniform(-3, 3, (5, 3))
    semi = rng.uniform(0.02, 0.05, (5, 3))
    r = np.cbrt(np.prod(semi, -1))
    p, R = verify._frames(lat, lon, semi)
    assert np.allclose(np.sum((p / semi[:, None]) ** 2, -1), 1.0)  # on the surface
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3)) and np.allclose(np.linalg.det(R), 1.0)
    mp, mR = ellipsoid_contacts(jnp.asarray(semi), jnp.asarray(lat), jnp.asarray(lon))
    G = verify.grasp_matrices(p, R, r)
    Gm = np.array(grasp_matrix(mp, mR))
    Gm[:, 3:] /= r[:, None, None]  # the torque rows divided by the radius
    assert np.allclose(G, Gm, atol=1e-6)


def test_a_wrench_outside_range_G_is_infeasible_by_a_ray_that_checks():
    """Two antipodal contacts cannot resist a torque about the line joining them: the interior point's
    range ray (y = G G⁺ w − w) proves it, and the checker, with its own G, agrees; a wrench in range is optimal."""
    import jax

    from jaxgrasp.model.grasp import sphere_grasp_matrix
    from jaxgrasp.model.problem import make_scenario
    from jaxgrasp.pipeline.outputs import certificate_arrays, write_certificates
    from jaxgrasp.pipeline.solve import certificates

    with jax.enable_x64(True):  # G in float64, as the pipeline computes it for certificates
        scs = [make_scenario(radius=0.03, mass=0.1, friction=0.8, grasp_limit=7.5, manipulation_limit=3.5,
                             lat=[0.0, 0.0], lon=[0.0, np.pi], wrench=w)
               for w in ([0, 0, 0, 0.05, 0, 0], [0, 0, 1.0, 0, 0, 0])]
        sc = jax.tree.map(lambda *a: np.stack([np.asarray(x, np.float64) for x in a]), *scs)
        Gs = np.asarray(sphere_grasp_matrix(sc.radius[:, None], sc.lat, sc.lon), np.float64)
    status, _, reason, _, proof = certificates(Gs, sc, "jax")
    assert list(status) == ["infeasible", "optimal"] and "range(G)" in reason[0]
    assert np.abs(proof["z_l"][0]).max() == 0 and np.abs(proof["z_q"][0]).max() == 0  # the ray is y alone

    class _Spec:
        shape = "sphere"

    rows = [{"certificate": s, "psi_star": np.nan, "prover": "jax interior point"} for s in status]
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        write_certificates(Path(tmp) / "c.npz", certificate_arrays(sc, sc.lat, sc.lon, rows, proof, _Spec()))
        d = verify.load_certificates(Path(tmp) / "c.npz")
    d["psi_star"][1] = float(np.sum(0.5 * verify.Rows(d).P[1] * d["x"][1] ** 2))
    chk = verify.check_certificates(d)
    assert list(chk["ok"]) == [True, True] and chk["margin"][0] > 1e-6, chk["why"]


def test_a_row_is_written_only_with_a_certificate_that_checks(run):
    """Before a row is written its certificate is checked (outputs.check_rows): the checker's bound and margin
    land in forces.csv, and a certificate bent before the check is claimed by nothing: the optimum's Ψ* is
    left empty, the infeasible row becomes unsolved, and certificates.npz no longer calls either certified."""
    from jaxgrasp.pipeline.outputs import check_rows

    table = rows(run)
    d = verify.load_certificates(run / "certificates.npz")
    chk = verify.check_certificates(d)
    opt = next(i for i, r in enumerate(table) if r["certificate"] == "optimal")
    inf = next(i for i, r in enumerate(table) if r["certificate"] == "infeasible")
    assert float(table[opt]["dual_bound"]) == pytest.approx(chk["bound"][opt], rel=1e-8)
    assert float(table[inf]["farkas_margin"]) == pytest.approx(chk["margin"][inf], rel=1e-8)
    assert chk["margin"][inf] > verify.MARGIN_TOL
    assert table[opt]["farkas_margin"] == table[inf]["dual_bound"] == "nan"
    info = [{"status": r["status"], "certificate": r["certificate"], "reason": r["reason"],
             "psi_star": float(r["psi_star"]), "gap": float(r["gap"])} for r in table]
    d["y"][opt] *= 0.5  # the dual point no longer proves Ψ*
    d["y"][inf] *= -1.0  # the ray points the wrong way
    d["z_l"][inf] = 0.0
    d["z_q"][inf] = 0.0
    import pyarrow as pa

    info = check_rows(d, pa.Table.from_pylist(info)).to_pylist()
    assert info[opt]["certificate"] == "unchecked" and np.isnan(info[opt]["psi_star"]) and np.isnan(info[opt]["gap"])
    assert "does not check" in info[opt]["reason"] and info[opt]["status"] == table[opt]["status"]
    assert info[inf]["status"] == "unsolved" and "infeasibility certificate does not check" in info[inf]["reason"]
    assert d["kind"][opt] == d["kind"][inf] == 0
    others = [i for i in range(len(info)) if i not in (opt, inf)]
    assert all(info[i]["certificate"] == table[i]["certificate"] for i in others)
