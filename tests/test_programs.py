"""Stored programs (jaxgrasp.programs): a later run loads the lowering instead of tracing, gets the same
answers, and never uses a program stored for other settings, shapes or a damaged file."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp import programs
from jaxgrasp.programs import Program


@pytest.fixture
def cache(tmp_path):
    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    yield tmp_path / "exported"
    jax.config.update("jax_compilation_cache_dir", old)


def test_a_stored_program_is_loaded_not_traced_and_answers_the_same(cache, monkeypatch):
    traces = []

    def fn(x, scale):
        traces.append(1)
        return {"y": jnp.sin(x) * scale[0], "n": jnp.sum(x > 0)}

    x, s = jnp.linspace(-1.0, 2.0, 7), jnp.array([3.0])
    first = Program(fn, "t", static=("a",))(x, s)
    assert len(traces) == 1 and len(list(cache.glob("*.bin"))) == 1
    again = Program(fn, "t", static=("a",))(x, s)  # a new process's program: loaded from the file
    assert len(traces) == 1
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(a, b), first, again))
    assert np.allclose(again["y"], np.sin(np.asarray(x)) * 3.0, rtol=1e-6) and int(again["n"]) == 5
    # other settings, another shape: their own programs, traced
    Program(fn, "t", static=("b",))(x, s)
    Program(fn, "t", static=("a",))(x[:5], s)
    assert len(traces) == 3 and len(list(cache.glob("*.bin"))) == 3
    # a damaged file is traced again and replaced
    for p in cache.glob("*.bin"):
        p.write_bytes(p.read_bytes()[:100])
    assert np.array_equal(Program(fn, "t", static=("a",))(x, s)["y"], first["y"]) and len(traces) == 4


def test_the_solver_with_compile_options_is_stored_and_a_new_run_gets_its_answers(cache, monkeypatch):
    """The layout search's solver (XLA options of its own) is exported, not silently traced each run."""
    from jaxgrasp.model.problem import Spec, make_scenario
    from jaxgrasp.numerics import solver_compiler_options
    from jaxgrasp.pipeline.solve import Settings, _solve_one, scenario_keys

    spec, st = Spec(num_contacts=3, search_layout=True), Settings(population=8, generations=2)
    sc = make_scenario(radius=0.03, mass=0.1, friction=0.5, grasp_limit=7.5, manipulation_limit=3.5,
                       wrench=[0, 0, 0, 0, 0, 0], include_gravity=True, lat=np.zeros(3),
                       lon=np.radians([0.0, 120.0, 240.0]), lat_bounds=(np.full(3, -0.5), np.full(3, 0.5)),
                       lon_bounds=(np.radians([-30.0, 90.0, 210.0]), np.radians([30.0, 150.0, 270.0])))
    batch = jax.tree.map(lambda a: jnp.stack([a, a]), sc)
    keys = scenario_keys(0, np.arange(2))

    def program():
        return Program(jax.vmap(lambda k, s: _solve_one(k, s, spec, st)), "batch_solver", (spec, st),
                       solver_compiler_options(True))

    first = program()(keys, batch)
    assert len(list(cache.glob("*.bin"))) == 1

    def no_tracing(*a, **k):
        raise AssertionError("traced again")

    monkeypatch.setattr(jax.export, "export", no_tracing)
    again = program()(keys, batch)
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(a, b, equal_nan=True), first, again))


def test_static_arguments_of_the_decorator_are_keywords():
    @programs.jit(static_argnames=("n",))
    def f(x, n=2):
        return x * n

    assert float(f(jnp.float32(2.0), n=3)) == 6.0 and float(f(jnp.float32(2.0))) == 4.0
    assert f._cache_size() == 2
    with pytest.raises(TypeError, match="not static arguments"):
        f(jnp.float32(1.0), y=2)


def test_a_program_traced_without_x64_is_not_reused_with_it(cache):
    prog = Program(lambda x: (x, jnp.zeros(2, dtype=float)), "t64")
    x = jnp.ones(2, jnp.float32)
    assert prog(x)[1].dtype == jnp.float32
    jax.config.update("jax_enable_x64", True)
    try:
        assert prog(x)[1].dtype == jnp.float64
        assert Program(lambda x: (x, jnp.zeros(2, dtype=float)), "t64")(x)[1].dtype == jnp.float64  # stored apart
    finally:
        jax.config.update("jax_enable_x64", False)
    assert prog._cache_size() == 2 and len(list(cache.glob("*.bin"))) == 2


def test_inside_another_trace_a_program_is_a_nested_jit(cache):
    """As the multi-process sweep's empty slot asks its shapes (jax.eval_shape) and a caller may jit around it."""
    prog = Program(lambda x: {"y": x * 2.0}, "nested")
    assert jax.eval_shape(prog, jax.ShapeDtypeStruct((3,), jnp.float32))["y"].shape == (3,)
    assert np.array_equal(jax.jit(lambda x: prog(x)["y"] + 1.0)(jnp.ones(3)), np.full(3, 3.0))
    assert np.array_equal(jax.vmap(lambda x: prog(x)["y"])(jnp.ones((2, 3))), np.full((2, 3), 2.0))
    assert prog._cache_size() == 0 and not list(cache.glob("*.bin"))  # nothing compiled or stored on its own


def test_a_static_argument_passed_at_its_default_shares_the_program(cache):
    traces = []

    @programs.jit(static_argnames=("power", "shift"))
    def f(x, power: int = 2, shift: float = 0.0):
        traces.append(1)
        return x**power + shift

    x = jnp.arange(3.0)
    assert np.array_equal(f(x), [0.0, 1.0, 4.0]) and np.array_equal(f(x, power=2, shift=0.0), [0.0, 1.0, 4.0])
    assert len(traces) == 1 and f._cache_size() == 1
    assert np.array_equal(f(x, power=3), [0.0, 1.0, 8.0]) and len(traces) == 2 and f._cache_size() == 2
