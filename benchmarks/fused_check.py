"""The selection kernel against the XLA selection: on the same inputs, and in whole runs (for the GPU).

    python -m benchmarks.fused_check --out OUTDIR [--batch 4096] [--generations 100] [--quality-batch 4096]
    python -m benchmarks.fused_check --replay OUTDIR/fused_check.npz      # on a CPU, after a GPU's run

Whole compiled programs, a run whose selection is the kernel against one whose selection is XLA's,
can differ without the kernel selecting differently: the two programs also evaluate the population with their own compiled (fused, tuned)
arithmetic, which may round differently, and one ulp of a Ψ can change a survivor, and from then on
the whole run. This separates the two:

1. **Same inputs.** NSGA-II follows the library's (XLA) trajectory for ``--generations`` generations
   at ``--batch`` scenarios; at every generation the kernel selects from the same merged population
   too, in both of its divisions (:data:`DIVISIONS`), and ranks, crowding distances and survivors are
   compared element by element. Printed: how many (scenario, generation) selections differ, in which
   output, for each division. The first differing merged population of each scenario (its F, CV and
   all three selections) goes to ``OUTDIR/fused_check.npz``.
2. **Whole runs.** The library's solver with each selection (``[solver] selection = "xla"`` / ``"auto"``,
   the kernel in each division), and with the XLA one again under another seed as the yardstick of
   run-to-run spread, at
   ``--quality-batch`` scenarios and ``--quality-generations`` (2000): per scenario the chosen Ψ before the polish
   and the hypervolume of the first front (reference (200, 0)), to ``OUTDIR/fused_quality.npz``, and
   their medians and paired differences printed. The scenarios are ``benchmarks.nsga2_throughput``'s,
   so Ψ* can be certified on another machine from the same seed.
3. **Replay** (``--replay``, on any machine): each saved population's selection again, by the XLA
   selection and by the kernel (in Pallas' interpreter where there is no GPU), each compared with
   what the GPU's XLA selection and the GPU's kernels chose; which of them the replays reproduce
   says which side rounded or selected differently.

Why two divisions: XLA's CUDA backend lowers an f32 division to PTX ``div.full.f32`` (LLVM's
``-nvptx-prec-divf32=1``, set in XLA's NVPTX backend), which may be up to 2 ulp from the correctly
rounded quotient. The kernel divided with the correctly rounded ``div.rn.f32`` until 2026-12-17; its
default is now Triton's own ``a / b``, which is ``div.full.f32`` too. One ulp of a crowding distance
can reorder two survivors.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.nsga2_throughput import hypervolume, scenarios
from jaxgrasp.model import problem as P
from jaxgrasp.pipeline import solve
from jaxgrasp.solvers import nsga2, selection_kernel

SPEC = P.Spec(num_contacts=3)
# the kernel's crowding division: name -> selection_kernel.select's ptx_div
DIVISIONS = {"rn": True, "full": False}
OUTPUTS = ("rank", "crowding", "keep")
SELECTIONS = ("xla", *(f"kernel_{d}" for d in DIVISIONS))  # the npz's and the replay's names


def _same(a, b):
    return (a == b) | (jnp.isnan(a) & jnp.isnan(b)) if jnp.issubdtype(a.dtype, jnp.floating) else a == b


def paired_run(key, sc, generations: int, on_gpu: bool, population: int = 120):
    """One scenario's NSGA-II on the XLA selection's trajectory (``nsga2.run``'s steps), with the
    kernel's selections (each of :data:`DIVISIONS`) of each merged population compared:
    ``(first, differs)``: ``first`` is (found, generation, Fa, Ca, then rank, crowding, keep of the XLA
    selection and of each division) at the first generation where any division differs; ``differs``
    is ``(G, len(DIVISIONS), 3)``, per division and output."""
    st = solve.Settings(population=population, generations=generations, refine=False)
    eq = solve.prepare(sc)
    lo, hi = solve.bounds(sc, SPEC)

    def ev(X):
        e = solve.evaluate_population(X, sc, eq, SPEC)
        return e.objectives, e.cv

    params = nsga2.Params(st.crossover_prob, st.mutation_prob, lower=lo, upper=hi)
    k0, k_run = jax.random.split(key)
    X0 = lo + (hi - lo) * jax.random.uniform(k0, (population, lo.shape[0]), dtype=lo.dtype)
    state = nsga2.init(k0, X0, *ev(X0), params)
    n2 = 2 * population
    selection = (jnp.zeros(n2, jnp.int32), jnp.zeros(n2), jnp.zeros(population, jnp.int32))
    first = (jnp.array(False), jnp.int32(-1), jnp.zeros((n2, 2)), jnp.zeros(n2)) + selection * (1 + len(DIVISIONS))

    def step(carry, gk):
        state, first = carry
        g, k = gk
        Xo, _ = nsga2.ask(k, state, params)
        Fo, CVo = ev(Xo)
        Xa, Fa, Ca = (jnp.concatenate([a, b]) for a, b in ((state.X, Xo), (state.F, Fo), (state.CV, CVo)))
        xla = nsga2.xla_selection(Fa, Ca, population)
        kers = [selection_kernel.select(Fa, Ca, population, on_gpu=on_gpu, ptx_div=d) for d in DIVISIONS.values()]
        differs = jnp.stack([jnp.stack([~jnp.all(_same(a, b)) for a, b in zip(xla, ker)]) for ker in kers])
        new = ~first[0] & jnp.any(differs)
        here = (jnp.array(True), g, Fa, Ca, *xla, *(o for ker in kers for o in ker))
        first = jax.tree.map(lambda h, f: jnp.where(new, h, f), here, first)
        rank, crowd, keep = xla
        state = nsga2.State(Xa[keep], Fa[keep], Ca[keep], rank[keep], crowd[keep], state.generation + 1)
        return (state, first), differs

    (_, first), differs = jax.lax.scan(step, (state, first),
                                       (jnp.arange(generations, dtype=jnp.int32), jax.random.split(k_run, generations)))
    return first, differs


def same_inputs(out: Path, batch: int, generations: int, on_gpu: bool):
    scs = scenarios(batch)
    keys = solve.scenario_keys(0, np.arange(batch))
    fn = jax.jit(jax.vmap(lambda k, sc: paired_run(k, sc, generations, on_gpu)))
    t = time.perf_counter()
    first, differs = jax.block_until_ready(fn(keys, scs))
    took = time.perf_counter() - t
    first = jax.tree.map(np.asarray, first)
    differs = np.asarray(differs)  # (S, G, divisions, 3)
    found = first[0]
    rec = {"check": "same_inputs", "device": jax.devices()[0].device_kind, "batch": batch,
           "generations": generations, "seconds": took, "selections": int(batch * generations)}
    for i, d in enumerate(DIVISIONS):
        dd = differs[:, :, i]
        rec[f"kernel_{d}"] = {"differing_selections": int(dd.any(-1).sum()),
                              "scenarios": int(dd.any((1, 2)).sum()),
                              "by_output": {o: int(dd[..., j].sum()) for j, o in enumerate(OUTPUTS)}}
    rec["scenarios_with_a_difference"] = int(found.sum())
    idx = np.flatnonzero(found)
    if len(idx):
        rec["first_generations"] = first[1][idx][:20].tolist()
    fields = ["generation", "F", "CV"] + [f"{sel}_{o}" for sel in SELECTIONS for o in OUTPUTS]
    np.savez_compressed(out / "fused_check.npz", scenario=idx, differs=differs.any(-1).sum(1),
                        **{f: a[idx] for f, a in zip(fields, first[1:])})
    print(json.dumps(rec), flush=True)


def timed(compiled, keys, scs):
    t = time.perf_counter()
    out = jax.block_until_ready(compiled(keys, scs))
    return out, time.perf_counter() - t


def _whole(scs, selection: str, seed: int, generations: int, ptx_div: bool):
    batch = scs.radius.shape[0]
    keys = solve.scenario_keys(seed, np.arange(batch))
    st = solve.Settings(population=120, generations=generations, refine=False, selection=selection)
    # The uncached builder: a fresh trace for each division (the cached one would reuse the first's).
    fn = solve.batch_solver.__wrapped__(SPEC, st)
    select = selection_kernel.select
    selection_kernel.select = functools.partial(select, ptx_div=ptx_div)  # nsga2.selection's, while tracing
    try:
        compiled = fn.lower(keys, scs).compile()
    finally:
        selection_kernel.select = select
    res, took = timed(compiled, keys, scs)
    F, mask = np.asarray(res.front_objectives), np.asarray(res.front_mask)
    feasible = np.asarray(res.evaluation.cv) <= 0
    psi = np.where(feasible, np.asarray(res.psi_evolution), np.nan)
    hv = np.array([hypervolume(F[s][mask[s]], np.array([200.0, 0.0])) for s in range(batch)])
    return psi, hv, took


def quality(out: Path, batch: int, generations: int):
    runs = {"xla": ("xla", 0, True), **{f"kernel_{d}": ("auto", 0, p) for d, p in DIVISIONS.items()},
            "xla_seed1": ("xla", 1, True)}
    scs = scenarios(batch)  # once: each call of scenarios() compiles its builder anew
    got = {}
    for name, (sel, seed, ptx_div) in runs.items():
        psi, hv, took = _whole(scs, sel, seed, generations, ptx_div)
        got[name] = (psi, hv)
        print(json.dumps({"check": "whole_run", "run": name, "batch": batch, "generations": generations, "seconds": took,
                          "scenarios_per_s": batch / took, "feasible": int(np.isfinite(psi).sum()),
                          "median_psi": float(np.nanmedian(psi)), "median_hv": float(np.median(hv))}), flush=True)
    np.savez_compressed(out / "fused_quality.npz", **{f"{k}_{q}": v for k, (p, h) in got.items()
                                                     for q, v in (("psi", p), ("hv", h))})
    ref_psi, ref_hv = got["xla"]
    for name in [n for n in runs if n != "xla"]:
        psi, hv = got[name]
        rel = (psi - ref_psi) / ref_psi
        print(json.dumps({"check": "against_xla_seed0", "run": name, "identical_psi": int(np.sum(psi == ref_psi)),
                          "median_rel_psi": float(np.nanmedian(rel)), "mean_rel_psi": float(np.nanmean(rel)),
                          "lower_psi": int(np.sum(psi < ref_psi)), "higher_psi": int(np.sum(psi > ref_psi)),
                          "identical_hv": int(np.sum(hv == ref_hv)),
                          # over the scenarios whose reference front has a volume (none: no feasible point)
                          "median_rel_hv": float(np.median((hv - ref_hv)[ref_hv > 0] / ref_hv[ref_hv > 0]))}),
              flush=True)


def replay(npz: Path):
    """Each saved population's selection again here, by the XLA form and the kernel in each division,
    against each GPU selection: how many populations differ, per pair and output."""
    d = np.load(npz)
    count = len(d["scenario"])
    needed = int(d["xla_keep"].shape[1]) if count else 0
    forms = [functools.partial(nsga2.xla_selection, n=needed)]
    forms += [functools.partial(selection_kernel.select, needed=needed, ptx_div=p) for p in DIVISIONS.values()]
    forms = {name: jax.jit(f) for name, f in zip(SELECTIONS, forms)}
    tally = {f"{here}_vs_gpu_{there}": {o: 0 for o in OUTPUTS} for here in forms for there in forms}
    for i in range(count):
        F, C = jnp.asarray(d["F"][i]), jnp.asarray(d["CV"][i])
        for here, fn in forms.items():
            got = [np.asarray(a) for a in fn(F, C)]
            for there in forms:
                for o, g in zip(OUTPUTS, got):
                    same = np.array_equal(g, d[f"{there}_{o}"][i], equal_nan=g.dtype.kind == "f")
                    tally[f"{here}_vs_gpu_{there}"][o] += int(not same)
    print(json.dumps({"check": "replay", "device": jax.devices()[0].device_kind, "populations": count,
                      "differing": tally}), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out")
    ap.add_argument("--replay", type=Path, help="a fused_check.npz: replay its selections here and stop")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--generations", type=int, default=100)
    ap.add_argument("--quality-batch", type=int, default=4096, help="0: skip the whole runs")
    ap.add_argument("--quality-generations", type=int, default=2000)
    ap.add_argument("--skip-same-inputs", action="store_true")
    a = ap.parse_args()
    if a.replay:
        return replay(a.replay)
    if not a.out:
        ap.error("--out is required (or --replay NPZ)")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    on_gpu = jax.default_backend() == "gpu"
    if not a.skip_same_inputs:
        same_inputs(out, a.batch, a.generations, on_gpu)
    if a.quality_batch:
        quality(out, a.quality_batch, a.quality_generations)


if __name__ == "__main__":
    main()
