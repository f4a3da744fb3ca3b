"""Sweeps: expansion, determinism across chunkings, kill -9 and resume bit for bit, refusals."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from entry import call

from jaxgrasp.pipeline.config import ConfigError, parse_config
from jaxgrasp.pipeline.config import expand_sweep as expand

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
population = 16
generations = 20
[sweep]
radius = {start = 0.026, stop = 0.08, num = 4}
friction = [0.41, 0.61]
density = 900.0
chunk = CHUNK
"""


def parse(text):
    import tomllib

    return parse_config(tomllib.loads(text))


def test_grid_and_random_expansion():
    cfg = parse(CONFIG.replace("CHUNK", "4"))
    combos = expand(cfg)
    assert len(combos) == 8
    assert combos[0]["radius"] == pytest.approx(0.026) and combos[-1]["radius"] == pytest.approx(0.08)
    assert combos[0]["mass"] == pytest.approx(900 * 4 / 3 * 3.141592653589793 * 0.026**3)
    rnd = parse(CONFIG.replace("CHUNK", "4").replace('radius = {start = 0.026, stop = 0.08, num = 4}\nfriction = [0.41, 0.61]',
                                                     'mode = "random"\nsamples = 50\nradius = {low = 0.03, high = 0.05}'))
    combos = expand(rnd)
    assert len(combos) == 50 and all(0.03 <= c["radius"] <= 0.05 for c in combos)
    assert expand(rnd) == combos  # the sample is seeded


@pytest.mark.parametrize("edit,msg", [
    (lambda t: t.replace("density = 900.0", "densty = 900.0"), "[sweep] densty: unknown key"),
    (lambda t: t.replace("friction = [0.41, 0.61]", "friction = [0.41, -0.61]"), "must be > 0"),
    (lambda t: t.replace("num = 4", "num = 0"), "must be >= 1"),
    (lambda t: t.replace("friction = [0.41, 0.61]", "friction = 0.4"), "a grid value is a list"),
    (lambda t: t.replace("friction = [0.41, 0.61]", "friction = []"), "empty list"),
    (lambda t: t.replace("start = 0.026, stop = 0.08", "start = 0.08, stop = 0.026"), "start = 0.08 must be <= stop"),
    (lambda t: t.replace("num = 4", "num = 1000000"), "above 1,000,000: set confirm_large"),
])
def test_bad_sweep_sections(edit, msg):
    with pytest.raises(ConfigError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        expand(parse(edit(CONFIG.replace("CHUNK", "4"))))


def test_unwritable_output_directory(tmp_path):
    import os

    cfg = tmp_path / "c.toml"
    cfg.write_text(CONFIG.replace("CHUNK", "4"))
    locked = tmp_path / "locked"
    locked.mkdir()
    (locked / "keep.txt").write_text("old results")
    os.chmod(locked, 0o500)
    try:
        if os.access(locked, os.W_OK):  # running as root: permissions do not bind, use a file as the parent
            target = tmp_path / "afile" / "out"
            (tmp_path / "afile").write_text("")
        else:
            target = locked / "out"
        r = run([str(cfg), "--out", str(target)])
        assert r.returncode == 2 and "--out" in r.stderr and "Traceback" not in r.stderr
    finally:
        os.chmod(locked, 0o700)
    assert (locked / "keep.txt").read_text() == "old results"


def run(args, **kw):
    """`jaxgrasp sweep ARGS`: its entry point called in this process, its output captured; given ``kw`` (an
    environment: ``env=...``), in a process of its own."""
    if kw:
        return subprocess.run([sys.executable, "-m", "jaxgrasp.cli", "sweep", *args], capture_output=True, text=True,
                              timeout=600, **kw)
    from jaxgrasp.cli import main

    return call(main, ["sweep", *args])


def read(path):
    return Path(path, "forces.csv").read_text()


def same_certificates(a, b):
    import numpy as np

    from jaxgrasp.verify import load_certificates

    x, y = load_certificates(Path(a, "certificates.npz")), load_certificates(Path(b, "certificates.npz"))
    return x.keys() == y.keys() and all(np.array_equal(x[k], y[k], equal_nan=x[k].dtype.kind == "f") for k in x)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    cfg = d / "c.toml"
    cfg.write_text(CONFIG.replace("CHUNK", "4"))
    r = run([str(cfg), "--out", str(d / "ref"), "--quiet"])
    assert r.returncode == 0, r.stderr
    return cfg, d


def test_sweep_outputs(reference):
    cfg, d = reference
    rows = list(csv.DictReader(open(d / "ref" / "forces.csv")))
    assert len(rows) == 16 and [r["scenario"] for r in rows[:4]] == ["0", "0", "1", "1"]
    assert {r["status"] for r in rows} <= {"feasible", "infeasible", "unsolved"}
    import pyarrow.parquet as pq

    t = pq.read_table(d / "ref" / "forces.parquet")
    assert t.num_rows == 16 and "fz_3" in t.column_names
    units = json.loads(t.schema.metadata[b"units"])
    assert units["radius"] == "m" and units["fz_3"] == units["fruit_fx_1"] == "N" and units["lat_deg_2"] == "deg"
    # rows without a plan carry no forces; every JSON output is strict JSON (no NaN)
    assert all(r[f"fz_{i}"] == "nan" for r in rows if r["status"] != "feasible" for i in (1, 2, 3))
    assert any(r["status"] != "feasible" for r in rows) and any(r["status"] == "feasible" for r in rows)
    summary = json.loads((d / "ref" / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    sec = summary["seconds"]  # the phases are measured apart (the solver compiled ahead of the chunks)
    assert sec["compile_this_run"] > 0 and sec["solve_this_run"] > 0 and sec["write_this_run"] > 0
    assert sum(v for key, v in sec.items() if key != "total_this_run") <= sec["total_this_run"]
    for png in ("sweep_maps.png", "sweep_fronts.png", "sweep_convergence.png"):
        assert (d / "ref" / png).stat().st_size > 1000
    # every certificate Clarabel gave (CPU's default prover) checks by the independent checker
    from jaxgrasp.verify import verify_run

    rep = verify_run(d / "ref", log=lambda *a: None)
    assert rep["ok"] and rep["optimal_checked"] + rep["infeasible_checked"] == 16, rep["failures"]
    assert {r["prover"] for r in rows} == {"clarabel"} and rep["infeasible_checked"] > 0


def test_same_table_whatever_the_chunk_size(reference, tmp_path):
    cfg, d = reference
    other = tmp_path / "c.toml"
    other.write_text(CONFIG.replace("CHUNK", "6"))
    r = run([str(other), "--out", str(tmp_path / "o"), "--quiet"])
    assert r.returncode == 0, r.stderr
    assert read(tmp_path / "o") == read(d / "ref") and same_certificates(tmp_path / "o", d / "ref")


def test_the_files_are_the_same_whether_one_thread_or_one_a_file_writes_them(reference, tmp_path, monkeypatch):
    """On this 2-core host one thread writes the tables one after another; on a host of more cores each file has a
    thread of its own, beside the figures: the same bytes in every file."""
    from jaxgrasp.pipeline import sweep

    cfg, d = reference
    monkeypatch.setattr(sweep, "available_cpus", lambda: 16)
    r = run([str(cfg), "--out", str(tmp_path / "o"), "--quiet"])
    assert r.returncode == 0, r.stderr
    for f in ("forces.csv", "forces.parquet", "certificates.npz", "fronts.npz", "config.json"):
        assert Path(tmp_path / "o", f).read_bytes() == Path(d / "ref", f).read_bytes(), f


def _kill_when(proc, predicate, timeout=300):
    t0 = time.time()
    while not predicate():
        if proc.poll() is not None:
            raise AssertionError(f"sweep ended before the kill: {proc.stderr.read()}")
        if time.time() - t0 > timeout:
            raise AssertionError("timed out waiting to kill")
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def test_kill_between_and_mid_chunk_then_resume_bit_for_bit(reference, tmp_path):
    cfg, d = reference
    out = tmp_path / "k"
    ck = out / "checkpoints"
    cmd = [sys.executable, "-m", "jaxgrasp.cli", "sweep", str(cfg), "--out", str(out), "--quiet"]
    # 1. kill -9 right after the first chunk's checkpoint is complete (between chunks)
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _kill_when(p, lambda: (ck / "chunk_000000").is_dir() and (ck / "chunk_000000.json").exists())
    assert not (out / "forces.csv").exists()
    # 2. resume, and kill -9 mid-chunk: as soon as chunk 2's result file starts existing, before its checkpoint
    p = subprocess.Popen(cmd + ["--resume"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _kill_when(p, lambda: (ck / "chunk_000001.json").exists() or (ck / "chunk_000002").is_dir())
    # 3. resume to the end
    r = run([str(cfg), "--out", str(out), "--quiet", "--resume"])
    assert r.returncode == 0, r.stderr
    assert read(out) == read(d / "ref")


def test_resume_refuses_a_changed_config(reference, tmp_path):
    cfg, d = reference
    changed = tmp_path / "c.toml"
    changed.write_text(CONFIG.replace("CHUNK", "4").replace("generations = 20", "generations = 21"))
    r = run([str(changed), "--out", str(d / "ref"), "--resume"])
    assert r.returncode == 2 and "different config_sha256" in r.stderr and "Traceback" not in r.stderr
    r = run([str(cfg), "--out", str(d / "ref")])
    assert r.returncode == 2 and "--resume" in r.stderr


def _copy(reference, tmp_path, name):
    import shutil

    cfg, d = reference
    out = tmp_path / name
    shutil.copytree(d / "ref", out)
    return cfg, d, out


def _largest_data_file(chunk_dir):
    return max((f for f in chunk_dir.rglob("ocdbt.process_*/d/*") if f.is_file()), key=lambda f: f.stat().st_size)


def test_a_solve_is_the_sweep_of_its_one_combination(reference, tmp_path):
    """``jaxgrasp solve`` on the sweep's first fruit (r = 0.026 m, μ = 0.41, its mass from the density) writes the
    sweep's rows of that fruit, byte for byte: one path builds, solves, classifies and tables both."""
    cfg, d = reference
    one = tmp_path / "one.toml"
    one.write_text(CONFIG.split("[sweep]")[0].replace("radius = 0.031", "radius = 0.026")
                   .replace("mass = 0.112", "density = 900.0").replace("friction = 0.51", "friction = 0.41"))
    from jaxgrasp.cli import main

    r = call(main, ["solve", str(one), "--out", str(tmp_path / "one"), "--quiet"])
    assert r.returncode == 0, r.stderr
    assert read(tmp_path / "one").splitlines() == read(d / "ref").splitlines()[:3]


def test_checkpoints_holding_rows_as_dicts_are_read_as_they_were_written(reference, tmp_path):
    """A sidecar whose rows are a list of dicts (the format before rows were saved as columns), sealed as such,
    is a valid chunk: a resume recomputes nothing and writes the same table."""
    import json

    from jaxgrasp.pipeline.sweep import sealed

    cfg, d, out = _copy(reference, tmp_path, "dicts")
    for side in sorted((out / "checkpoints").glob("chunk_*.json")):
        info = json.loads(side.read_text())
        cols = info["rows"]
        info["rows"] = [dict(zip(cols, vals)) for vals in zip(*cols.values())]
        side.write_text(json.dumps(sealed(info)))
    r = run([str(cfg), "--out", str(out), "--resume"])
    assert r.returncode == 0, r.stderr
    assert "damaged" not in r.stdout and "resuming with 4 chunks done" in r.stdout, r.stdout
    assert read(out) == read(d / "ref") and same_certificates(out, d / "ref")


def test_damaged_checkpoints_are_recomputed_and_say_so(reference, tmp_path):
    """Garbage, a flipped bit, a file cut short, a well-formed checkpoint of other values, or a sidecar
    edited to 'feasible': the chunk is redone, and the table is the uninterrupted run's."""
    import json

    cfg, d, out = _copy(reference, tmp_path, "garbage")
    for f in (out / "checkpoints" / "chunk_000001").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"garbage")
    _, _, flip = _copy(reference, tmp_path, "flip")
    victim = _largest_data_file(flip / "checkpoints" / "chunk_000002")
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0x04
    victim.write_bytes(bytes(data))
    _, _, cut = _copy(reference, tmp_path, "cut")  # a data file cut short
    victim = _largest_data_file(cut / "checkpoints" / "chunk_000001")
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    _, _, silent = _copy(reference, tmp_path, "silent")  # a well-formed checkpoint holding another force
    import orbax.checkpoint as ocp

    path = (silent / "checkpoints" / "chunk_000000").resolve()
    arrays = ocp.StandardCheckpointer().restore(path)
    import numpy as np

    fc = np.array(arrays["evaluation_force_contact"])
    fc[0, 0, 2] += 1.1
    arrays["evaluation_force_contact"] = fc
    import shutil

    shutil.rmtree(path)
    ck = ocp.StandardCheckpointer()
    ck.save(path, arrays)
    ck.wait_until_finished()
    _, _, edit = _copy(reference, tmp_path, "edit")
    side = edit / "checkpoints" / "chunk_000003.json"
    info = json.loads(side.read_text())
    bad = [i for i, st in enumerate(info["rows"]["status"]) if st != "feasible"]
    assert bad, "the reference sweep has an infeasible row in its last chunk"
    info["rows"]["status"][bad[0]] = "feasible"
    side.write_text(json.dumps(info))
    for out, chunk, why in ((out, 2, ("corrupt",)), (flip, 3, ("digest", "corrupt")), (silent, 1, ("digest",)),
                            (cut, 2, ("corrupt", "digest")), (edit, 4, ("do not match the digest",))):
        r = run([str(cfg), "--out", str(out), "--resume"])
        assert r.returncode == 0, r.stderr
        lines = [ln for ln in r.stdout.splitlines() if f"chunk {chunk}: damaged checkpoint" in ln]
        # A flipped bit or a cut in a region the reader never uses changes nothing (the table below is still
        # the reference's); every other damage is reported.
        if out not in (flip, cut) or lines:
            assert lines and any(w in lines[0] for w in why) and "recomputing" in lines[0], r.stdout
        assert read(out) == read(d / "ref")  # byte-identical to the uninterrupted run


def test_a_damaged_manifest_is_a_one_line_error(reference, tmp_path):
    cfg, d, out = _copy(reference, tmp_path, "man")
    (out / "manifest.json").write_text('{"rows": 1')
    r = run([str(cfg), "--out", str(out), "--resume"])
    assert r.returncode == 2 and "manifest.json is damaged" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def _table(path):
    return list(csv.DictReader(open(Path(path, "forces.csv"))))


def test_four_simulated_devices_give_the_single_device_table(reference, tmp_path):
    cfg, d = reference
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    r = run([str(cfg), "--out", str(tmp_path / "d4"), "--devices", "4"], env=env)
    assert r.returncode == 0, r.stderr
    assert "4 cpu device(s)" in r.stdout
    import json

    assert json.loads((tmp_path / "d4" / "summary.json").read_text())["device"]["devices_used"] == 4
    ref, got = _table(d / "ref"), _table(tmp_path / "d4")
    assert len(ref) == len(got)
    for a, b in zip(ref, got):
        assert {k: a[k] for k in ("scenario", "stage", "status", "reason")} == \
               {k: b[k] for k in ("scenario", "stage", "status", "reason")}
        for k in a:
            try:
                x, y = float(a[k]), float(b[k])
            except ValueError:
                continue
            # Each device runs the program compiled for its shard's shape, and XLA rounds some float32
            # operations differently per shape: last-digit differences (seen ≤ 1.2e-5 N, and Φ ≤ 4e-8).
            # See docs/distributed.md.
            assert x == y or abs(x - y) <= 1e-4 * max(1.0, abs(x)) or (x != x and y != y), (k, x, y)


def test_two_processes_then_merge_identical_and_lost_chunks_redone(reference, tmp_path):
    import socket

    cfg, d = reference
    out = tmp_path / "mp"
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    common = [str(cfg), "--out", str(out), "--coordinator", f"localhost:{port}", "--num-processes", "2"]
    cmd = [sys.executable, "-m", "jaxgrasp.cli", "sweep", *common]
    p1 = subprocess.Popen(cmd + ["--process-id", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    r0 = run([*common, "--process-id", "0"], env=os.environ)  # its own process: jax.distributed starts there
    out1, err1 = p1.communicate(timeout=600)
    assert r0.returncode == 0 and p1.returncode == 0, (r0.stderr[-2000:], err1[-2000:])
    assert "--merge" in r0.stdout and not (out / "forces.csv").exists()
    ck = out / "checkpoints"
    assert len(list(ck.glob("round_*"))) == 2 and len(list(ck.glob("chunk_*.json"))) == 4
    r = run([str(cfg), "--out", str(out), "--merge"])
    assert r.returncode == 0, r.stderr
    assert read(out) == read(d / "ref") and same_certificates(out, d / "ref")  # bit for bit
    # a process lost before it recorded its chunk: --merge names what is missing, --resume redoes it
    (ck / "chunk_000003.json").unlink()
    (out / "forces.csv").unlink()
    r = run([str(cfg), "--out", str(out), "--merge"])
    assert r.returncode == 2 and "1 of 4 chunks are missing (3)" in r.stderr and "--resume" in r.stderr
    r = run([str(cfg), "--out", str(out), "--resume", "--quiet"])
    assert r.returncode == 0, r.stderr
    assert read(out) == read(d / "ref")


@pytest.mark.parametrize("args, msg", [
    (["--devices", "9"], "--devices 9: this process sees 1"),
    (["--devices", "two"], "--devices 'two': allowed 'all'"),
    (["--coordinator", "localhost:1"], "give all three"),
    (["--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "2"], "--process-id 2: allowed 0–1"),
])
def test_bad_distribution_flags(reference, tmp_path, args, msg):
    cfg, _ = reference
    r = run([str(cfg), "--out", str(tmp_path / "x"), *args])
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_plots_without_certificate_draw_no_empty_legend(tmp_path):
    """With --no-certificate every Ψ* is NaN: the convergence plot says so instead of warning."""
    import warnings
    from types import SimpleNamespace

    import numpy as np

    from jaxgrasp.plots import sweep_plots

    stages = ["hold", "pull"]
    table = [{"radius": r, "friction": 0.5, "mass": 0.1, "grasp_limit": 7.5, "manipulation_limit": 3.5,
              "min_normal": 0.0, "stage": s, "status": "feasible" if r < 0.05 else "infeasible",
              "phi": -0.5, "psi_star": float("nan"), **{f"fz_{i}": 1.0 + i for i in (1, 2, 3)}}
             for r in (0.03, 0.04, 0.06) for s in stages]
    n = len(table)
    F = np.stack([np.linspace(1, 2, 5), -np.linspace(0.9, 0.5, 5)], 1)
    res = SimpleNamespace(front_mask=np.ones((n, 5), bool), front_objectives=np.broadcast_to(F, (n, 5, 2)),
                          best_psi=np.full((n, 10), 1.5))
    cfg = SimpleNamespace(contacts=SimpleNamespace(count=3), stages=[SimpleNamespace(name=s) for s in stages])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        written = sweep_plots(tmp_path, table, res, cfg)
    assert [p.name for p in written] == ["sweep_fingers.png", "sweep_fronts.png", "sweep_convergence.png"]  # one input
    assert all(p.stat().st_size > 1000 for p in written)


def test_sweep_plots_read_right(reference):
    """Labels in physical units, fixed colour scales without offset multipliers, infeasible rows marked."""
    import numpy as np
    import pyarrow.parquet as pq

    from jaxgrasp.plots import convergence_figure, fingers_figure, fronts_figure, maps_figure

    cfg, d = reference
    table = pq.read_table(d / "ref" / "forces.parquet").to_pylist()
    z = np.load(d / "ref" / "fronts.npz")
    fronts = {"objectives": z["objectives"], "mask": z["mask"], "best_psi": z["best_psi"]}
    stages = ["picking", "post_picking"]
    bad = [r for r in table if r["status"] != "feasible"]
    assert bad

    def colorbars(fig):
        return [a for a in fig.axes if a.get_label() == "<colorbar>"]

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = maps_figure(table, stages, 3, 7.5)
    FigureCanvasAgg(fig).draw()
    panels = [a for a in fig.axes if a.get_label() != "<colorbar>" and a.axison]  # (a constant Φ's panel is a note)
    assert {a.get_xlabel() for a in panels} == {"fruit radius [cm]"} and {a.get_ylabel() for a in panels} == {"friction μ"}
    lims = {tuple(round(v, 9) for v in a.collections[0].get_clim()) for a in panels if a.collections}
    assert (0.0, 7.5) in lims and lims <= {(-1.0, 0.0), (0.0, 7.5)}  # forces 0 … f_g, Φ on its physical range
    for cb in colorbars(fig):
        assert cb.yaxis.get_offset_text().get_text() == ""  # no hidden multiplier
        assert cb.get_ylabel() in ("largest normal force [N]", "Φ (−1 along the normals, 0 on the cone edge)")
    lo, hi = panels[0].get_xlim()
    assert 1.5 < lo < 2.6 and 8 < hi < 9.5  # centimetres (2.6 … 8 cm), not metres
    legends = [t.get_text() for a in panels if a.get_legend() for t in a.get_legend().get_texts()]
    assert any(t.startswith("no feasible plan") for t in legends)

    fig = fingers_figure(table, stages, 3, 7.5, ["thumb", "index", "middle"], keys=["radius", "friction"])
    FigureCanvasAgg(fig).draw()
    assert [a.get_title() for a in fig.axes] == ["picking: each finger's normal force [N]",
                                                 "post_picking: each finger's normal force [N]"]
    for ax in fig.axes:
        texts = [t.get_text() for t in ax.get_legend().get_texts()]
        assert texts[:5] == ["thumb", "index", "middle", "μ 0.41", "μ 0.61"] and texts[-1] == "f_g = 7.5 N"
        assert ax.get_ylabel() == "normal force [N]" and ax.get_ylim() == (0.0, 7.875)

    n_sc = len(table) // 2
    picks = list(range(n_sc))
    fig = fronts_figure(table, fronts, stages, picks)
    for s, ax in enumerate(fig.axes):
        texts = [t.get_text() for t in ax.get_legend().get_texts()]
        assert len(texts) == n_sc  # every scenario accounted for, an infeasible one included
        assert all(t.startswith("r ") and " cm, μ " in t for t in texts)
        assert all("σ_min(G) " in t and ", ε " in t for t in texts)  # each layout's grasp quality
        rows = table[s::2]
        assert sum("no front" in t for t in texts) == sum(r["status"] != "feasible" for r in rows)

    fig = convergence_figure(table, fronts, stages)
    labels = [ln.get_label() for ln in fig.axes[0].get_lines()]
    assert labels and all(lab.startswith("r ") and " cm, μ " in lab for lab in labels)


def test_figures_drawn_by_worker_processes_are_the_files_the_sweep_wrote(reference, tmp_path):
    """The sweep's figures drawn by two drawing processes, byte for byte those the sweep drew itself."""
    from types import SimpleNamespace

    import numpy as np
    import pyarrow.parquet as pq

    from jaxgrasp.pipeline.config import load_config
    from jaxgrasp.plot_workers import PlotWorkers
    from jaxgrasp.plots import sweep_plots

    cfg, d = reference
    z = np.load(d / "ref" / "fronts.npz")
    res = SimpleNamespace(front_objectives=z["objectives"], front_mask=z["mask"], best_psi=z["best_psi"])
    workers = PlotWorkers.start(2)
    try:
        assert len(workers) == 2
        written = sweep_plots(tmp_path, pq.read_table(d / "ref" / "forces.parquet"), res, load_config(cfg), workers)
    finally:
        workers.close()
    names = sorted(p.name for p in (d / "ref").glob("sweep_*.png"))
    assert sorted(p.name for p in written) == names and len(names) == 4
    for name in names:
        assert (tmp_path / name).read_bytes() == (d / "ref" / name).read_bytes(), name


def test_a_job_whose_drawing_process_is_gone_or_failed_runs_in_the_caller():
    """Results in the jobs' order; a dead process's jobs run here, and a job that fails there raises here."""
    import operator

    from jaxgrasp.plot_workers import PlotWorkers

    workers = PlotWorkers.start(2)
    try:
        assert workers.run([(operator.add, (i, 1)) for i in range(5)]) == [1, 2, 3, 4, 5]
        with pytest.raises(ValueError, match="invalid literal"):
            workers.run([(operator.add, (1, 1)), (int, ("not a number",))])
        for p in workers._procs:
            p.kill()
            p.wait()
        assert workers.run([(operator.mul, (i, 2)) for i in range(3)]) == [0, 2, 4]
    finally:
        workers.close()


def test_a_robust_sweep_resumes_with_its_unchanged_config_and_chunk_0_is_refused(tmp_path):
    """The manifest compares as JSON reads it back (the robust margins a list, not a tuple)."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(CONFIG.replace("CHUNK", "8").replace("num = 4", "num = 2") + "[robust]\nfriction_rel_error = 0.1\n"
                   "wrench_margin = [0.1, 0.1, 0, 0, 0, 0]\nsamples = 12\n")
    out = tmp_path / "out"
    assert run([str(cfg), "--out", str(out), "--quiet"]).returncode == 0
    before = read(out)
    r = run([str(cfg), "--out", str(out), "--resume", "--quiet"])
    assert r.returncode == 0, r.stderr
    assert read(out) == before
    for flag, where in ((["--chunk", "0"], "--chunk = 0"), ([], "[sweep] chunk = 0")):
        bad = tmp_path / "bad.toml"
        bad.write_text(cfg.read_text().replace("chunk = 8", "chunk = 8" if flag else "chunk = 0"))
        r = run([str(bad), "--out", str(tmp_path / "new"), *flag])
        assert r.returncode == 2 and where in r.stderr and "must be an integer >= 1" in r.stderr
        assert not (tmp_path / "new").exists()


def _synthetic(radii, frictions, stages=("hold", "pull", "carry"), loads=(0.0, -5.0, 1.0)):
    """A forces table without a solver: forces grow with the radius; the pull is infeasible below μ 0.5."""
    rows = []
    for r in radii:
        for mu in frictions:
            for name, load in zip(stages, loads):
                ok = name != "pull" or mu >= 0.5
                rows.append({"radius": r, "friction": mu, "mass": 900 * 4.19 * r ** 3, "grasp_limit": 7.5,
                             "manipulation_limit": 3.5, "min_normal": 1.0, "stage": name,
                             "status": "feasible" if ok else "infeasible", "wx": 0.0, "wy": 0.0, "wz": load, "tx": 0.0,
                             "ty": 0.0, "tz": 0.0, "phi": -1.0 if load == 0 else -0.2 - mu * r,
                             **{f"fz_{i}": (1.0 + 50 * r * i if load else 1.0) if ok else float("nan")
                                for i in (1, 2, 3)}})
    return rows


def test_a_large_grids_cells_without_a_plan_are_grey_cells_and_the_others_keep_their_colour():
    """On a heat map of more than ANNOTATE_CELLS cells, a cell without a feasible plan is drawn grey, the size of its
    cell (crosses would cover their neighbours), and counted in the legend; a feasible cell keeps its force's colour.
    Read from the rendered pixels at the cells' centres."""
    import numpy as np
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import to_rgb

    from jaxgrasp.plots import ANNOTATE_CELLS, NO_PLAN_GREY, _varying, maps_figure

    radii, frictions = np.linspace(0.03, 0.06, 12), np.linspace(0.3, 0.75, 10)
    assert len(radii) * len(frictions) > ANNOTATE_CELLS
    grid = _synthetic(radii, frictions)
    fig = maps_figure(grid, ["hold", "pull", "carry"], 3, 7.5, _varying(grid, derived=("mass",)))
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    pixels = np.asarray(canvas.buffer_rgba())[..., :3] / 255.0
    pull = next(a for a in fig.axes if a.get_title().startswith("pull: largest normal force"))
    legend = pull.get_legend().get_window_extent()

    def colour(r, mu):
        px, py = pull.transData.transform((r * 100, mu))
        return None if legend.contains(px, py) else pixels[int(round(pixels.shape[0] - py)), int(round(px))]

    n_bad, seen = 0, 0
    for r in radii:
        for mu in frictions:
            n_bad += mu < 0.5
            c = colour(r, mu)
            if c is None:  # under the legend
                continue
            seen += 1
            if mu < 0.5:  # the pull is infeasible there
                assert np.allclose(c, to_rgb(NO_PLAN_GREY), atol=0.02)
            else:  # its largest normal force, 1 + 150 r, on the 0 … 7.5 N scale
                want = colormaps["viridis"]((1 + 150 * r) / 7.5)[:3]
                assert np.allclose(c, want, atol=0.03)
    assert seen > 100
    assert [t.get_text() for t in pull.get_legend().get_texts()] == [f"no feasible plan ({n_bad})"]
    carry = next(a for a in fig.axes if a.get_title().startswith("carry: largest normal force"))
    assert carry.get_legend() is None  # every cell feasible


def test_every_sweep_figure_answers_what_forces_for_which_fruit():
    """The figures of a 2-D grid, a 1-D sweep and a random sample: panels, labels, legends and scales."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from jaxgrasp.plots import _varying, fingers_figure, maps_figure

    stages = ["hold", "pull", "carry"]
    grid = _synthetic([0.03, 0.04, 0.05], [0.41, 0.61])
    keys = _varying(grid, derived=("mass",))
    assert keys == ["radius", "friction"]
    fig = maps_figure(grid, stages, 3, 7.5, keys)
    FigureCanvasAgg(fig).draw()
    panels = [a for a in fig.axes if a.get_label() != "<colorbar>"]
    titles = [a.get_title() for a in panels]
    # the hold has no load: left out; Φ varies in both loaded stages: a second row
    assert titles == ["pull: largest normal force [N] (0 … f_g)", "carry: largest normal force [N] (0 … f_g)",
                      "pull: Φ; |Φ| < 0.001 shown as 0 (on the cone edge)",
                      "carry: Φ; |Φ| < 0.001 shown as 0 (on the cone edge)"]
    values = [t.get_text() for t in panels[1].texts]
    assert values == ["5.5", "7", "8.5"] * 2  # each cell's largest normal force, 1 + 150 r, per friction
    assert len(panels[0].texts) == 3  # the pull's three feasible cells; the rest crossed, counted
    legend = [t.get_text() for t in panels[0].get_legend().get_texts()]
    assert legend == ["no feasible plan (3)"]
    flat = [dict(r, phi=-0.3) for r in grid]
    fig = maps_figure(flat, stages, 3, 7.5, keys)
    assert len([a for a in fig.axes if a.get_label() != "<colorbar>"]) == 2  # Φ the same everywhere: no Φ row

    line = _synthetic([0.03, 0.04, 0.05, 0.06], [0.61])
    keys = _varying(line, derived=("mass",))
    assert keys == ["radius"] and maps_figure(line, stages, 3, 7.5, keys) is None  # one input: no heat map
    fig = fingers_figure(line, stages, 3, 7.5, ["thumb", "index", "middle"], keys)
    assert len(fig.axes) == 2 and all(a.get_xlabel() == "fruit radius [cm]" for a in fig.axes)
    assert [len(a.get_lines()) for a in fig.axes] == [3 + 1, 3 + 1]  # a line per finger, and f_g
    x = fig.axes[0].get_lines()[0].get_xdata()
    assert list(x) == pytest.approx([3.0, 4.0, 5.0, 6.0])  # centimetres, in order

    import numpy as np

    rng = np.random.default_rng(0)
    rand = [r for i in range(30) for r in _synthetic([rng.uniform(0.03, 0.06)], [rng.uniform(0.4, 0.8)])]
    keys = _varying(rand, derived=("mass",))
    assert maps_figure(rand, stages, 3, 7.5, keys) is None  # not a grid
    fig = fingers_figure(rand, stages, 3, 7.5, None, keys)
    bars = [a for a in fig.axes if a.get_label() == "<colorbar>"]
    assert len(bars) == 1 and bars[0].get_ylabel() == "friction μ"


def test_the_modules_a_run_needs_after_its_solver_are_imported_ahead_where_cores_are_spare():
    """jaxgrasp.prefetch, in a fresh process: with four cores or more the thread imports the modules (a name that is
    not there is passed over); with fewer it starts nothing."""
    code = (
        "import sys\n"
        "import jaxgrasp.prefetch as p\n"
        "p.available_cpus = lambda: 2\n"
        "assert p.start() is None\n"
        "p.available_cpus = lambda: 8\n"
        "names = ('no_such_module_here',) + p.AFTER_THE_SOLVER\n"
        "assert not any(n in sys.modules for n in p.AFTER_THE_SOLVER)\n"
        "t = p.start(names)\n"
        "t.join(60)\n"
        "print(not t.is_alive() and all(n in sys.modules for n in p.AFTER_THE_SOLVER))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "True", r.stderr[-2000:]
