"""Write the four research notebooks from the cell sources below (run: python notebooks/make_notebooks.py).

Each notebook starts with one parameter cell. ``JAXGRASP_NOTEBOOK_SMALL=1`` (what the tests set) shrinks
every size so that CI executes all four in a few minutes; by default they run at sizes a CPU laptop
finishes in a few minutes each.
"""

from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent

PARAMS = '''# Parameters: the one cell to edit to scale this notebook up (or down).
import os
SMALL = os.environ.get("JAXGRASP_NOTEBOOK_SMALL") == "1"  # the tests set this
'''

SETUP = '''import numpy as np, jax, jax.numpy as jnp
import matplotlib.pyplot as plt
from pathlib import Path
ROOT = Path.cwd() if (Path.cwd() / "experiments").exists() else Path.cwd().parent  # run from the repo or notebooks/
'''

NB1 = [
    ("md", """# Seed 1's peach, step by step

Seed 1 picks a peach (r = 0.031 m: the seed prints 0.062 m, its diameter; m = 0.112 kg, μ = 0.51, bruise limits f_g = 7.5 N normal and
f_m = 3.5 N tangential) with three fingers, in three stages: hold (w = 0), twist-and-pull
(w = (0, −3, −5.2, 0, −0.1, −0.17)) and carry (w = (0, 0, 1.12, 0, 0, 0)). For each stage jaxgrasp finds
the contact forces f (three per finger, in each contact's frame: two tangential, then the normal f_z) that

* balance the wrench exactly: G f = w, with G the grasp matrix;
* stay in every friction cone ‖f_t‖ ≤ μ f_z, under the bruise limits f_z ≤ f_g and ‖f_t‖ ≤ f_m;
* minimise the squeeze Ψ = Σ f_z² and the stability objective Φ (below), as a Pareto front (NSGA-II).

The convex optimum Ψ* of the same problem (an SOCP solved by Clarabel) certifies how close the
evolutionary answer is."""),
    ("code", PARAMS + '''POPULATION = 40 if SMALL else 120
GENERATIONS = 100 if SMALL else 2000  # the seed's settings: 120 × 2000
'''),
    ("code", SETUP + '''from jaxgrasp.pipeline.config import load_config
from jaxgrasp.pipeline.solve import Settings, build_scenarios, solve_batch
from dataclasses import replace

cfg = load_config(ROOT / "experiments" / "peach_fixed.toml")
cfg = replace(cfg, solver=replace(cfg.solver, population=POPULATION, generations=GENERATIONS))
scen, spec = build_scenarios(cfg)
res, rows, seconds = solve_batch(scen, spec, Settings.from_config(cfg), seed=0)
names = [s.name for s in cfg.stages]
for n, r, psi in zip(names, rows.to_pylist(), res.evaluation.objectives[:, 0]):
    print(f"{n:13s} {r['status']:9s} Ψ = {psi:8.4f} N²   Ψ* = {r['psi_star']:8.4f} N²   gap = {100 * r['gap']:.4f} %")
print(f"{seconds:.1f} s including compilation")'''),
    ("md", """## The Pareto fronts

Each point is one feasible force set. Left is gentler (less squeeze), lower is more stable. The dashed
line is the certified optimum Ψ*: no feasible force set lies left of it."""),
    ("code", '''fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
for ax, n, F, m, r in zip(axes, names, res.front_objectives, res.front_mask, rows.to_pylist()):
    F = F[m]
    ax.plot(F[:, 0], F[:, 1], ".", ms=4)
    if np.isfinite(r["psi_star"]):
        ax.axvline(r["psi_star"], color="k", ls="--", lw=0.8, label="Ψ* (SOCP)")
    ax.set(title=n, xlabel="Ψ = Σ f_z² [N²]", ylabel="Φ")
    ax.legend(fontsize=8)
fig.tight_layout()'''),
    ("md", """## What Φ means

For each contact, β is the angle between the force and the contact normal, and α = atan μ is the cone's
half-angle. Φ is the mean over contacts of (β − α)/(β + α). It is −1 when the force points straight
along the normal, as far from slipping as possible, and 0 when the force sits on the cone's edge, about to
slip. The min-Ψ answer squeezes just hard enough, so its forces sit on the cone edge (Φ ≈ 0). Points
further along the front trade squeeze for margin.

Below: the picking stage's forces drawn on the sphere, with each contact's friction cone."""),
    ("code", '''from jaxgrasp.model.contact import contact_pos, contact_frame
s = names.index("picking")
R = float(scen.radius[s])
lat, lon = res.evaluation.lat[s], res.evaluation.lon[s]
p = np.asarray(contact_pos(R, lat, lon))
f = np.asarray(res.evaluation.force_fruit[s])
fig = plt.figure(figsize=(6, 6))
ax = fig.add_subplot(projection="3d")
u, v = np.mgrid[0:2 * np.pi:30j, 0:np.pi:15j]
ax.plot_wireframe(R * np.cos(u) * np.sin(v), R * np.sin(u) * np.sin(v), R * np.cos(v), color="0.8", lw=0.5)
scale = R / 8
mu = float(scen.friction[s])
for i in range(len(p)):
    # The force finger i applies, drawn arriving at its contact from outside (as the finger pushes), and
    # the friction cone of the directions it may take, drawn the same way: apex at the contact, opening outward.
    ax.quiver(*(p[i] - scale * f[i]), *(scale * f[i]), color="tab:red")
    Rf = np.asarray(contact_frame(lat[i], lon[i]))  # columns: t1, t2, z = −n (into the fruit)
    for a in np.linspace(0, 2 * np.pi, 16, endpoint=False):
        d = Rf @ np.array([mu * np.cos(a), mu * np.sin(a), 1.0])  # an allowed force direction (pointing in)
        ax.plot(*np.stack([p[i], p[i] - 1.5 * scale * d / np.linalg.norm(d)]).T, color="tab:blue", lw=0.5)
ax.set_title("picking: the fingers' forces (red) inside their friction cones (blue)")
# equal axes, so that the sphere is drawn round: one range for x, y and z, and a cubic box
lim = max(abs(v) for get in (ax.get_xlim, ax.get_ylim, ax.get_zlim) for v in get())
ax.set_xlim(-lim, lim); ax.set_ylim(-lim, lim); ax.set_zlim(-lim, lim)
ax.set_box_aspect((1, 1, 1))
ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.set_zlabel("z [m]")'''),
    ("md", """## The certificate

`jaxgrasp.solvers.certificate.certify` solves the same stage as a convex SOCP (minimise Ψ subject to equilibrium,
the cones and the limits). It returns Ψ*, or a diagnosis when the stage is infeasible."""),
    ("code", '''from jaxgrasp.solvers.certificate import certify
from jaxgrasp.model.layout import layout_grasp
_, _, G = layout_grasp(scen.radius[s], lat, lon)
fg, fm = float(scen.grasp_limit[s]), float(scen.manipulation_limit[s])  # the config's bruise limits
c = certify(np.asarray(G, float), np.asarray(scen.wrench[s], float), mu, fg, fm)
print(c.status, "Ψ* =", c.psi_star, "N²")
print("normal forces of the convex optimum:", np.round(c.force_contact[:, 2], 4), "N")
print("normal forces NSGA-II chose:        ", np.round(np.asarray(res.evaluation.force_contact[s][:, 2]), 4), "N")'''),
    ("md", """## Now your fruit

The cell below solves the same three stages for another fruit. Put in your own measurements (and, in a
config file, your own stage wrenches: docs/your_fruit.md derives them from the motion)."""),
    ("code", '''# Your fruit: its radius (m), mass (kg), friction against the fingertip rubber, and bruise limits (N).
# Measured values for an apple (docs/your_fruit.md says how to measure each); replace them with yours.
MY_FRUIT = dict(radius=0.04, mass=0.18, friction=0.6, grasp_limit=10.0, manipulation_limit=4.0)
import tomllib
from jaxgrasp.pipeline.config import parse_config
mine = tomllib.loads((ROOT / "experiments" / "peach_fixed.toml").read_text())
mine["fruit"].update(MY_FRUIT)
mine["stages"][2]["wrench"] = [0, 0, 0, 0, 0, 0]; mine["stages"][2]["include_gravity"] = True  # carry: its own weight
mine["solver"].update(population=POPULATION, generations=GENERATIONS)
cfg_mine = parse_config(mine)
scen_m, spec_m = build_scenarios(cfg_mine)
res_m, rows_m, _ = solve_batch(scen_m, spec_m, Settings.from_config(cfg_mine), seed=0)
for n, r, f in zip([st.name for st in cfg_mine.stages], rows_m.to_pylist(), res_m.evaluation.force_contact):
    print(f"{n:13s} {r['status']:9s} normal forces {np.round(np.asarray(f)[:, 2], 3)} N  {r['reason']}")'''),
]

NB2 = [
    ("md", """# Sweep analysis: where peaches become ungraspable

A sweep solves many fruits at once: here a grid of radius × friction, for all three stages. Mass follows
the radius at 900 kg/m³. We read the table that `jaxgrasp sweep` writes and ask three questions:

1. Which sizes and frictions are infeasible, and why?
2. How does the minimum squeeze grow with the wrench and fall with friction?
3. How sensitive is a plan to friction uncertainty?"""),
    ("code", PARAMS + '''RADII = 4 if SMALL else 8
FRICTIONS = [0.41, 0.61] if SMALL else [0.35, 0.41, 0.51, 0.61, 0.7]
POPULATION, GENERATIONS = (24, 60) if SMALL else (80, 400)
'''),
    ("code", SETUP + '''import tempfile, tomllib, csv
from jaxgrasp.pipeline.config import parse_config
from jaxgrasp.pipeline.sweep import run_sweep

src = tomllib.loads((ROOT / "experiments" / "peach_sweep.toml").read_text())
# This notebook studies the min-Ψ optimum itself: the main job's [robust] section is left out.
src.pop("robust", None)
src["fruit"]["min_normal"] = 0.0
src["solver"].update(population=POPULATION, generations=GENERATIONS)
src["sweep"].update(radius={"start": 0.026, "stop": 0.08, "num": RADII}, friction=FRICTIONS, chunk=32)
out = Path(tempfile.mkdtemp()) / "sweep"
summary = run_sweep(parse_config(src), out, log=lambda *a: None)
print(summary["counts"], f"{summary['seconds']['total_this_run']:.0f} s")
rows = list(csv.DictReader(open(out / "forces.csv")))
rows[0].keys()'''),
    ("code", '''stages = list(dict.fromkeys(r["stage"] for r in rows))
fig, axes = plt.subplots(1, len(stages), figsize=(4.2 * len(stages), 3.5), sharey=True)
code = {"feasible": 0, "unsolved": 1, "infeasible": 2}
for ax, st in zip(axes, stages):
    rs = [r for r in rows if r["stage"] == st]
    x = [float(r["radius"]) * 100 for r in rs]; y = [float(r["friction"]) for r in rs]
    c = [code[r["status"]] for r in rs]
    ax.scatter(x, y, c=c, cmap="RdYlGn_r", vmin=0, vmax=2, s=60)
    ax.set(title=st, xlabel="radius [cm]")
axes[0].set_ylabel("friction μ")
fig.suptitle("green: feasible, red: infeasible")
fig.tight_layout()
for r in rows:
    if r["status"] == "infeasible":
        print(f"r = {float(r['radius']) * 100:.1f} cm, μ = {r['friction']}, {r['stage']}: {r['reason']}"); break'''),
    ("md", """## Minimum squeeze against wrench and friction

For the picking stage we scale the wrench and re-solve one peach (r = 3.1 cm) with the convex
certificate alone, which is exact and fast for a fixed layout."""),
    ("code", '''from jaxgrasp.solvers.certificate import certify
from jaxgrasp.model.layout import layout_grasp
lat = np.zeros(3); lon = np.deg2rad([0, 120, 240])
_, _, G = layout_grasp(0.031, jnp.asarray(lat), jnp.asarray(lon))
G = np.asarray(G, float)
w0 = np.array([0, -3, -5.2, 0, -0.1, -0.17])
scales = np.linspace(0.1, 1.6, 6 if SMALL else 16)
fig, ax = plt.subplots(figsize=(5, 3.5))
for mu in FRICTIONS:
    psi = [certify(G, k * w0, mu, src["fruit"]["grasp_limit"], src["fruit"]["manipulation_limit"]).psi_star
           for k in scales]
    ax.plot(scales, psi, "o-", label=f"μ = {mu}")
ax.set(xlabel="wrench scale (1 = seed 1's picking wrench)", ylabel="Ψ* [N²] (nan: infeasible)")
ax.legend(fontsize=8)'''),
    ("md", """## Friction uncertainty

A plan made for μ = 0.51 may meet a peach with less friction. Take each feasible picking plan from the
sweep and check its forces against cones of μ·(1 − δ)."""),
    ("code", '''picks = [r for r in rows if r["stage"] == "picking" and r["status"] == "feasible"]
deltas = np.linspace(0, 0.3, 7)
still = []
for d in deltas:
    ok = 0
    for r in picks:
        mu = float(r["friction"]) * (1 - d)
        ft = [np.hypot(float(r[f"fx_{i}"]), float(r[f"fy_{i}"])) for i in (1, 2, 3)]
        fz = [float(r[f"fz_{i}"]) for i in (1, 2, 3)]
        ok += all(t <= mu * z + 1e-6 for t, z in zip(ft, fz))
    still.append(100 * ok / max(len(picks), 1))
fig, ax = plt.subplots(figsize=(5, 3.2))
ax.plot(100 * deltas, still, "o-")
ax.set(xlabel="friction lower than planned by [%]", ylabel="plans still in every cone [%]")'''),
    ("md", """Min-Ψ plans sit on the cone edge, so any loss of friction breaks them. A `[robust]` section
(docs/config.md) makes the plan hold for every μ down to μ(1 − δ), for a box of disturbance wrenches
and for sampled placement errors; notebook 4 validates such plans in MJX."""),
    ("md", """## Now your fruit

Sweep around your own fruit: the sizes you meet in the field, at the frictions you measured."""),
    ("code", '''# Your fruit: its radius (m), mass (kg), friction against the fingertip rubber, and bruise limits (N).
# Measured values for an apple (docs/your_fruit.md says how to measure each); replace them with yours.
MY_FRUIT = dict(radius=0.04, mass=0.18, friction=0.6, grasp_limit=10.0, manipulation_limit=4.0)
mine = tomllib.loads((ROOT / "experiments" / "peach_sweep.toml").read_text())
mine.pop("robust", None)  # the min-Ψ plans, as above (docs/your_fruit.md plans robust ones for the hand)
mine["fruit"].update(MY_FRUIT, min_normal=0.0)
r0 = MY_FRUIT["radius"]
mine["sweep"] = {"radius": {"start": 0.85 * r0, "stop": 1.15 * r0, "num": 3 if SMALL else 7},
                 "friction": [MY_FRUIT["friction"]], "chunk": 32,
                 "density": MY_FRUIT["mass"] / (4 / 3 * np.pi * r0**3)}
mine["solver"].update(population=POPULATION, generations=GENERATIONS)
out_m = Path(tempfile.mkdtemp()) / "mine"
print(run_sweep(parse_config(mine), out_m, log=lambda *a: None)["counts"])
for r in csv.DictReader(open(out_m / "forces.csv")):
    print(f"r {float(r['radius']) * 100:.2f} cm  {r['stage']:13s} {r['status']:9s} {r['reason'][:70]}")'''),
]

NB3 = [
    ("md", """# Seed 2: minimum normal force with adaptive DE

Seed 2 plans a three-finger grasp of a 0.1 kg sphere under gravity alone, with μ = 0.3, searching the
contact positions as well as the forces. jaxgrasp's JADE (adaptive DE) solves it as a scalar problem:
Ψ plus Deb's feasibility rules. We look at the layout it finds, its convergence, and two grasp-quality
maps over the sphere: σ_min(G), the smallest singular value, and Ferrari–Canny's ε."""),
    ("code", PARAMS + '''SEEDS = 2 if SMALL else 8
GENERATIONS = 60 if SMALL else 300
GRID = 12 if SMALL else 36
'''),
    ("code", SETUP + '''import sys; sys.path.insert(0, str(ROOT))
from experiments.seed2_min_normal import POP, scenario
from jaxgrasp.solvers import ade
from jaxgrasp.model import problem as P

sc, spec = scenario()
eq = P.prepare(sc)
lo, hi = P.bounds(sc, spec)
jade = ade.AdaptiveDE(POP, lo.shape[0])
fit = lambda X: P.scalar_fitness(P.evaluate_population(X, sc, eq, spec), sc)
run = jax.jit(jax.vmap(lambda k: ade.run_scalar(jade, k, fit, lo, hi, jade.default_params(lo, hi),
                                                generations=GENERATIONS)))
bx, bf, hist = run(jax.random.split(jax.random.key(0), SEEDS))
best = int(np.argmin(bf))
ev = P.evaluate(bx[best], sc, eq, spec)
print("best Ψ per seed:", np.round(np.asarray(bf), 4))
print("contacts (lat, lon) in degrees:", np.round(np.degrees(np.stack([ev.lat, ev.lon], 1)), 1).tolist())
print("normal forces:", np.round(np.asarray(ev.force_contact[:, 2]), 4), "N; residual", float(ev.residual))'''),
    ("code", '''fig, ax = plt.subplots(figsize=(5, 3.2))
for h in np.asarray(hist.best_fitness):
    ax.plot(h)
ax.set(yscale="log", xlabel="generation", ylabel="best fitness (Ψ once feasible)", title="JADE convergence")'''),
    ("md", """## Quality maps

Move contact 3 over the sphere while contacts 1 and 2 stay where JADE put them, and map σ_min(G) and ε.
σ_min uses torque rows divided by the radius so that both have units of force. The optimum sits where
both are comfortably above zero."""),
    ("code", '''from jaxgrasp.model.quality import ferrari_canny, sigma_min
R = float(sc.radius)
lats = np.linspace(-1.3, 1.3, GRID); lons = np.linspace(-np.pi, np.pi, 2 * GRID)
S = np.zeros((len(lats), len(lons))); E = np.zeros_like(S)
for i, a in enumerate(lats):
    for j, b in enumerate(lons):
        la = jnp.asarray(ev.lat).at[2].set(a); lo_ = jnp.asarray(ev.lon).at[2].set(b)
        _, _, G = P.layout_grasp(sc.radius, la, lo_)
        S[i, j] = float(sigma_min(G, R))
        E[i, j] = ferrari_canny(np.asarray(G, float), 0.3, length_scale=R)
fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
for ax, M, t in zip(axes, (S, E), ("σ_min(G)", "Ferrari–Canny ε")):
    im = ax.pcolormesh(np.degrees(lons), np.degrees(lats), M, shading="auto")
    ax.plot(np.degrees(float(ev.lon[2])), np.degrees(float(ev.lat[2])), "r*", ms=12)
    ax.set(title=t + " over contact 3's position", xlabel="longitude [°]", ylabel="latitude [°]")
    fig.colorbar(im, ax=ax)
fig.tight_layout()'''),
    ("md", """## Now your fruit

The same search for your fruit under gravity alone: where should three fingers touch it?"""),
    ("code", '''# Your fruit: its radius (m), mass (kg), friction against the fingertip rubber, and bruise limits (N).
# Measured values for an apple (docs/your_fruit.md says how to measure each); replace them with yours.
MY_FRUIT = dict(radius=0.04, mass=0.18, friction=0.6, grasp_limit=10.0, manipulation_limit=4.0)
sc_m = P.make_scenario(radius=MY_FRUIT["radius"], mass=MY_FRUIT["mass"], friction=MY_FRUIT["friction"],
                       grasp_limit=MY_FRUIT["grasp_limit"], manipulation_limit=MY_FRUIT["manipulation_limit"],
                       wrench=np.zeros(6), include_gravity=True, lat=np.zeros(3), lon=np.zeros(3),
                       lat_bounds=(np.full(3, -1.4), np.full(3, 1.4)), lon_bounds=(np.full(3, -np.pi), np.full(3, np.pi)),
                       min_separation=np.deg2rad(30.0))
eq_m = P.prepare(sc_m)
lo_m, hi_m = P.bounds(sc_m, spec)
fit_m = lambda X: P.scalar_fitness(P.evaluate_population(X, sc_m, eq_m, spec), sc_m)
bx_m, bf_m, _ = jax.jit(lambda k: ade.run_scalar(jade, k, fit_m, lo_m, hi_m, jade.default_params(lo_m, hi_m),
                                                  generations=GENERATIONS))(jax.random.key(1))
ev_m = P.evaluate(bx_m, sc_m, eq_m, spec)
print("best Ψ:", float(bf_m), "N²; contacts (lat, lon) in degrees:",
      np.round(np.degrees(np.stack([ev_m.lat, ev_m.lon], 1)), 1).tolist())'''),
]

NB4 = [
    ("md", """# Validation in MuJoCo MJX, and simulated field trials

Do the planned forces hold the fruit in physics? `jaxgrasp validate` simulates every feasible row of a
solved table against its stage's own wrench (the `wx … tz` columns of `forces.csv`, gravity included):
the fruit is a free sphere, each fingertip a sphere on a slide joint pressing with the planned normal
force, and the tangential forces are whatever friction gives. `experiments/peach_trial.toml` has a
`[robust]` section, so the table below holds robust plans: one set of normal forces that balances the
stage for μ down to 0.8 μ and for sampled 1.5 mm placement errors. `jaxgrasp trial` then replays seed 1's
Table 3 on peaches with placement error and friction uncertainty."""),
    ("code", PARAMS + '''TRIALS = 4 if SMALL else 60
POPULATION, GENERATIONS = (24, 60) if SMALL else (60, 400)
'''),
    ("code", SETUP + '''import csv, json, shutil, tempfile, tomllib
from jaxgrasp.pipeline.config import parse_config
from jaxgrasp.pipeline.sweep import run_solve
from jaxgrasp.sim.validate import run_validate

src = tomllib.loads((ROOT / "experiments" / "peach_trial.toml").read_text())
src["solver"].update(population=POPULATION, generations=GENERATIONS)
K = src["contacts"]["count"]
work = Path(tempfile.mkdtemp())
run_solve(parse_config(src), work / "solve", log=lambda *a: None)
v = run_validate(work / "solve", log=lambda *a: None)
print({k: v[k] for k in ("simulated", "held", "mean_abs_fz_error_N")})
val = list(csv.DictReader(open(work / "solve" / "validation.csv")))
for r in val:
    print(r["stage"], "held" if r["held"] == "True" else "dropped", f"slip {float(r['slip_mm']):.3f} mm",
          "planned", [round(float(r[f"planned_fz_{i}"]), 3) for i in range(1, K + 1)],
          "simulated", [round(float(r[f"sim_fz_{i}"]), 3) for i in range(1, K + 1)])'''),
    ("md", """The check is against the stage, not against the plan, so it can fail: the same table with every
force scaled to 30 % must drop the fruit."""),
    ("code", '''shutil.copytree(work / "solve", work / "low")
rows = list(csv.DictReader(open(work / "solve" / "forces.csv")))
for r in rows:
    for c in r:
        if c.rsplit("_", 1)[0] in ("fx", "fy", "fz", "fruit_fx", "fruit_fy", "fruit_fz"):
            r[c] = str(0.3 * float(r[c]))
with open(work / "low" / "forces.csv", "w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(rows[0])); w.writeheader(); w.writerows(rows)
low = run_validate(work / "low", log=lambda *a: None)
print(f"at 30 %: held {low['held']} of {low['simulated']}")
for f in low["failed"]:
    print(" ", f["stage"], f["failure"])'''),
    ("code", '''from IPython.display import Image, display
display(Image(filename=str(work / "solve" / "validation.png")))'''),
    ("md", """## Simulated field trials

Each trial is one peach (diameter 2.6–8 cm, seed 1's range) picked through all three stages by each mode:
the robust plans, the min-Ψ plans × 1.25 and a constant 6 N, each sent as FORCE_SET thresholds to a hand
that closes as `jaxgrasp_hand.closing` models the RH56 (the fingers overshoot their thresholds with the
closing speed and then hold where they stopped), and position control 1 mm past contact. A robust plan the
driver would refuse is counted as refused, not run. Success means the fruit was held through every stage.
Non-destructive means the true peak normal force stayed under f_g and the peak tangential force under f_m."""),
    ("code", '''from jaxgrasp.sim.trial import run_trial
src["trial"].update(trials=TRIALS, batch=3 * TRIALS if SMALL else 90)
if SMALL:
    src["trial"].update(stage_s=0.05)
s = run_trial(parse_config(src), work / "trial", log=lambda *a: None)
print((work / "trial" / "trials.md").read_text())'''),
    ("code", '''display(Image(filename=str(work / "trial" / "trials.png")))'''),
    ("md", """## Now your fruit

A robust plan for your fruit, checked in MJX against each stage (the trial's five fingertips and
uncertainty; docs/your_fruit.md goes on from here to a force table and the hand)."""),
    ("code", '''# Your fruit: its radius (m), mass (kg), friction against the fingertip rubber, and bruise limits (N).
# Measured values for an apple (docs/your_fruit.md says how to measure each); replace them with yours.
MY_FRUIT = dict(radius=0.04, mass=0.18, friction=0.6, grasp_limit=10.0, manipulation_limit=4.0)
mine = json.loads(json.dumps(src))
mine["fruit"].update(MY_FRUIT)
mine.pop("trial")
run_solve(parse_config(mine), work / "mine", log=lambda *a: None)
v_m = run_validate(work / "mine", log=lambda *a: None)
print(f"held {v_m['held']} of {v_m['simulated']} stages")
for r in csv.DictReader(open(work / "mine" / "forces.csv")):
    print(f"{r['stage']:13s} {r['status']:9s} normal forces", [round(float(r[f"fz_{i}"]), 3) for i in range(1, K + 1)],
          "N; robustness costs", r["robust_cost"], "× Ψ*")'''),
]


def write(name, cells):
    nb = nbf.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.cells = [nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src) for kind, src in cells]
    nbf.write(nb, HERE / name)


if __name__ == "__main__":
    for name, cells in (("01_peach_case_study.ipynb", NB1), ("02_sweep_analysis.ipynb", NB2),
                        ("03_seed2_min_normal_de.ipynb", NB3), ("04_validation_and_trials.ipynb", NB4)):
        write(name, cells)
        print("wrote", name)
