"""Robust plans against harder uncertainty than they were made for: success against the true friction error
and the true placement error, the plan's ``[robust]`` section fixed.

    python -m benchmarks.robust_curves --out runs/robust_curves [--config experiments/peach_trial.toml]
        [--trials 60] [--friction 0.05,0.1,0.15,0.2,0.3] [--placement 0.5,1,1.5,2,3,4]

Each point is one ``jaxgrasp trial`` in ``robust`` mode with the trial's ``friction_rel_error`` (placement
at the config's value) or ``placement_error_mm`` (friction at the config's value) set to the point's value.
The plans are made once (they depend on the fruit's radius and mass, not on the truth drawn per point).
Writes ``robust_curves.json`` and ``robust_curves.png`` (success and non-destructive rates, with the
plan's own δ and σ marked).
"""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default=str(Path(__file__).parents[1] / "experiments" / "peach_trial.toml"))
    ap.add_argument("--trials", type=int, default=60)
    ap.add_argument("--friction", default="0.05,0.1,0.15,0.2,0.3")
    ap.add_argument("--placement", default="0.5,1,1.5,2,3,4")
    args = ap.parse_args(argv)

    from jaxgrasp.pipeline.config import parse_config
    from jaxgrasp.sim.trial import draw, plan, run_trial, trial_options

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = tomllib.loads(Path(args.config).read_text())
    if "robust" not in src:
        raise SystemExit(f"{args.config}: needs a [robust] section")
    curves = {"friction_rel_error": [], "placement_error_mm": []}
    src["trial"].update({"trials": args.trials, "modes": ["robust"]})
    base = parse_config(src)
    # The plans depend on the fruit as the robot believes it (radius, mass, nominal μ), not on the truth
    # drawn per point: plan once, simulate every point against its own truth.
    to = trial_options(base)
    planned = plan(base, draw(base, to), log=print, to=to)
    for key, values in (("friction_rel_error", args.friction), ("placement_error_mm", args.placement)):
        for v in (float(x) for x in values.split(",")):
            s = json.loads(json.dumps(src))
            s["trial"].update({key: v})
            r = run_trial(parse_config(s), out / f"{key}_{v:g}", log=lambda *a: None,
                          planned=planned)["modes"]["robust"]
            curves[key].append(dict(value=v, success=r["success"], non_destructive=r["non_destructive"],
                                    refused=r["refused"]))
            print(f"{key} = {v:g}: success {r['success']:.1f} %, non-destructive {r['non_destructive']:.1f} %",
                  flush=True)
    rb = src["robust"]
    result = {"config": args.config, "trials": args.trials, "plan": rb, "curves": curves}
    (out / "robust_curves.json").write_text(json.dumps(result, indent=1))

    from jaxgrasp.pipeline.outputs import save_figure
    from jaxgrasp.plots import Figure

    fig = Figure(figsize=(9, 3.6))
    axes = fig.subplots(1, 2)
    for ax, (key, label, scale, made_for) in zip(axes, (
            ("friction_rel_error", "true friction error ± [%]", 100, rb.get("friction_rel_error", 0) * 100),
            ("placement_error_mm", "true placement error σ [mm]", 1, rb.get("placement_error_mm", 0)))):
        xs = [p["value"] * scale for p in curves[key]]
        ax.plot(xs, [p["success"] for p in curves[key]], "o-", label="success")
        ax.plot(xs, [p["non_destructive"] for p in curves[key]], "s--", label="non-destructive")
        ax.axvline(made_for, color="k", lw=0.8, ls=":", label="what the plan was made for")
        ax.set(xlabel=label, ylabel="rate [%]", ylim=(-5, 105))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(out / "robust_curves.png", fig)


if __name__ == "__main__":
    main()
