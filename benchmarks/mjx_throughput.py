"""MJX validation rollouts per second over batch size (environment steps per second).

    python -m benchmarks.mjx_throughput --batches 64,1024,4096
    python -m benchmarks.mjx_throughput --models 256   # building the models: read from each MjModel vs put_model
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp.sim.scene import SimOptions, batch_models, rollout_fn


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


def time_models(n, rounds, opt):
    """Seconds to build ``n`` stacked models of the 200-peach trial's scenes, each way."""
    from pathlib import Path

    from jaxgrasp.pipeline.config import load_config
    from jaxgrasp.sim import trial

    cfg = load_config(Path(__file__).resolve().parents[1] / "experiments" / "peach_trial.toml")
    to = trial.trial_options(cfg)
    fr = trial.draw(cfg, to)
    k = cfg.contacts.count
    lat, lon = np.zeros((to.trials, k)), np.tile(np.radians(cfg.contacts.lon_deg), (to.trials, 1))
    scenes = trial._scenes(cfg, fr, lat, lon, opt.pad_radius)
    r = [dict(radius=fr["radius"][t], mass=fr["mass"][t], friction=fr["friction"][t], centre=fr["centre"][t],
              **scenes[t]) for t in (i % to.trials for i in range(n))]
    batch_models(r[:8], opt)  # imports and the first put_model
    out = {"read": [], "put_model": []}
    for _ in range(rounds):
        for way in out:
            t0 = time.perf_counter()
            jax.block_until_ready(batch_models(r, opt, read=way == "read"))
            out[way].append(round(time.perf_counter() - t0, 3))
    print(json.dumps({"models": n, "seconds": out}), flush=True)


def main():

    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="16,64")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--models", type=int, default=0, metavar="N",
                    help="only time batch_models on N of peach_trial.toml's scenes, read from each MjModel and "
                         "through mjx.put_model, alternating --repeats + 1 rounds")
    args = ap.parse_args()
    opt = SimOptions()
    if args.models:
        return time_models(args.models, args.repeats + 1, opt)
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
