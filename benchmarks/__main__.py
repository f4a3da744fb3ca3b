"""One entry point for the CPU benchmarks: ``python -m benchmarks [--quick]``.

Runs jaxgrasp and its peers on the same problems, same formulation, same machine, in this one run, and
prints a table of ratios (medians of repeats):

1. NSGA-II, seed 1's picking stage, population 120 × 2000 generations: jaxgrasp at batch 1 and 64 against
   pymoo 0.6's NSGA2 (NumPy twin of the same evaluation). jaxgrasp and pymoo alternate. Front quality is
   the median hypervolume and min-Ψ gap over 8 seeds of the same scenario, against Ψ*.
2. Adaptive DE on seed 2 (forces and contact positions), equal budgets: jaxgrasp's JADE, evosax's DE and
   scipy's ``differential_evolution``. JAX methods run the 8 seeds as one batch; their time per scenario is
   also measured at batch 256 (the library's use: many scenarios at once) in 3 alternating rounds (JADE,
   evosax DE, 4 scipy runs); the ratio is the median of the rounds' ratios. scipy solves one at a time.
3. EvoX 1.4's tensorised NSGA2 (PyTorch) on the same picking scenario, if torch and evox are installed.
4. MJX validation rollouts per second at two batch sizes.

GPU numbers come from ``python -m benchmarks.gpu_suite`` on the GPU machine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np


def nsga2_part(G, rounds):
    from benchmarks.nsga2_throughput import bench_pymoo, hypervolume, scenarios
    from jaxgrasp.model import problem as P
    from jaxgrasp.pipeline.solve import Settings, batch_solver, scenario_keys
    from jaxgrasp.solvers.certificate import certify

    out = {}
    fn = batch_solver(P.Spec(num_contacts=3), Settings(population=120, generations=G, refine=False))
    data = {b: scenarios(b) for b in (1, 64)}
    first = {}
    for b in (1, 64):  # compile (and one run) before any timing
        t = time.perf_counter()
        jax.block_until_ready(fn(scenario_keys(0, np.arange(b)), data[b]))
        first[b] = time.perf_counter() - t
    sc0 = jax.tree.map(lambda a: a[0], scenarios(1))
    times = {1: [], 64: [], "pymoo": []}
    fronts = []
    for r in range(rounds):  # alternate: jaxgrasp 64, pymoo, jaxgrasp 1 (drift hits both alike)
        for b in (64, "pymoo", 1):
            if b == "pymoo":
                prow, fr = bench_pymoo(G, 1, sc0, seed0=r)
                times["pymoo"].append(prow["median_s"])
                fronts += fr
                continue
            t = time.perf_counter()
            jax.block_until_ready(fn(scenario_keys(r + 1, np.arange(b)), data[b]))
            times[b].append(time.perf_counter() - t)
        print(json.dumps({"round": r, "jaxgrasp_64_s": times[64][-1], "pymoo_s": times["pymoo"][-1],
                          "jaxgrasp_1_s": times[1][-1]}), flush=True)
    for b in (1, 64):
        med = float(np.median(times[b]))
        out[f"jaxgrasp_b{b}"] = dict(batch=b, median_s=med, scenarios_per_s=b / med, times=times[b],
                                     first_call_s=first[b], compile_s=max(first[b] - med, 0.0))
    out["pymoo"] = dict(median_s=float(np.median(times["pymoo"])), times=times["pymoo"],
                        scenarios_per_s=1.0 / float(np.median(times["pymoo"])))
    out["ratio_b64_per_round"] = [64 / a / (1 / p) for a, p in zip(times[64], times["pymoo"])]
    print(json.dumps(out), flush=True)
    # quality: 8 seeds of the same scenario (one vmapped call), against Ψ*
    rep = jax.tree.map(lambda a: jnp.stack([a] * 8), sc0)
    res = jax.tree.map(np.asarray, fn(scenario_keys(100, np.arange(8)), rep))
    _, _, Gm = P.layout_grasp(sc0.radius, sc0.lat, sc0.lon)
    star = certify(np.asarray(Gm, float), np.asarray(sc0.wrench, float), float(sc0.friction), 7.5, 3.5).psi_star
    ref = np.array([2 * star, 0.0])
    fj = [res.front_objectives[i][res.front_mask[i]] for i in range(8)]
    out["quality"] = dict(
        psi_star=star,
        jaxgrasp_hv_median=float(np.median([hypervolume(f, ref) for f in fj])),
        jaxgrasp_hv_range=[float(min(hypervolume(f, ref) for f in fj)), float(max(hypervolume(f, ref) for f in fj))],
        pymoo_hv_median=float(np.median([hypervolume(f, ref) for f in fronts])),
        pymoo_hv_range=[float(min(hypervolume(f, ref) for f in fronts)), float(max(hypervolume(f, ref) for f in fronts))],
        jaxgrasp_min_psi_gap_median=float(np.median([(f[:, 0].min() - star) / star for f in fj])),
        pymoo_min_psi_gap_median=float(np.median([(f[:, 0].min() - star) / star for f in fronts if len(f)])))
    print(json.dumps(out["quality"]), flush=True)
    return out


def de_part(G, seeds, batch=256):
    r = subprocess.run([sys.executable, "experiments/seed2_min_normal.py", "--seeds", str(seeds), "--generations",
                        str(G), "--throughput-batch", str(batch), "--json"], capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(r.stderr[-2000:])
    return json.loads(r.stdout.strip().splitlines()[-1])


def evox_part(G):
    try:
        import evox  # noqa: F401
        import torch  # noqa: F401
    except ImportError as e:
        return {"skipped": f"{e.name} not installed (pip install torch evox==1.4.0)"}
    from pathlib import Path

    from benchmarks.gpu_suite import evox_section

    d = Path("runs/benchmarks_evox")
    d.mkdir(parents=True, exist_ok=True)
    (d / "gpu_suite.jsonl").unlink(missing_ok=True)
    evox_section(d, G, 2)
    recs = [json.loads(x) for x in (d / "gpu_suite.jsonl").read_text().splitlines()]
    return {("compiled" if r.get("compiled") else "eager"): r for r in recs}


def mjx_part(batches):

    from benchmarks.mjx_throughput import inputs
    from jaxgrasp.sim.validate import SimOptions, rollout_fn

    opt = SimOptions()
    fn = rollout_fn(opt, 3)
    out = []
    for b in batches:
        mx, dx, ctrl, load = inputs(b, opt)
        jax.block_until_ready(fn(mx, dx, ctrl, load))
        t = time.perf_counter()
        jax.block_until_ready(fn(mx, dx, ctrl, load))
        s = time.perf_counter() - t
        out.append(dict(batch=b, seconds=s, env_steps_per_s=b * opt.steps / s))
        print(json.dumps(out[-1]), flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(prog="python -m benchmarks")
    ap.add_argument("--quick", action="store_true", help="200 generations instead of 2000 (a smoke run)")
    ap.add_argument("--json", default="runs/benchmarks_cpu.json")
    args = ap.parse_args()
    t0 = time.perf_counter()
    G = 200 if args.quick else 2000
    d = jax.devices()[0]
    res = {"device": f"{d.platform} {d.device_kind}", "jax": jax.__version__, "generations": G}
    res["nsga2"] = nsga2_part(G, 3)
    res["de"] = de_part(60 if args.quick else 300, 8)
    res["evox"] = evox_part(G)
    res["mjx"] = mjx_part([8, 32])
    res["seconds"] = time.perf_counter() - t0
    from pathlib import Path

    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(res, indent=1, default=float))
    n, q = res["nsga2"], res["nsga2"]["quality"]
    p = n["pymoo"]["scenarios_per_s"]
    print(f"\n## CPU benchmarks ({res['device']}, jax {res['jax']}, {res['seconds']:.0f} s)\n")
    print("| comparison | jaxgrasp | peer | ratio |\n|---|---|---|---|")
    for b in (1, 64):
        j = n[f"jaxgrasp_b{b}"]["scenarios_per_s"]
        print(f"| NSGA-II scenarios/s, batch {b}, vs pymoo | {j:.3f} | {p:.4f} | {j / p:.1f}× |")
    print(f"| NSGA-II batch-64 ratio per alternating round | | | "
          f"{', '.join(f'{x:.1f}×' for x in n['ratio_b64_per_round'])} |")
    print(f"| NSGA-II hypervolume (median; ref 2Ψ*) vs pymoo | {q['jaxgrasp_hv_median']:.3f} | "
          f"{q['pymoo_hv_median']:.3f} | {q['jaxgrasp_hv_median'] / q['pymoo_hv_median']:.4f} |")
    print(f"| NSGA-II min Ψ gap to Ψ* (median) vs pymoo | {100 * q['jaxgrasp_min_psi_gap_median']:.2f} % | "
          f"{100 * q['pymoo_min_psi_gap_median']:.2f} % | |")
    de = res["de"]
    jb = next((k for k in de["jaxgrasp JADE"] if k.startswith("seconds_at_batch_")), None)
    for peer in ("evosax DE", "scipy differential_evolution"):
        print(f"| adaptive DE s/run (batch 8) vs {peer} | {de['jaxgrasp JADE']['seconds']:.3f} | "
              f"{de[peer]['seconds']:.3f} | {de[peer]['seconds'] / de['jaxgrasp JADE']['seconds']:.1f}× |")
        if jb:
            ps = de[peer].get(jb, de[peer]["seconds"])  # scipy has no batch: one scenario at a time
            ratio = de[peer].get("ratio_median", ps / de["jaxgrasp JADE"][jb])
            print(f"| adaptive DE s/scenario (batch {jb.rsplit('_', 1)[1]}) vs {peer} | {de['jaxgrasp JADE'][jb]:.4f} | "
                  f"{ps:.4f} | {ratio:.1f}× |")
            if "ratio_per_round" in de[peer]:
                print(f"| adaptive DE ratio per alternating round vs {peer} | | | "
                      f"{', '.join(f'{x:.1f}×' for x in de[peer]['ratio_per_round'])} |")
        print(f"| adaptive DE median best Ψ vs {peer} | {de['jaxgrasp JADE']['median']:.4f} | "
              f"{de[peer]['median']:.4f} | |")
    ev = res["evox"]
    if "eager" in ev:
        j1 = n["jaxgrasp_b1"]["scenarios_per_s"]
        for k, r in ev.items():
            print(f"| NSGA-II scenarios/s vs EvoX 1.4 ({k}, CPU) | {j1:.3f} | {r['scenarios_per_s']:.4f} | "
                  f"{j1 / r['scenarios_per_s']:.1f}× |")
    else:
        print(f"| EvoX 1.4 | | {ev['skipped']} | |")
    for m in res["mjx"]:
        print(f"| MJX env steps/s, batch {m['batch']} | {m['env_steps_per_s']:.0f} | | |")


if __name__ == "__main__":
    main()
