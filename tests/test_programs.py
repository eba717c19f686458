"""Compiled programs kept across processes (`fitters._programs`): traced once per
structure, loaded after, told apart by everything the trace depends on."""

from __future__ import annotations

import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import data_synth
import fitters
import invlight
from fitters._analysis import gram_blocks, value_gram
from fitters._programs import Program, _Kept


class Static:
    """A static first argument, as a Residuals is: described by its key."""

    def __init__(self, scale):
        self.scale = scale

    def key(self):
        return f"scale {self.scale!r}"


@pytest.fixture
def cache(cache_on):
    """The programs' folder of the test's own cache."""
    return cache_on / "programs"


def _counting():
    traces = []

    def scaled_sum(static, x, pair):
        traces.append(1)
        return static.scale * jnp.sum(x) + pair[0] * pair[1]

    return traces, scaled_sum


def test_traced_once_then_loaded_by_another_program(cache):
    traces, fn = _counting()
    x, pair = jnp.arange(5.0), (jnp.asarray(2.0), jnp.asarray(3.0))
    assert float(Program(fn)(Static(2.0), x, pair)) == 26.0
    assert len(traces) == 1 and len(list(cache.glob("scaled_sum-*.jaxexport"))) == 1
    # A new program (as in a new process): loaded, not traced; and the in-process memo.
    again = Program(fn)
    assert float(again(Static(2.0), x, pair)) == 26.0
    assert float(again(Static(2.0), x + 1, pair)) == 36.0
    assert len(traces) == 1
    # What the trace depends on tells programs apart: the static key, shapes, dtypes.
    assert float(again(Static(3.0), x, pair)) == 36.0
    assert float(again(Static(3.0), jnp.arange(6.0), pair)) == 51.0
    pair32 = tuple(jnp.asarray(p, jnp.float32) for p in pair)
    assert float(again(Static(3.0), jnp.arange(6.0, dtype=jnp.float32), pair32)) == 51.0
    assert len(traces) == 4 and len(list(cache.glob("*.jaxexport"))) == 4


def test_prepared_programs_compile_aside_and_take_numpy_inputs(cache):
    from concurrent.futures import ThreadPoolExecutor

    traces, fn = _counting()
    program = Program(fn)
    static, pair = Static(2.0), (np.asarray(2.0), np.asarray(3.0))
    leaves, future = program.prepare(static, np.arange(5.0), pair)  # traced now
    assert len(traces) == 1 and len(leaves) == 3
    # Calls with the structure find it; NumPy and JAX inputs are the same structure.
    assert float(program(static, np.arange(5.0), pair)) == 26.0
    assert float(program(static, jnp.arange(5.0), pair)) == 26.0
    assert future.done() and len(traces) == 1
    # From several threads at once: the same answers.
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda k: float(program(static, np.arange(5.0) + k, pair)), range(8)))
    assert got == [26.0 + 2 * 5 * k for k in range(8)] and len(traces) == 1


def test_remembered_results_only_for_the_same_inputs(cache_off):
    # A kept result is returned itself: the same object; a computed one is new.
    traces, fn = _counting()
    program = Program(fn, remember=2)
    static, device = Static(2.0), jnp.asarray(3.0)

    def call(x, a, b=device):
        return program(static, x, (a, b))

    first = call(np.arange(5.0), np.asarray(2.0))
    # Host inputs built anew with equal values, the same device array: the kept result.
    assert call(np.arange(5.0), np.asarray(2.0)) is first
    # Another value, dtype, or device array (equal values, another object): computed.
    assert float(call(np.arange(5.0) + 1, np.asarray(2.0))) == 36.0
    other = call(np.arange(5.0), np.asarray(2.0), jnp.asarray(3.0))
    assert other is not first and float(other) == 26.0
    x32, a32 = np.arange(5.0, dtype=np.float32), np.asarray(2.0, np.float32)
    assert float(call(x32, a32, device.astype(jnp.float32))) == 26.0
    # Only the `remember` newest are kept; a program without `remember` keeps none.
    again = call(np.arange(5.0), np.asarray(2.0))
    assert again is not first and float(again) == 26.0
    plain = Program(fn)
    assert plain(static, np.arange(5.0), (2.0, device)) is not plain(
        static, np.arange(5.0), (2.0, device)
    )


def test_an_unreadable_program_is_traced_anew(cache, capfd):
    traces, fn = _counting()
    x, pair = jnp.arange(5.0), (jnp.asarray(2.0), jnp.asarray(3.0))
    Program(fn)(Static(2.0), x, pair)
    (entry,) = cache.glob("*.jaxexport")
    entry.write_bytes(b"not a program")
    assert float(Program(fn)(Static(2.0), x, pair)) == 26.0
    assert "unreadable" in capfd.readouterr().err and len(traces) == 2
    assert entry.read_bytes() != b"not a program"  # stored again


def test_a_fresh_compile_is_kept_and_another_program_runs_it(cache, capfd):
    traces, fn = _counting()
    x, pair = jnp.arange(5.0), (jnp.asarray(2.0), jnp.asarray(3.0))
    assert float(Program(fn)(Static(2.0), x, pair)) == 26.0
    (kept,) = cache.glob("scaled_sum-*.xla")  # beside its program, by machine
    again = Program(fn)
    _, future = again.prepare(Static(2.0), x, pair)
    assert isinstance(future.result(), _Kept)  # read back: not lowered, not compiled
    assert float(again(Static(2.0), x, pair)) == 26.0
    assert float(again(Static(2.0), x + 1, pair)) == 36.0
    assert len(traces) == 1 and "warning" not in capfd.readouterr().err


@pytest.mark.parametrize("name", ["lm", "dogleg"])
def test_the_small_step_computes_what_the_usual_compile_does(cache, name):
    # The solver's step is compiled for a quick compile (`small`: XLA:CPU's options); its
    # steps from one state, and from its kept executable, are those of the usual compile.
    from fitters._solve import _advance, _blank_state
    from fitters._solvers import make_solver

    assert _advance.small  # (the fit's step; this test's own programs below)
    solver, n = make_solver(name, 1.5e-9, 1e-13), 5
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3 * n, n))
    hessian, grad = A.T @ A, rng.normal(size=n)
    args = (_blank_state(solver, n, np.float64), np.asarray(0.7), grad, hessian, np.asarray(True))
    plain = Program(_advance.fn)  # (another key: its executable is not the small one's)
    want = plain(solver, *args)
    small, again = Program(_advance.fn, small=True), Program(_advance.fn, small=True)
    for got in (small(solver, *args), again(solver, *args)):  # compiled, then read back
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-300)
    assert isinstance(again.prepare(solver, *args)[1].result(), _Kept)  # (read back)
    assert len(list(cache.glob("_advance-*.xla"))) == 2  # the plain compile's and the small
    # The next step, from the state the first gave.
    state = list(want[0])
    nxt = [
        p(solver, state, np.asarray(0.5), grad, hessian, np.asarray(False)) for p in (plain, small)
    ]
    for a, b in zip(*(jax.tree.leaves(x) for x in nxt)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-300)


def test_a_small_program_compiles_where_xla_lacks_its_options(cache_off, monkeypatch):
    import fitters._programs as programs

    monkeypatch.setattr(programs, "_SMALL", {"xla_no_such_option": False})  # (an older XLA)
    _, fn = _counting()
    x, pair = jnp.arange(5.0), (jnp.asarray(2.0), jnp.asarray(3.0))
    assert float(Program(fn, small=True)(Static(2.0), x, pair)) == 26.0


def test_an_unreadable_executable_costs_a_compile(cache, capfd):
    traces, fn = _counting()
    x, pair = jnp.arange(5.0), (jnp.asarray(2.0), jnp.asarray(3.0))
    assert float(Program(fn)(Static(2.0), x, pair)) == 26.0
    (kept,) = cache.glob("scaled_sum-*.xla")
    kept.write_bytes(b"not an executable")
    assert float(Program(fn)(Static(2.0), x, pair)) == 26.0
    assert capfd.readouterr().err.count("removed, compiling anew") == 1
    # Removed, and kept anew unless JAX's own cache served the compile (then not kept).
    assert not kept.exists() or kept.read_bytes() != b"not an executable"
    assert len(traces) == 1


# (In a process of its own: JAX decides once per process whether its cache is used.)
_WITHOUT_CODE = """
import sys
import jax, jax.numpy as jnp
from jax.experimental import serialize_executable
import invlight
from fitters._programs import Program

invlight.enable_compilation_cache(sys.argv[1])

def scaled_sum(static, x):
    return static.scale * jnp.sum(x)

class Static:
    scale = 2.0
    def key(self):
        return "scale 2.0"

x = jnp.arange(5.0)
first = Program(scaled_sum)
leaves, _ = first.prepare(Static(), x)
assert float(first(Static(), x)) == 20.0
entry = next(iter(first._compiled.values()))
exported, path = entry.exported, entry.path
(kept,) = path.parent.glob("scaled_sum-*.xla")
# What JAX's cache serves (its in-memory caches cleared) serializes without its code:
jax.clear_caches()
from_cache = jax.jit(exported.call).lower(*leaves).compile()
kept.write_bytes(serialize_executable.serialize(from_cache)[0])
assert float(Program(scaled_sum)(Static(), x)) == 20.0  # checked at its first call
assert not kept.exists()  # removed; and JAX's cache served the compile: not kept
"""


def test_an_executable_without_its_code_costs_a_compile(tmp_path):
    run = subprocess.run(
        [sys.executable, "-c", _WITHOUT_CODE, str(tmp_path / "cache")],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stderr.count("removed, compiling anew") == 1 and "not found" in run.stderr


def test_without_the_cache_nothing_is_written(tmp_path, cache_off):
    traces, fn = _counting()
    assert float(Program(fn)(Static(1.0), jnp.ones(3), (jnp.asarray(1.0),) * 2)) == 4.0
    assert len(traces) == 1 and not list(tmp_path.iterdir())


def test_the_products_loaded_equal_the_traced(cache):
    s = data_synth.make("spot_sphere", views=1, size=(24, 24), shading="vertex")
    with jax.enable_x64(True):
        problem = fitters.make_problem(s.scene, s.images, invlight.gbuffers(s.scene))
        params = fitters.free_parameters(s.scene)
        v = jnp.asarray([p.get(s.scene) for p in params])
        residuals = fitters.Residuals(s.scene, tuple(params))
        args = (residuals, v, problem, jnp.asarray(0.0))
        traced = Program(gram_blocks.fn)(*args)
        loaded = Program(gram_blocks.fn)(*args)
        direct = jax.jit(residuals.gauss_newton_blocks)(v, problem, jnp.asarray(0.0))
        # The fit's products: the blocks summed on the host, as gauss_newton sums them.
        summed = value_gram(*args)
        assembled = jax.jit(residuals.gauss_newton)(v, problem, jnp.asarray(0.0))
    assert len(list(cache.glob("gram_blocks-*.jaxexport"))) == 1
    for a, b, c in zip(*(jax.tree.leaves(x) for x in (traced, loaded, direct))):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    for a, b in zip(jax.tree.leaves(summed), jax.tree.leaves(assembled)):
        np.testing.assert_array_equal(a, b)
    # A value that is not free is part of the program, so of its key; the free values'
    # starts are not.
    light = eqx.tree_at(lambda li: li.position, s.scene.lights[0], np.array([0.5, 3.0, 1.0, 1.0]))
    other = s.scene.replace(lights=(light, *s.scene.lights[1:]))
    assert fitters.Residuals(other, tuple(params)).key() != residuals.key()
    light = eqx.tree_at(lambda li: li.spot_exponent, s.scene.lights[0], 3.0)
    other = s.scene.replace(lights=(light, *s.scene.lights[1:]))
    assert fitters.Residuals(other, tuple(params)).key() == residuals.key()


def test_scenes_that_differ_in_fixed_colours_share_their_programs(cache):
    """A fixed colour that is not zero is an input of the products' program, not a constant
    of its code: a scene with other known light colours runs the program traced for the
    first, and gets its own products from it."""
    s = data_synth.make("spot_sphere", views=1, size=(24, 24), shading="vertex")
    params = fitters.free_parameters(s.scene, ["material.diffuse", "material.shininess"])
    light = eqx.tree_at(lambda li: li.diffuse, s.scene.lights[0], np.array([0.3, 0.9, 0.5]))
    other = s.scene.replace(lights=(light, *s.scene.lights[1:]))
    traces = []

    def counted_products(*args):
        traces.append(1)
        return gram_blocks.fn(*args)

    products = Program(counted_products)
    with jax.enable_x64(True):
        gbufs = invlight.gbuffers(s.scene)
        for scene in (s.scene, other):
            residuals = fitters.Residuals(scene, tuple(params))
            assert "lights.0.diffuse" in [p.name for p in residuals.fixed_colours()]
            problem = fitters.make_problem(scene, s.images, gbufs)
            v = jnp.asarray([p.get(scene) for p in params])
            found = products(residuals, v, problem, jnp.asarray(0.0))
            direct = jax.jit(residuals.gauss_newton_blocks)(v, problem, jnp.asarray(0.0))
            for a, b in zip(jax.tree.leaves(found), jax.tree.leaves(direct)):
                np.testing.assert_array_equal(a, b)
    assert len(traces) == 1
    # A colour that is zero stays a constant: the terms it multiplies are not computed.
    dark = eqx.tree_at(lambda li: li.diffuse, s.scene.lights[0], np.zeros(3))
    dark = s.scene.replace(lights=(dark, *s.scene.lights[1:]))
    assert fitters.Residuals(dark, tuple(params)).key() != residuals.key()
