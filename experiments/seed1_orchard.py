"""Seed 1's orchard (its Table 3) in the simulated closing hand, before the trial judges any plan.

    python experiments/seed1_orchard.py --out runs/orchard [--trials 200] [--config experiments/peach_trial.toml]
        [--plans runs/orchard_plans] [--only-plans]

Seed 1 gives neither its closing speed nor its peaches' stiffness, the free parameters of the simulated
field (``jaxgrasp.sim.trial``; everything else is set from public facts). Each is fitted on one of the
seed's modes, on a grid, in units of the goals' tolerances (±5 points for a rate, ±10 % for a peak),
and the rest is predicted:

1. the fruit's stiffness (the mean and the half-width of a uniform range) on **position control**
   alone (1 mm past contact: its peak is the stiffness times the indentation, whatever the closing
   speed): its mean peak 6.37 N and its non-destructive rate 96.0 %;
2. the closing speed on the **constant 6 N** mode's non-destructive rate, 70.4 %, at that stiffness;
3. predicted, at both: the success rates of those two modes, the constant force's peak, every figure of
   the optimised mode (seed 1: 6.10 N, 97.8 %, 92.0 %), then robust plans made for that speed
   (``[robust] closing_speed``, their default headroom the one that speed needs);
4. robust plans against the closing speed: at each speed, plans made for it, run at it.

Plans depend only on the fruit as believed (radius, mass) and, for robust plans, on the speed they are
made for: ``--plans DIR`` keeps them (``plans_<speed>.pkl``), ``--only-plans`` makes them and stops (a
CPU's work; the simulation is a GPU's). Writes ``orchard.json`` (every run's rates and the fits) and
``orchard.md`` under ``--out``, one ``jaxgrasp trial`` output directory per run beside them.
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
import tomllib
from pathlib import Path

import numpy as np

from jaxgrasp.pipeline import outputs

HERE = Path(__file__).resolve().parent
SEED = {"optimised": dict(peak_N=6.10, non_destructive=97.8, success=92.0),
        "constant": dict(peak_N=7.72, non_destructive=70.4, success=90.0),
        "position": dict(peak_N=6.37, non_destructive=96.0, success=83.3)}


def misfit(rec, mode, keys):
    """Distance of a run's mode from seed 1's, in units of the goals' tolerances."""
    r, p = rec["modes"][mode], SEED[mode]
    tol = dict(peak_N=0.1 * p["peak_N"], non_destructive=5.0, success=5.0)
    return float(np.sqrt(sum(((r[k] - p[k]) / tol[k]) ** 2 for k in keys)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default=str(HERE / "peach_trial.toml"))
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--stiffness", default="5.5,6,6.5", help="stiffness means to fit on (N/mm)")
    ap.add_argument("--spreads", default="0.1,0.2,0.3", help="stiffness half-widths to fit on (× the mean)")
    ap.add_argument("--speeds", default="30,40,50,60,70", help="closing speeds to fit on")
    ap.add_argument("--curve", default="10,25,100,200,400", help="more closing speeds for the robust curve")
    ap.add_argument("--batch", type=int, default=None, help="picks simulated at once (default: the config's)")
    ap.add_argument("--plans", default=None, help="a folder keeping the plans (plans_<speed>.pkl)")
    ap.add_argument("--only-plans", action="store_true", help="make the plans for every speed, then stop")
    ap.add_argument("--only-fit", action="store_true", help="fit, write orchard_fit.json, then stop")
    ap.add_argument("--fitted", default=None, help="an --only-fit run's orchard_fit.json: its fit, not a new one")
    args = ap.parse_args(argv)

    from jaxgrasp.pipeline.config import parse_config
    from jaxgrasp.sim.trial import draw, plan, run_trial, trial_options

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = tomllib.loads(Path(args.config).read_text())
    src["trial"]["trials"] = args.trials
    if args.batch:
        src["trial"]["batch"] = args.batch
    quiet = lambda *a: None  # noqa: E731
    t0 = time.perf_counter()
    result = {"config": args.config, "trials": args.trials, "runs": []}
    models = {}  # the MJX models of each batch of fruit, built once

    def cfg_for(speed, stiffness, spread, modes):
        s = json.loads(json.dumps(src))
        s["trial"].update(closing_speed=int(speed), modes=list(modes),
                          stiffness_n_per_mm=[stiffness * (1 - spread), stiffness * (1 + spread)])
        s.setdefault("robust", {})["closing_speed"] = int(speed)
        return parse_config(s)

    def plans_for(speed):
        path = Path(args.plans) / f"plans_{speed}.pkl" if args.plans else None
        if path is not None and path.exists():
            with open(path, "rb") as f:
                return pickle.load(f)
        c = cfg_for(speed, 6.0, 0.3, ("robust",))
        t = time.perf_counter()
        p = plan(c, fruits, log=quiet, to=trial_options(c))
        print(f"planned {args.trials} picks for speed {speed} in {time.perf_counter() - t:.0f} s", flush=True)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "wb") as f:
                pickle.dump(p, f)
        return p

    def trial(name, speed, stiffness, spread, modes, planned):
        cfg = cfg_for(speed, stiffness, spread, modes)
        summary = run_trial(cfg, out / name, log=quiet, planned=planned, force=True, models=models)
        rec = dict(name=name, closing_speed=int(speed), stiffness_n_per_mm=stiffness, spread=spread,
                   modes={m: {k: summary["modes"][m][k] for k in ("success", "non_destructive", "refused", "peak_N",
                                                                  "peak_true_N")} for m in modes})
        result["runs"].append(rec)
        print(f"{name}: speed {speed}, stiffness {stiffness:.2f} N/mm: " + "; ".join(
            f"{m} {r['success']:.1f} % / {r['non_destructive']:.1f} % / {r['peak_N']:.2f} N" for m, r in rec["modes"].items()),
            flush=True)
        return rec

    base = cfg_for(25, 6.0, 0.3, ("optimised", "constant", "position", "robust"))
    fruits = draw(base, trial_options(base))  # radius and mass: the same whatever the speed and stiffness
    speeds = [int(v) for v in args.speeds.split(",")]
    curve_speeds = sorted(set(speeds) | {int(v) for v in args.curve.split(",")})
    if args.only_plans:
        for s in curve_speeds:
            plans_for(s)
        return
    planned = plans_for(speeds[0])  # the optimised (min-Ψ) plans do not depend on the speed

    if args.fitted:
        done = json.loads(Path(args.fitted).read_text())
        result["runs"], result["fit"] = done["runs"], done["fit"]
        k_fit, w_fit, s_fit = (result["fit"][k] for k in ("stiffness_n_per_mm", "spread", "closing_speed"))
    else:
        # 1. the stiffness, on position control (its peak and non-destructive rate)
        pos = [trial(f"fit_position_{k:g}_{w:g}", speeds[0], k, w, ["position"], planned)
               for k in (float(v) for v in args.stiffness.split(",")) for w in (float(v) for v in args.spreads.split(","))]
        best = min(pos, key=lambda r: misfit(r, "position", ("peak_N", "non_destructive")))
        k_fit, w_fit = best["stiffness_n_per_mm"], best["spread"]
        # 2. the closing speed, on the constant force's non-destructive rate
        const = [trial(f"fit_constant_{s}", s, k_fit, w_fit, ["constant"], planned) for s in speeds]
        s_fit = min(const, key=lambda r: misfit(r, "constant", ("non_destructive",)))["closing_speed"]
        result["fit"] = dict(stiffness_n_per_mm=k_fit, spread=w_fit, closing_speed=s_fit)
        print(f"fitted: stiffness {k_fit:g} N/mm ± {w_fit * 100:g} %, closing speed {s_fit}", flush=True)
        if args.only_fit:
            outputs.write_json(out / "orchard_fit.json", result)
            return
    # 3. everything at the fitted values; robust plans made for the fitted speed
    result["table3"] = trial("table3", s_fit, k_fit, w_fit, ["robust", "optimised", "constant", "position"],
                             plans_for(s_fit))
    # 4. robust plans against the closing speed, each made for its speed
    curve = []
    for s in curve_speeds:
        rec = trial(f"robust_speed_{s}", s, k_fit, w_fit, ["robust"], plans_for(s))
        curve.append(dict(closing_speed=s, **rec["modes"]["robust"]))
    result["robust_curve"] = curve
    result["seconds"] = time.perf_counter() - t0
    outputs.write_json(out / "orchard.json", result)
    (out / "orchard.md").write_text(report(result))
    plot_curve(out / "orchard.png", result)
    print(report(result))


def plot_curve(path, r):
    """Robust plans' success, non-destructive and refused rates against the closing speed they were made for."""
    from jaxgrasp.pipeline.outputs import save_figure
    from jaxgrasp.plots import Figure

    c = r["robust_curve"]
    fig = Figure(figsize=(6, 3.6))
    ax = fig.subplots(1, 1)
    xs = [p["closing_speed"] for p in c]
    for key, style, label in (("success", "o-", "success"), ("non_destructive", "s--", "non-destructive (of picks run)"),
                              ("refused", "^:", "refused (no plan within the headroom)")):
        ax.plot(xs, [p[key] for p in c], style, label=label)
    ax.axvline(r["fit"]["closing_speed"], color="k", lw=0.8, ls=":", label="fitted to seed 1's orchard")
    ax.set(xscale="log", xlabel="closing speed (RH56 SPEED_SET), plans made for it", ylabel="rate [%]",
           ylim=(-5, 105), title=f"robust plans, {r['trials']} simulated peaches")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center right")
    fig.tight_layout()
    save_figure(path, fig)


def report(r) -> str:
    f = r["fit"]
    t = r["table3"]["modes"]
    L = [f"Fitted: fruit stiffness {f['stiffness_n_per_mm']:g} N/mm ± {f['spread'] * 100:g} % (on position control's "
         f"peak and non-destructive rate), closing speed {f['closing_speed']} (on the constant force's non-destructive "
         f"rate); {r['trials']} peaches.", "",
         "| mode | success (%) | seed 1 | non-destructive (%) | seed 1 | mean peak (N, fingertip sensor) | seed 1 | "
         "refused (%) |", "|---|---|---|---|---|---|---|---|"]
    for m in ("optimised", "constant", "position", "robust"):
        x, p = t[m], SEED.get(m)
        seed = (lambda k, fmt: format(p[k], fmt) if p else "–")
        L.append(f"| {m} | {x['success']:.1f} | {seed('success', '.1f')} | {x['non_destructive']:.1f} | "
                 f"{seed('non_destructive', '.1f')} | {x['peak_N']:.2f} | {seed('peak_N', '.2f')} | {x['refused']:.1f} |")
    L += ["", "Robust plans made for each closing speed and run at it:", "",
          "| closing speed | success (%) | non-destructive (%) | refused (%) | mean peak (N) |", "|---|---|---|---|---|"]
    for c in r["robust_curve"]:
        L.append(f"| {c['closing_speed']} | {c['success']:.1f} | {c['non_destructive']:.1f} | {c['refused']:.1f} | "
                 f"{c['peak_N']:.2f} |")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
