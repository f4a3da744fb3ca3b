"""Simulated field trials (`jaxgrasp trial`): physics sanity of each mode and bad input."""

import csv
import json

import pytest
from entry import call

CONFIG = """
[fruit]
radius = 0.031
mass = 0.112
friction = 0.6
grasp_limit = 7.5
manipulation_limit = 3.5
[contacts]
count = 3
lat_deg = [0.0, 0.0, 0.0]
lon_deg = [0.0, 120.0, 240.0]
[[stages]]
name = "hold"
wrench = [0, 0, 0, 0, 0, 0]
include_gravity = true
[[stages]]
name = "pull"
wrench = [0, -1.0, -1.0, 0, 0, 0]
[robust]
friction_rel_error = 0.1
closing_speed = 100
[solver]
population = 16
generations = 40
[trial]
trials = 3
radius = [0.03, 0.035]
placement_error_mm = 0.0
friction_rel_error = 0.0
stiffness_n_per_mm = [5.0, 5.0]
closing_speed = 100
first_close_s = 0.2
close_s = 0.1
stage_s = 0.06
ramp_s = 0.02
batch = 16
"""


def run(args):
    """`jaxgrasp trial ARGS`, its entry point called in this process."""
    from jaxgrasp.cli import main

    return call(main, ["trial", *args])


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    d = tmp_path_factory.mktemp("trial")
    (d / "c.toml").write_text(CONFIG)
    r = run([str(d / "c.toml"), "--out", str(d / "out")])
    assert r.returncode == 0, r.stderr
    return d / "out", r.stdout


def test_outputs_and_table3_report(trial):
    out, stdout = trial
    rows = list(csv.DictReader(open(out / "trials.csv")))
    assert len(rows) == 12 and [r["mode"] for r in rows[:4]] == ["robust", "optimised", "constant", "position"]
    s = json.loads((out / "trials.json").read_text())
    assert set(s["modes"]) == {"robust", "optimised", "constant", "position"}
    assert all(set(m) >= {"success", "non_destructive", "refused"} for m in s["modes"].values())
    md = (out / "trials.md").read_text()
    assert "seed 1: trials" in md and "| constant | 3 |" in md and "97.8" in md  # beside seed 1's Table 3
    assert s["robust_psi_ratio_median"] > 1.0  # robustness costs squeeze
    assert (out / "trials.png").stat().st_size > 1000


def test_each_mode_presses_what_it_should_without_errors(trial):
    """No placement or friction error, a light fruit, a gentle load: every mode holds, at its own force."""
    out, _ = trial
    rows = list(csv.DictReader(open(out / "trials.csv")))
    for r in rows:
        assert r["success"] == "True", r
        assert float(r["max_slip_mm"]) < 1.0
    k = 1.048 + (3.112 - 1.048) * 75 / 975  # SPEC §9's overshoot at speed 100, affine between the public points
    u = round((6.0 + 0.41) / 0.00748)  # the 6 N threshold on the simulated hand's calibration
    for r in (r for r in rows if r["mode"] == "constant"):
        # the 6 N threshold overshoots to k·u units, within the sensor's ±30 units; the light load adds little
        stop = 0.00748 * k * u - 0.41
        assert stop - 0.25 < float(r["peak_normal_N"]) < stop + 0.25 + 0.5, r
    for r in (r for r in rows if r["mode"] == "position"):
        assert 3.5 < float(r["peak_normal_N"]) < 7.5  # 5 N/mm × 1 mm, plus the load
    for r in (r for r in rows if r["mode"] in ("optimised", "robust")):
        assert r["plan_status"] == "feasible;feasible" and r["refused"] == "False"
        assert float(r["peak_normal_N"]) < 6.0  # the plan squeezes less than the constant mode
        assert float(r["peak_normal_N"]) < 7.5  # and its overshoot stays below the bruise limit


def test_a_plan_the_driver_would_refuse_is_counted_refused_not_capped(tmp_path):
    """Robust plans made for speed 100 closed at speed 1000: the driver refuses a table planned for a slower
    speed, so every pick is refused (none simulated) and none succeeds."""
    cfg = tmp_path / "c.toml"
    trial_part = CONFIG.index("[trial]")
    cfg.write_text(CONFIG[:trial_part] + CONFIG[trial_part:].replace("closing_speed = 100",
                                                                     'closing_speed = 1000\nmodes = ["robust"]'))
    r = run([str(cfg), "--out", str(tmp_path / "o")])
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "o" / "trials.json").read_text())["modes"]["robust"]
    assert s["refused"] == 100.0 and s["success"] == 0.0
    rows = list(csv.DictReader(open(tmp_path / "o" / "trials.csv")))
    assert all(r["refused"] == "True" and r["failed_stage"] == "refused" for r in rows)


@pytest.mark.parametrize("edit, msg", [
    ("trials = 3", "trials = 0", ),
    ("radius = [0.03, 0.035]", "radius = [0.035, 0.03]"),
    ("stage_s = 0.06", "stage_s = 0.06\nspeed = 3"),
    ("closing_speed = 100\nfirst_close_s", "closing_speed = 0\nfirst_close_s"),
    ("lon_deg = [0.0, 120.0, 240.0]", "lon_deg = [0.0, 120.0, 240.0]\nsearch = true"),
])
def test_bad_trial_config(tmp_path, edit, msg):
    cfg = tmp_path / "c.toml"
    cfg.write_text(CONFIG.replace(edit, msg))
    r = run([str(cfg), "--out", str(tmp_path / "o")])
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "[trial]" in r.stderr or "[contacts]" in r.stderr


def test_a_stage_load_raises_the_held_fingers_forces_by_at_most_the_robust_plans_load_headroom():
    """The closing hand holds its fingers where they stopped, so the picking load changes their normal forces.
    In the simulated hand (MJX), the change follows the least-norm share of the load, G⁺w, finger by finger,
    and stays below it: robust plans' ``load_headroom`` (the largest positive part) covers it."""
    import tomllib
    from pathlib import Path

    import jax.numpy as jnp
    import numpy as np

    from jaxgrasp.model.uncertainty import RobustSpec, load_increase, realisations
    from jaxgrasp.pipeline.config import parse_config
    from jaxgrasp.pipeline.sweep import build_rows
    from jaxgrasp.sim import trial as T
    from jaxgrasp.sim.scene import SimOptions, batch_models

    src = tomllib.loads((Path(__file__).resolve().parents[1] / "experiments" / "peach_trial.toml").read_text())
    src["trial"].update(trials=2, placement_error_mm=0.0, friction_rel_error=0.0, radius=[0.03, 0.035],
                        stiffness_n_per_mm=[4.0, 7.0])
    cfg = parse_config(src)
    to = T.trial_options(cfg)
    fr = T.draw(cfg, to)
    fr["drift"][:] = 0.0
    lat, lon = np.zeros((2, 5)), np.tile(np.radians(cfg.contacts.lon_deg), (2, 1))
    sim = SimOptions()
    fn, _, _, ends = T.rollout_fn(sim, to, 5, 3)
    mx, dx = batch_models([dict(radius=fr["radius"][t], mass=fr["mass"][t], friction=fr["friction"][t],
                                centre=fr["centre"][t], **sc) for t, sc in enumerate(T._scenes(cfg, fr, lat, lon, 0.005))],
                          sim)
    scen, _ = build_rows(cfg, [dict(radius=float(r), mass=float(m)) for r, m in zip(fr["radius"], fr["mass"])])
    W = np.asarray(scen.wrench, float).reshape(2, 3, 6)
    a, b = T.SIM_CALIBRATION
    units = jnp.full((2, 3, 5), (4.0 - b) / a)  # 4 N thresholds in every stage
    _, normal, _ = fn(mx, dx, jnp.zeros(2, bool), units, jnp.asarray(W, jnp.float32),
                      jnp.asarray(fr["stiffness"], jnp.float32), jnp.asarray(fr["drift"], jnp.float32),
                      T.closing_args(55, sim))
    normal = np.asarray(normal)
    n_close = int(round(to.close_s / sim.timestep))
    for t in range(2):
        before, after = normal[t, ends[0] + n_close - 5], normal[t, ends[1] - 5]  # the picking stage's load off, on
        real = realisations(fr["radius"][t], lat[t], lon[t], W[t, 1], fr["friction"][t], RobustSpec())
        pred = (np.linalg.pinv(real.grasp[0]) @ real.wrench[0])[2::3]
        real0 = realisations(fr["radius"][t], lat[t], lon[t], W[t, 0], fr["friction"][t], RobustSpec())
        pred -= (np.linalg.pinv(real0.grasp[0]) @ real0.wrench[0])[2::3]  # the hold stage's share, already there
        rise = after - before
        assert np.corrcoef(rise, pred)[0, 1] > 0.9, (rise, pred)
        assert rise.max() > 0.05 and rise.max() <= load_increase(real) + 0.05, (rise, load_increase(real))


def test_the_trial_figure_has_legends_and_apart_lines_and_seed1_only_for_its_peach():
    import tomllib
    from pathlib import Path
    from types import SimpleNamespace

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from jaxgrasp.pipeline.config import parse_config
    from jaxgrasp.sim.trial import seed1_peach, trial_figure

    rng = __import__("numpy").random.default_rng(1)
    recs = [dict(mode=m, radius=float(rng.uniform(0.034, 0.046)), peak_normal_N=float(rng.uniform(2, 9)),
                 success=bool(rng.uniform() < 0.8)) for m in ("robust", "constant", "position") for _ in range(40)]
    fig = trial_figure(recs, SimpleNamespace(fruit=SimpleNamespace(grasp_limit=10.0)))
    FigureCanvasAgg(fig).draw()
    peak, success = fig.axes
    assert [t.get_text() for t in peak.get_legend().get_texts()] == ["robust", "constant", "position", "f_g = 10 N"]
    assert [t.get_text() for t in success.get_legend().get_texts()] == ["robust", "constant", "position"]
    lines = success.get_lines()
    assert len({(ln.get_linestyle(), ln.get_marker()) for ln in lines}) == 3  # coinciding lines stay apart
    x = [v for ln in lines for v in ln.get_xdata()]
    assert 3.4 <= min(x) and max(x) <= 4.6  # the bins are the trial's own radii (an apple's), in cm
    root = Path(__file__).resolve().parents[1] / "experiments"
    assert seed1_peach(parse_config(tomllib.loads((root / "peach_trial.toml").read_text())))
    assert not seed1_peach(parse_config(tomllib.loads((root / "apple.toml").read_text())))
