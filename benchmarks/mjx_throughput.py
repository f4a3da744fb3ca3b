"""MJX validation rollouts per second over batch size (environment steps per second).

    python -m benchmarks.mjx_throughput --batches 64,1024,4096
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.sim.validate import SimOptions, batch_models, rollout_fn


def rows(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        lon = np.deg2rad([0, 120, 240]) + rng.uniform(-0.2, 0.2, 3)
        lat = rng.uniform(-0.3, 0.0, 3)
        normals = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], 1)
        out.append(dict(radius=rng.uniform(0.026, 0.08), mass=0.15, friction=0.5, normals=normals,
                        fz=[3.0, 3.0, 3.0], wrench=np.array([0, 0, 1.5, 0, 0, 0.0])))
    return out


def inputs(b, opt, unique=256):
    """Stacked models, data, controls (3 N a finger) and loads for ``b`` random rows.

    At most ``unique`` distinct models are built (about 18 ms each on the host, the cost that kept
    earlier GPU runs below batch 4,096); larger batches repeat them. Every row is still simulated:
    the work per step does not depend on whether two rows share values.
    """
    r = rows(min(b, unique))
    mx, dx = batch_models(r, opt)
    idx = np.arange(b) % len(r)
    if b > len(r):
        mx = jax.tree.map(lambda a: a[idx] if getattr(a, "ndim", 0) else a, mx)
        dx = jax.tree.map(lambda a: a[idx] if getattr(a, "ndim", 0) else a, dx)
    ctrl = jnp.full((b, 3), 3.0, jnp.float32)
    load = -jnp.asarray(np.stack([r[i]["wrench"] for i in idx]), jnp.float32)
    return mx, dx, ctrl, load


def main():

    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="16,64")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    opt = SimOptions()
    fn = rollout_fn(opt, 3)
    d = jax.devices()[0]
    print(json.dumps({"device": d.platform, "kind": d.device_kind, "steps_per_rollout": opt.steps}), flush=True)
    for b in [int(x) for x in args.batches.split(",")]:
        mx, dx, ctrl, load = inputs(b, opt)
        t = time.perf_counter()
        jax.block_until_ready(fn(mx, dx, ctrl, load))
        first = time.perf_counter() - t
        ts = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            jax.block_until_ready(fn(mx, dx, ctrl, load))
            ts.append(time.perf_counter() - t)
        med = float(np.median(ts))
        print(json.dumps({"batch": b, "first_call_s": first, "median_s": med, "rollouts_per_s": b / med,
                          "env_steps_per_s": b * opt.steps / med}), flush=True)


if __name__ == "__main__":
    main()
