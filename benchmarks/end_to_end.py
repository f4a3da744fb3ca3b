"""End to end, as a user runs it: the main job and a large sweep through the command line, timed by phase.

    python -m benchmarks.end_to_end [--out benchmarks/results/end_to_end_cpu_DATE.json] [--budget 8x5]
                                    [--grid 112x49] [--only main,large,trial] [--certificates off,jax,clarabel]
                                    [--main-certificates auto,off,jax] [--warm jax] [--repeats 1] [--trials N]
                                    [--trial-batches default,256]

* ``main``: the README's main job (``experiments/peach_sweep.toml``, 63 rows) with the NSGA-II budget
  ``--budget`` (population × generations; ``seed`` runs the config's own 120 × 2000), against a
  fresh JAX compilation cache for each of ``--main-certificates``: cold, then warm (``--repeats`` times); then
  ``jaxgrasp validate`` on the first mode's warm run, twice.
* ``large``: ``experiments/peach_sweep_1000.toml`` widened to ``--grid`` radii × frictions × 3 stages
  (112 × 49: 16,464 rows), once per ``--certificates`` mode, each against its own cold cache, and the
  ``--warm`` modes again against it (``--repeats`` times).
* ``trial`` (not by default: the simulation needs a GPU to be quick): ``jaxgrasp trial
  experiments/peach_trial.toml`` (``--trials`` peaches) at each of ``--trial-batches`` (picks a rollout;
  ``default``: the config's), the first cold then warm, the others warm: its planning and simulation
  seconds (with the models' building on the host).

Each run's wall time is measured around the command; its ``summary.json`` gives the compile, solve,
certificate and write seconds, and the rest (start-up, building the rows) is the difference. Prints one
line per run and writes every figure, the machine and the commands as JSON.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def toml_dump(data: dict) -> str:
    """The configs' TOML subset (tables, arrays of tables, numbers, strings, booleans, lists, inline tables)."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    out = []
    for name, sec in data.items():
        for table in (sec if isinstance(sec, list) else [sec]):
            out.append(f"[[{name}]]" if isinstance(sec, list) else f"[{name}]")
            out += [f"{k} = {value(v)}" for k, v in table.items()]
            out.append("")
    return "\n".join(out)


def config(path: Path, budget, grid=None) -> dict:
    src = tomllib.loads(path.read_text())
    if budget is not None:
        src["solver"].update(population=budget[0], generations=budget[1])
    if grid is not None:
        src["sweep"]["radius"] = {"start": 0.026, "stop": 0.08, "num": grid[0]}
        src["sweep"]["friction"] = {"start": 0.35, "stop": 0.75, "num": grid[1]}
        src["sweep"]["chunk"] = grid[0] * grid[1] * len(src["stages"])
    return src


def run(args, env) -> tuple[float, str]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "jaxgrasp.cli", *args], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"end_to_end: `jaxgrasp {' '.join(args)}` failed: {r.stderr.strip()[-500:]}")
    return wall, r.stdout


def phases(out: Path, wall: float) -> dict:
    s = json.loads((out / "summary.json").read_text())
    sec = s["seconds"]
    return {"wall_s": round(wall, 2), "compile_s": round(sec.get("compile_this_run", 0.0), 2),
            "solve_s": round(sec["solve_this_run"], 2), "certificate_s": round(sec["certificate_this_run"], 2),
            "write_s": round(sec.get("write_this_run", 0.0), 2),
            "rest_s": round(wall - sec["solve_this_run"] - sec["certificate_this_run"] - sec.get("compile_this_run", 0.0)
                            - sec.get("write_this_run", 0.0), 2),
            "rows": s["rows"], "counts": s["counts"], "provers": s.get("provers", {})}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None)
    p.add_argument("--budget", default="8x5", help="NSGA-II population x generations, or 'seed' for the configs' own")
    p.add_argument("--grid", default="112x49", help="radii x frictions of the large sweep")
    p.add_argument("--only", default="main,large")
    p.add_argument("--certificates", default="off,jax,clarabel")
    p.add_argument("--main-certificates", default="auto",
                   help="certificate modes of the main job (auto: the config's, Clarabel on CPU), each cold then warm")
    p.add_argument("--warm", default="jax", help="certificate modes whose large sweep is run again, warm")
    p.add_argument("--repeats", type=int, default=1,
                   help="warm runs of the main job and of the --warm sweeps, each recorded (this CPU's speed moves by "
                        "a third from run to run)")
    p.add_argument("--trials", type=int, default=None, help="peaches of the trial (default: its config's)")
    p.add_argument("--trial-batches", default="default",
                   help="[trial] batch values (default: the config's); the first run cold then warm, the others warm")
    a = p.parse_args(argv)
    budget = None if a.budget == "seed" else tuple(int(v) for v in a.budget.split("x"))
    grid = tuple(int(v) for v in a.grid.split("x"))
    only = a.only.split(",")
    work = Path(tempfile.mkdtemp(prefix="jaxgrasp_e2e_"))
    result = {"date": datetime.date.today().isoformat(), "host": platform.node(), "cpus": os.cpu_count(),
              "python": platform.python_version(), "budget": a.budget, "runs": []}
    try:
        import jax

        result["jax"], result["platform"] = jax.__version__, jax.devices()[0].platform
        result["device"] = str(jax.devices()[0].device_kind)
    except Exception:  # noqa: BLE001 - the figures do not need it
        pass

    def record(name, cmd, fig):
        fig = {"run": name, "command": "jaxgrasp " + " ".join(cmd), **fig}
        result["runs"].append(fig)
        print(json.dumps(fig), flush=True)

    if "main" in only:
        main_src = config(ROOT / "experiments" / "peach_sweep.toml", budget)
        for mode in a.main_certificates.split(","):
            cfg = work / f"main_{mode}.toml"
            if mode != "auto":
                main_src["solver"]["certificate"] = mode
            cfg.write_text(toml_dump(main_src))
            env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(work / f"cache_main_{mode}"))
            label = "" if mode == "auto" else f", certificate {mode}"
            for i, when in enumerate(("cold",) + ("warm",) * a.repeats):
                out = work / f"main_{mode}_{min(i, 1)}"
                cmd = ["sweep", str(cfg), "--out", str(out), "--quiet", *(["--force"] if i > 1 else [])]
                wall, _ = run(cmd, env)
                record(f"main job{label}, {when} cache", cmd, phases(out, wall))
        first = a.main_certificates.split(",")[0]
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(work / f"cache_main_{first}"))
        cmd = ["validate", str(work / f"main_{first}_1"), "--quiet"]
        for when in ("first", "again"):  # the rollout's program traced and compiled, then loaded
            wall, _ = run(cmd, env)
            v = json.loads((work / f"main_{first}_1" / "validation.json").read_text())
            record(f"main job, validate ({when})", cmd, {"wall_s": round(wall, 2), "simulated": v["simulated"],
                                                         "held": v["held"]})
    if "large" in only:
        src = config(ROOT / "experiments" / "peach_sweep_1000.toml", budget, grid)
        cfg = work / "large.toml"
        cfg.write_text(toml_dump(src))
        for mode in a.certificates.split(","):
            src["solver"]["certificate"] = mode
            cfg.write_text(toml_dump(src))
            env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(work / f"cache_{mode}"))
            out = work / f"large_{mode}"
            cmd = ["sweep", str(cfg), "--out", str(out), "--quiet"]
            wall, _ = run(cmd, env)
            record(f"{grid[0] * grid[1] * 3:,}-row sweep, certificate {mode}, cold cache", cmd, phases(out, wall))
            for _ in range(a.repeats if mode in a.warm.split(",") else 0):  # again: its programs from the cache
                cmd = ["sweep", str(cfg), "--out", str(out), "--force", "--quiet"]
                wall, _ = run(cmd, env)
                record(f"{grid[0] * grid[1] * 3:,}-row sweep, certificate {mode}, warm cache", cmd, phases(out, wall))
    if "trial" in only:
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(work / "cache_trial"))
        src = tomllib.loads((ROOT / "experiments" / "peach_trial.toml").read_text())
        for i, b in enumerate(a.trial_batches.split(",")):
            if b != "default":
                src["trial"]["batch"] = int(b)
            cfg = work / f"trial_{b}.toml"
            cfg.write_text(toml_dump(src))
            for when in (("cold", "warm") if i == 0 else ("warm",)):  # the later batches against the warm cache
                out = work / f"trial_{b}_{when}"
                cmd = ["trial", str(cfg), "--out", str(out), "--quiet", *(["--trials", str(a.trials)] if a.trials else [])]
                wall, _ = run(cmd, env)
                t = json.loads((out / "trials.json").read_text())
                record(f"trial, batch {t['options']['batch']}, {when} cache", cmd,
                       {"wall_s": round(wall, 2), "trials": t["trials"], "batch": t["options"]["batch"],
                        **{f"{k}_s": round(v, 2) for k, v in t["seconds"].items()},
                        "steps_per_second": round(t["env_steps_per_second"])})
    out = Path(a.out) if a.out else ROOT / "benchmarks" / "results" / (
        f"end_to_end_{result.get('platform', 'cpu')}_{result['date']}.json")
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
