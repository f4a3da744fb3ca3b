"""Two versions of jaxgrasp's NSGA-II, alternating in one sitting: is a change faster?

    git worktree add /tmp/before <commit>
    python -m benchmarks.ab_nsga2 /tmp/before . [--batch 64] [--generations 2000] [--sittings 2]

Each sitting runs one fresh process per checkout (before, after): compile, then two timed calls
of the seed-1 picking stage (population 120) at the batch given. Alternating keeps the drift of a
shared machine from favouring either side. Prints one JSON line per process and the medians.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r"""
import json, sys, time
import jax, numpy as np
from benchmarks.nsga2_throughput import scenarios
from jaxgrasp.model import problem as P
from jaxgrasp.pipeline.solve import Settings, batch_solver, scenario_keys
import jaxgrasp
b, g = int(sys.argv[1]), int(sys.argv[2])
fn = batch_solver(P.Spec(num_contacts=3), Settings(population=120, generations=g, refine=False))
scs = scenarios(b)
jax.block_until_ready(fn(scenario_keys(0, np.arange(b)), scs))
ts = []
for r in range(2):
    t = time.perf_counter()
    jax.block_until_ready(fn(scenario_keys(r + 1, np.arange(b)), scs))
    ts.append(time.perf_counter() - t)
print(json.dumps({"jaxgrasp": jaxgrasp.__file__, "seconds": ts}))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--generations", type=int, default=2000)
    ap.add_argument("--sittings", type=int, default=2)
    a = ap.parse_args()
    times = {"before": [], "after": []}
    for _ in range(a.sittings):
        for label, path in (("before", a.before), ("after", a.after)):
            path = os.path.abspath(path)
            env = {**os.environ, "PYTHONPATH": path}
            r = subprocess.run([sys.executable, "-c", CHILD, str(a.batch), str(a.generations)], cwd=path, env=env,
                               capture_output=True, text=True, check=True)
            rec = json.loads(r.stdout.strip().splitlines()[-1])
            if not rec["jaxgrasp"].startswith(path):
                raise SystemExit(f"{label}: imported {rec['jaxgrasp']}, not the checkout {path}")
            times[label] += rec["seconds"]
            print(json.dumps({"side": label, **rec}), flush=True)
    import numpy as np

    med = {k: float(np.median(v)) for k, v in times.items()}
    print(json.dumps({"median_s": med, "speedup": med["before"] / med["after"]}))


if __name__ == "__main__":
    main()
