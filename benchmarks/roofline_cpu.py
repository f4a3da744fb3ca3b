"""Each solver's distance from this machine's roofline: NSGA-II, JADE and the MJX rollout, on the CPU
or, where JAX's default backend is a GPU, on the GPU.

XLA's cost analysis of a compiled program counts a loop's body once, whatever its trip count. So
one generation (one MJX step) is counted as the run of G generations less the run of none, compiled
apart. Its time is the difference of two runs' times over the difference of their lengths, so that
compilation, the initial population, the final selection and the transfers drop out. The ceilings
are measured here, in the same process: an f32 matrix product's flop rate and a streaming
multiply's bytes per second. Loops inside a generation (the front peeling's ``while_loop``, MJX's
constraint solver) are counted once by XLA too, so their bytes are a lower bound.

On a GPU the matrix product is at ``HIGHEST`` precision (FP32, not TF32 tensor cores), the stream is
XLA's alone (NumPy's would be the host's) and there is no in-cache ceiling; give it batches that fill
the card:

    python -m benchmarks.roofline_cpu [--out runs/roofline_cpu.json]
    python -m benchmarks.roofline_cpu --out runs/roofline_gpu.json --nsga2-batch 4096 --jade-batch 8192 \
        --mjx-batch 16384 --matmul-n 8192 --stream-mb 1024       # on a GPU
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.gpu_suite import cost

ROOT = Path(__file__).resolve().parents[1]


def median_s(f, *args, repeats=5):
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def ceilings(n=2048, stream_mb=256):
    """This machine's f32 matmul flops/s, and its streaming bytes/s (read + write): the faster of
    XLA's and NumPy's ``x * 1.0001`` over ``stream_mb`` MB (each is reported). On a GPU: XLA's only."""
    a = jnp.ones((n, n), jnp.float32)
    mm = jax.jit(lambda a, b: jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST))
    flops = 2.0 * n**3 / median_s(mm, a, a + 1.0)
    x = jnp.ones((stream_mb * 2**20 // 4,), jnp.float32)
    xla_bw = 2.0 * x.nbytes / median_s(jax.jit(lambda x: x * 1.0001), x)
    out = {"matmul_f32_flops_per_s": flops, "stream_bytes_per_s": xla_bw, "stream_bytes_per_s_xla": xla_bw,
           "cache_bytes_per_s": None, "matmul_n": n, "stream_mb": stream_mb}
    if jax.default_backend() == "gpu":  # NumPy's stream and cache would be the host's
        return out
    xn, yn = np.ones(x.shape, np.float32), np.empty(x.shape, np.float32)
    np_bw = 2.0 * xn.nbytes / median_s(lambda: np.multiply(xn, np.float32(1.0001), out=yn))
    # The same on 2 × 512 kB, 200 times over: what a working set that stays in cache can move.
    xs, ys = xn[: 2**17].copy(), yn[: 2**17].copy()

    def cached():
        for _ in range(200):
            np.multiply(xs, np.float32(1.0001), out=ys)

    cache_bw = 200 * 2.0 * xs.nbytes / median_s(cached)
    return {**out, "stream_bytes_per_s": max(xla_bw, np_bw), "stream_bytes_per_s_numpy": np_bw,
            "cache_bytes_per_s": cache_bw}


def per_iteration(make, lengths, batch, args):
    """``make(L)``: the jitted program of L iterations. Per iteration and scenario: XLA's count and the time."""
    # Compiled ahead of time once each; the timed runs call these programs, not a second jit compile.
    compiled = {L: make(L).lower(*args).compile() for L in (0, *lengths)}
    c0, c1 = cost(compiled[0]), cost(compiled[lengths[0]])
    for c in (c0, c1):
        if "error" in c:
            raise RuntimeError(f"XLA's cost analysis failed: {c['error']}")
    t = [median_s(compiled[L], *args) for L in lengths]
    # A program whose loop ran zero times may have no flops at all: XLA then leaves the key out.
    per = {k: (c1[k] - c0.get(k, 0.0)) / batch for k in ("flops", "bytes accessed", "transcendentals") if k in c1}
    per["seconds"] = (t[1] - t[0]) / (lengths[1] - lengths[0]) / batch
    per["run_seconds"] = dict(zip(map(str, lengths), t))
    return per


def nsga2(batch=64, lengths=(100, 500)):
    from benchmarks.nsga2_throughput import scenarios
    from jaxgrasp.model import problem as P
    from jaxgrasp.pipeline.solve import Settings, batch_solver, scenario_keys

    args = (scenario_keys(0, np.arange(batch)), scenarios(batch))
    make = lambda G: batch_solver(P.Spec(num_contacts=3),  # noqa: E731
                                  Settings(population=120, generations=G, refine=False))
    return {"solver": "NSGA-II 120, seed 1 picking stage", "batch": batch, "unit": "generation",
            **per_iteration(make, lengths, batch, args)}


def jade(batch=256, lengths=(100, 500)):
    spec_ = importlib.util.spec_from_file_location("seed2", ROOT / "experiments" / "seed2_min_normal.py")
    seed2 = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(seed2)
    from jaxgrasp.model import problem as P
    from jaxgrasp.numerics import solver_compiler_options
    from jaxgrasp.solvers import ade

    sc, spec = seed2.scenario()
    eq = P.prepare(sc)
    lo, hi = P.bounds(sc, spec)
    strat = ade.AdaptiveDE(seed2.POP, lo.shape[0])
    params = strat.default_params(lo, hi)
    fit = lambda X: P.scalar_fitness(P.evaluate_population(X, sc, eq, spec), sc)  # noqa: E731

    def make(G):
        return jax.jit(jax.vmap(lambda k: ade.run_scalar(strat, k, fit, lo, hi, params, generations=G)),
                       compiler_options=solver_compiler_options())

    return {"solver": f"JADE {seed2.POP}, seed 2 (forces and contact positions)", "batch": batch,
            "unit": "generation", **per_iteration(make, lengths, batch, (jax.random.split(jax.random.key(0), batch),))}


def mjx(batch=32, hold_s=(0.1, 0.6)):
    from benchmarks.mjx_throughput import inputs
    from jaxgrasp.sim.validate import SimOptions, rollout_fn

    base = SimOptions()
    opts = {0: replace(base, settle_s=0.0, ramp_s=0.0, hold_s=0.0)}
    for h in hold_s:
        o = replace(base, hold_s=h)
        opts[o.steps] = o
    lengths = sorted(k for k in opts if k)
    args = inputs(batch, base)  # the models and data do not depend on the number of steps
    return {"solver": "MJX validation rollout, 3 fingertips", "batch": batch, "unit": "step",
            **per_iteration(lambda L: rollout_fn(opts[L], 3), lengths, batch, args)}


def floors(row, ceil):
    f = row.get("flops", 0.0) / ceil["matmul_f32_flops_per_s"]
    m = row.get("bytes accessed", 0.0) / ceil["stream_bytes_per_s"]
    out = {"compute_floor_s": f, "memory_floor_s": m, "above_floor": row["seconds"] / max(f, m),
           "bound": "memory" if m >= f else "compute"}
    if ceil["cache_bytes_per_s"]:  # none measured on a GPU
        c = row.get("bytes accessed", 0.0) / ceil["cache_bytes_per_s"]
        out.update(cache_floor_s=c, above_cache_floor=row["seconds"] / max(f, c))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/roofline_cpu.json")
    ap.add_argument("--only", default="nsga2,jade,mjx")
    ap.add_argument("--nsga2-batch", type=int, default=64)
    ap.add_argument("--jade-batch", type=int, default=256)
    ap.add_argument("--mjx-batch", type=int, default=32)
    ap.add_argument("--matmul-n", type=int, default=2048)
    ap.add_argument("--stream-mb", type=int, default=256)
    a = ap.parse_args()
    d = jax.devices()[0]
    out = {"device": f"{d.platform} {d.device_kind}", "jax": jax.__version__,
           "ceilings": ceilings(a.matmul_n, a.stream_mb), "rows": []}
    print(json.dumps(out), flush=True)
    batch = {"nsga2": a.nsga2_batch, "jade": a.jade_batch, "mjx": a.mjx_batch}
    for name in a.only.split(","):
        row = {"nsga2": nsga2, "jade": jade, "mjx": mjx}[name](batch=batch[name])
        row.update(floors(row, out["ceilings"]))
        out["rows"].append(row)
        print(json.dumps(row), flush=True)
    c = out["ceilings"]
    cache = c["cache_bytes_per_s"]
    print(f"\nceilings: f32 matmul {c['matmul_f32_flops_per_s'] / 1e9:.1f} GFLOP/s, "
          f"stream {c['stream_bytes_per_s'] / 1e9:.1f} GB/s (XLA {c['stream_bytes_per_s_xla'] / 1e9:.1f}), "
          f"in cache {cache / 1e9 if cache else float('nan'):.1f} GB/s")
    print("| per scenario and iteration | flops | bytes | measured | compute floor | memory floor (stream / "
          "cache) | measured ÷ floor (stream / cache) |")
    print("|---|---|---|---|---|---|---|")
    for r in out["rows"]:
        print(f"| {r['solver']}, batch {r['batch']}, a {r['unit']} | {r.get('flops', 0) / 1e3:.1f} k | "
              f"{r.get('bytes accessed', 0) / 1e3:.1f} kB | {r['seconds'] * 1e6:.2f} µs | "
              f"{r['compute_floor_s'] * 1e6:.2f} µs | {r['memory_floor_s'] * 1e6:.2f} / "
              f"{r.get('cache_floor_s', float('nan')) * 1e6:.2f} µs | {r['above_floor']:.2f}× / "
              f"{r.get('above_cache_floor', float('nan')):.2f}× |")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
