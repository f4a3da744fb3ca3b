"""The benchmark tools' own helpers: the profiles and timers they read, their scenarios.

These test code under ``benchmarks/`` (not the library) and run with the default suite (pytest's
``testpaths``).
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp.model import problem as P
from jaxgrasp.pipeline.solve import Settings
from jaxgrasp.solvers import nsga2

SETTINGS = Settings(population=60, generations=200)
SPEC = P.Spec(num_contacts=3)


def test_profile_tool_names_the_source_lines_of_compiled_ops():
    from benchmarks.profile_nsga2 import hlo_sources

    F = jnp.asarray(np.random.default_rng(0).uniform(size=(16, 2)), jnp.float32)
    CV = jnp.zeros(16)
    rank = nsga2.rank_population(F, CV)
    hlo = jax.jit(nsga2.crowding_distance).lower(F, rank, CV).compile().as_text()
    sources = {src for _, src in hlo_sources(hlo).values()}
    assert any(s.startswith("solvers/nsga2.py:") and "crowding_distance" in s for s in sources), sorted(sources)[:10]


def test_profile_tool_reads_gpu_kernels_by_their_hlo_op():
    from types import SimpleNamespace as NS

    from benchmarks.profile_nsga2 import gpu_op_events

    ev = lambda name, ns, **st: NS(name=name, duration_ns=ns, stats=list(st.items()))  # noqa: E731
    # jax 0.11's raw GPU trace: kernels on stream lines, each with the HLO op that launched it
    plane = NS(lines=[NS(name="Stream #13(Compute)", events=[
        ev("loop_add_fusion_3", 2000, hlo_op="add_fusion.3", hlo_module="jit_f"),
        ev("input_reduce_fusion", 500, hlo_op="reduce.1"), ev("sort_kernel", 1000),
        ev("loop_select_fusion_2", 700, hlo_op="command_buffer_59")]),  # replayed from a CUDA graph
        NS(name="XLA Modules", events=[ev("jit_f(1)", 99999)])])
    events, where = gpu_op_events(plane)
    assert [n for n, _ in events] == ["add_fusion.3", "reduce.1", "sort_kernel", "loop_select_fusion_2"]
    assert [t for _, t in events] == pytest.approx([2e-6, 5e-7, 1e-6, 7e-7])
    assert "Stream #13" in where
    plane.lines.append(NS(name="XLA Ops", events=[ev("fusion.1", 3000)]))  # a derived per-op line wins
    (name, t), = gpu_op_events(plane)[0]
    assert name == "fusion.1" and t == pytest.approx(3e-6)


def test_compile_tool_sums_xla_scoped_timers_by_label():
    from benchmarks.gpu_compile import timer_totals

    log = "\n".join([
        "I1215 17:06:15.07 1 hlo_pass_pipeline.cc:176] HLO pass: dce time: 7 us (7 us) (cumulative: 7 us, #called: 1)",
        "I1215 17:06:15.08 1 hlo_pass_pipeline.cc:176] HLO pass: dce time: 1.5 ms (1.5 ms) (cumulative: 1.5 ms)",
        "I1215 17:06:16.00 1 gpu_compiler.cc:1] GpuCompiler::RunBackend time: 2.25 s (2.25 s) (cumulative: 2.25 s)",
        "I1215 17:06:17.00 1 autotuner.cc:1] Autotuning time: 1.5 min (1.5 min)",
        "an unrelated line",
    ])
    assert timer_totals(log) == [("Autotuning", 90.0, 1), ("GpuCompiler::RunBackend", 2.25, 1),
                                 ("HLO pass: dce", 0.002, 2)]


def test_gpu_suite_extrapolates_a_call_linearly_only_from_a_full_batch():
    """As measured on an H200: one scenario 0.10 s, 1,024 in 0.51 s. From batch 1 the
    estimate for 1,024 is the last call's time (a lower bound), not 1,024 × 0.10 s; from 1,024 up it
    is linear."""
    from benchmarks.gpu_suite import call_estimate

    assert call_estimate((1, 0.10), 1024) == pytest.approx(0.10)
    assert call_estimate((1024, 0.51), 4096) == pytest.approx(2.04)
    assert call_estimate((4096, 1.85), 65536) == pytest.approx(29.6)


def test_roofline_tool_counts_one_iteration_of_a_loop():
    """A loop of L iterations, each one multiply-add over 1,000 floats of 8 scenarios, between 3,000
    flops before and after it: the count of the L-iteration program less that of the 0-iteration one
    is the body's 2,000 flops a scenario (the L-iteration program alone counts 5,000)."""
    from benchmarks.roofline_cpu import per_iteration

    def make(L):
        def one(x):
            x = x * 3.0 + 1.0
            return 2.0 * jax.lax.fori_loop(0, L, lambda i, y: y * 1.0001 + x, x)

        return jax.jit(jax.vmap(one))

    row = per_iteration(make, (200, 20000), 8, (jnp.ones((8, 1000), jnp.float32),))
    assert row["flops"] == pytest.approx(2000.0, rel=0.05)
    assert row["seconds"] > 0 and set(row["run_seconds"]) == {"200", "20000"}  # 19,800 trips apart


def test_benchmark_scenarios_are_the_per_scenario_draws():
    """The vmapped builder gives, field by field, what one make_scenario per scenario gave."""
    from benchmarks.nsga2_throughput import WRENCH, scenarios

    rng = np.random.default_rng(3)
    loop = []
    for _ in range(3):
        lon = np.deg2rad([0, 120, 240]) + rng.uniform(-0.2, 0.2, 3)
        loop.append(P.make_scenario(radius=0.062, mass=0.112, friction=rng.uniform(0.45, 0.7), grasp_limit=7.5,
                                    manipulation_limit=3.5, wrench=WRENCH, lat=rng.uniform(-0.1, 0.1, 3), lon=lon))
    want = jax.tree.map(lambda *a: jnp.stack(a), *loop)
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(scenarios(3, seed=3))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
