"""The forward model against hand-computed cases, an independent NumPy transcription,
finite differences, and the numerics rules at the ends of GL's ranges."""

import math

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, random_points, random_scene, reference_shade
from hypothesis import given, settings

import invlight
from invlight import Light, LightModel, Material, shade

BLACK = (0.0, 0.0, 0.0)
WHITE = (1.0, 1.0, 1.0)
DARK = Material(ambient=BLACK, diffuse=BLACK)  # contributes nothing unless a test says so
NO_AMBIENT = LightModel(ambient=BLACK)


def one(P, n, material, lights, model=NO_AMBIENT):
    return np.asarray(shade(np.array([P], float), np.array([n], float), material, lights, model))[0]


# --- the seed text's worked example and hand-computed terms ---------------------------


def test_seed_worked_example_attenuation():
    # k = (1.0, 0.1, 0.05) and d = 2 give att = 1 / 1.4 (seed, section 3).
    light = Light(position=(0, 0, 0, 1), attenuation=(1.0, 0.1, 0.05), specular=BLACK)
    c = one((0, 0, -2), (0, 0, 1), Material(ambient=BLACK, diffuse=WHITE), [light])
    np.testing.assert_allclose(c, 1 / 1.4, rtol=1e-14)
    assert abs(c[0] - 0.714) < 5e-4


def test_emission_only():
    c = one((0, 0, -1), (0, 0, 1), Material(emission=(0.1, 0.2, 0.3), ambient=BLACK,
                                              diffuse=BLACK), [])
    np.testing.assert_allclose(c, (0.1, 0.2, 0.3), rtol=1e-15)


def test_global_ambient_only():
    m = Material(ambient=(0.5, 0.25, 1.0), diffuse=BLACK)
    c = one((0, 0, -1), (0, 0, 1), m, [], LightModel(ambient=(0.2, 0.4, 0.6)))
    np.testing.assert_allclose(c, (0.1, 0.1, 0.6), rtol=1e-15)


def test_light_ambient_is_attenuated_and_independent_of_the_normal():
    light = Light(position=(0, 0, 0, 1), ambient=(0.5, 0.5, 0.5), diffuse=BLACK,
                  specular=BLACK, attenuation=(0, 0, 1))
    m = Material(ambient=(1.0, 0.5, 0.0), diffuse=BLACK)
    c = one((0, 0, -2), (0, 0, -1), m, [light])  # normal facing away: ambient stays
    np.testing.assert_allclose(c, np.array([0.5, 0.25, 0.0]) / 4, rtol=1e-14)


def test_diffuse_only_follows_lambert():
    light = Light(position=(0, math.sin(math.pi / 3), math.cos(math.pi / 3), 0), specular=BLACK)
    m = Material(ambient=BLACK, diffuse=(0.8, 0.4, 0.2))
    np.testing.assert_allclose(one((0, 0, -1), (0, 0, 1), m, [light]), (0.4, 0.2, 0.1),
                               rtol=1e-14)
    # Back-facing: max(n.VP, 0) = 0.
    np.testing.assert_allclose(one((0, 0, -1), (0, 0, -1), m, [light]), 0.0, atol=0)


@pytest.mark.parametrize("local_viewer", [False, True])
def test_specular_only_uses_the_half_vector(local_viewer):
    # Light along (1, 0, 1)/sqrt2 from P = (1, 0, -1).  The local viewer sees E = (-1, 0, 1)
    # / sqrt2, so h = (0, 0, 1) and n.h = 1; the infinite viewer has E = (0, 0, 1), so h is
    # halfway between (1,0,1)/sqrt2 and (0,0,1) and n.h = cos(22.5 deg).
    light = Light(position=(1, 0, 1, 0), diffuse=BLACK)
    m = Material(ambient=BLACK, diffuse=BLACK, specular=(1.0, 0.5, 0.25), shininess=10)
    c = one((1, 0, -1), (0, 0, 1), m, [light], LightModel(ambient=BLACK, local_viewer=local_viewer))
    n_dot_h = 1.0 if local_viewer else math.cos(math.radians(22.5))
    np.testing.assert_allclose(c, np.array([1.0, 0.5, 0.25]) * n_dot_h**10, rtol=1e-13)


def test_no_highlight_on_the_unlit_side():
    # n.VP < 0 but n.h > 0: f_i switches the specular term off.
    light = Light(position=(0, -1, 0.1, 0), diffuse=BLACK)
    m = Material(ambient=BLACK, diffuse=BLACK, specular=WHITE, shininess=1)
    assert np.all(one((0, 0, -1), (0, 0.2, 1), m, [light]) == 0)


def test_shininess_zero_gives_full_highlight_on_the_lit_side():
    # 0^0 = 1: with s = 0 the highlight is s_cm*s_cl wherever n.VP > 0, even where n.h = 0.
    light = Light(position=(1, 0, -1, 0), diffuse=BLACK)  # VP at 45 deg, h perpendicular
    m = Material(ambient=BLACK, diffuse=BLACK, specular=WHITE, shininess=0)
    np.testing.assert_allclose(one((0, 0, -1), (1, 0, 0), m, [light]), 1.0)


def spotlight(cutoff, exponent=0.0, **kw):
    return Light(position=(0, 0, 0, 1), spot_direction=(0, 0, -1), spot_cutoff=cutoff,
                 spot_exponent=exponent, specular=BLACK, **kw)


@pytest.mark.parametrize("angle, expected", [(0.0, 1.0), (59.9, 1.0), (60.1, 0.0), (89.0, 0.0)])
def test_spot_inside_and_outside(angle, expected):
    a = math.radians(angle)
    P = (math.sin(a), 0.0, -math.cos(a))
    n = tuple(-np.array(P))  # facing the light: n.VP = 1
    m = Material(ambient=BLACK, diffuse=WHITE)
    np.testing.assert_allclose(one(P, n, m, [spotlight(60.0)]), expected, atol=1e-15)


def test_spot_exponent_and_boundary():
    m = Material(ambient=BLACK, diffuse=WHITE)
    a = math.radians(30)
    P = (math.sin(a), 0.0, -math.cos(a))
    n = tuple(-np.array(P))
    np.testing.assert_allclose(one(P, n, m, [spotlight(45.0, 8.0)]), math.cos(a) ** 8,
                               rtol=1e-13)
    # On the boundary (cos angle == cos cutoff, exactly representable here): inside, spec's >=.
    c = float(jnp.cos(jnp.deg2rad(jnp.asarray(30.0, jnp.float64))))
    P = (float(np.sqrt(1 - c * c)), 0.0, -c)
    light = spotlight(30.0, 0.0)
    got = one(P, tuple(-np.array(P)), m, [light])
    cos_angle = -np.dot(-np.array(P) / np.linalg.norm(P), (0, 0, -1))
    assert got[0] == (1.0 if cos_angle >= c else 0.0)


def test_cutoff_180_is_no_spotlight():
    m = Material(ambient=BLACK, diffuse=WHITE)
    P = (0.0, 0.0, 1.0)  # behind the spot direction entirely
    np.testing.assert_allclose(one(P, (0, 0, -1), m, [spotlight(180.0, 128.0)]), 1.0)


def test_directional_light_is_unattenuated():
    light = Light(position=(0, 0, 1, 0), attenuation=(5.0, 3.0, 2.0), specular=BLACK)
    m = Material(ambient=BLACK, diffuse=WHITE)
    np.testing.assert_allclose(one((0, 0, -100), (0, 0, 1), m, [light]), 1.0)


def test_orthographic_rule_is_an_explicit_option():
    light = Light(position=(0, 0, 0, 1), attenuation=(1.0, 0.1, 0.05), specular=BLACK)
    m = Material(ambient=BLACK, diffuse=WHITE)
    P, n = np.array([[0, 0, -2.0]]), np.array([[0, 0, 1.0]])
    seed = LightModel(ambient=BLACK, orthographic_unattenuated=True)
    gl = LightModel(ambient=BLACK)
    assert float(shade(P, n, m, [light], gl, orthographic=True)[0, 0]) == pytest.approx(1 / 1.4)
    assert float(shade(P, n, m, [light], seed, orthographic=True)[0, 0]) == 1.0
    assert float(shade(P, n, m, [light], seed)[0, 0]) == pytest.approx(1 / 1.4)


def test_clamp_and_hdr():
    bright = Light(diffuse=(3.0, 3.0, 3.0), specular=BLACK)
    m = Material(ambient=BLACK, diffuse=WHITE)
    P, n = np.array([[0, 0, -1.0]]), np.array([[0, 0, 1.0]])
    assert float(shade(P, n, m, [bright], NO_AMBIENT)[0, 0]) == 1.0
    hdr = LightModel(ambient=BLACK, clamp=False)
    assert float(shade(P, n, m, [bright], hdr)[0, 0]) == 3.0


# --- an independent transcription, over random scenes -----------------------------------


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 8), st.booleans(), st.booleans())
def test_matches_independent_transcription(seed, n_lights, local_viewer, clamp):
    rng = np.random.default_rng(seed)
    material, lights, model = random_scene(rng, n_lights, local_viewer, clamp)
    P, n = random_points(rng, 64)
    got = np.asarray(shade(P, n, material, lights, model))
    np.testing.assert_allclose(got, reference_shade(P, n, material, lights, model),
                               rtol=1e-10, atol=1e-12)


def test_float32_agrees_with_float64():
    rng = np.random.default_rng(1)
    material, lights, model = random_scene(rng, 8, True, clamp=False)
    P, n = random_points(rng, 1000)
    f64 = np.asarray(shade(P, n, material, lights, model))
    f32 = shade(P.astype(np.float32), n.astype(np.float32), material, lights, model)
    assert f32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(f32), f64, rtol=2e-4, atol=2e-5)


@pytest.mark.parametrize("size", [invlight._shade.BLOCK + 3, invlight._shade.PARALLEL_POINTS + 5])
def test_blocked_evaluation_covers_every_point(size):
    # Past BLOCK points the kernel runs in blocks (larger ones from PARALLEL_POINTS on),
    # the last overlapping the one before: every point, the last ones included, is shaded
    # as the unblocked kernel shades it (slices shorter than BLOCK), and the points at the
    # blocks' edges and the tail as the reference does (per point in Python: a sample).
    rng = np.random.default_rng(4)
    material, lights, model = random_scene(rng, 2, True, clamp=False)
    P, n = random_points(rng, size)
    shade_jit = jax.jit(lambda P, n: shade(P, n, material, lights, model))
    got = np.asarray(shade_jit(P, n))
    piece = invlight._shade.BLOCK - 1
    unblocked = [shade_jit(P[i : i + piece], n[i : i + piece]) for i in range(0, size, piece)]
    np.testing.assert_allclose(got, np.concatenate(unblocked), rtol=1e-12, atol=1e-14)
    large = size >= invlight._shade.PARALLEL_POINTS
    block = invlight._shade.PARALLEL_BLOCK if large else invlight._shade.BLOCK
    edges = {i for k in range(size // block + 1) for i in range(k * block - 2, k * block + 2)}
    sample = sorted(i for i in edges | set(range(size - 8, size)) if 0 <= i < size)
    np.testing.assert_allclose(got[sample], reference_shade(P[sample], n[sample], material, lights,
                                                            model), rtol=1e-10, atol=1e-12)


def test_any_number_of_lights():
    rng = np.random.default_rng(2)
    material, lights, model = random_scene(rng, 20, False, clamp=False)
    P, n = random_points(rng, 16)
    np.testing.assert_allclose(np.asarray(shade(P, n, material, lights, model)),
                               reference_shade(P, n, material, lights, model), rtol=1e-10)


def test_traced_records_take_the_general_path():
    # Under jit every field is a tracer: the same numbers must come out, including
    # directional lights, cutoff 180, attenuation (1, 0, 0) and zero colours.
    rng = np.random.default_rng(3)
    material, lights, model = random_scene(rng, 6, True)
    lights.append(Light())  # GL's LIGHT0 defaults: directional, no spot, no attenuation
    material = eqx.tree_at(lambda m: m.emission, material, np.zeros(3))
    P, n = random_points(rng, 100)
    eager = shade(P, n, material, lights, model)
    traced = jax.jit(shade)(P, n, material, lights, model)
    np.testing.assert_allclose(np.asarray(traced), np.asarray(eager), rtol=1e-13, atol=1e-15)


# --- the colours' split (shade_basis_soa, basis_colours) -----------------------------------


def _split_lights():
    """Lights whose ambient term is a constant (unattenuated, no spot) or scaled."""
    plain = Light(position=(0.5, 1.0, 0.5, 1), ambient=(0.2, 0.1, 0.3))  # attenuation (1, 0, 0)
    attenuated = Light(position=(-1.0, 0.5, 1.0, 1), ambient=(0.1, 0.3, 0.2),
                       attenuation=(0.5, 0.2, 0.1))
    spot = Light(position=(0.0, 2.0, 0.0, 1), ambient=(0.3, 0.3, 0.1),
                 spot_direction=(0, -1, -1), spot_cutoff=60.0, spot_exponent=4.0)
    directional = Light(position=(0, 1, 1, 0), ambient=(0.1, 0.1, 0.1), specular=BLACK)
    return [plain, attenuated, spot, directional]


@pytest.mark.parametrize(
    "traced, orthographic, clamp",
    [(False, False, False), (False, True, True), (False, "per point", False),
     (True, False, True), (True, True, False), (True, "per point", True)],
)
def test_basis_split_rebuilds_the_colour(traced, orthographic, clamp):
    # constant + sum_t factors[t] colours[t] (clamped as GL clamps) is the colour shade
    # gives, for every kind of term; basis_colours gives the split's constant and colours
    # from the records alone, with the seed's orthographic rule moving an attenuated
    # light's ambient term into the constant where it applies (per point: never).
    rng = np.random.default_rng(7)
    P, n = random_points(rng, 40)
    columns = lambda a: tuple(a[:, j] for j in range(3))  # noqa: E731
    ortho = np.arange(40) % 2 == 0 if orthographic == "per point" else orthographic
    material = Material(emission=(0.05, 0.1, 0.0), ambient=(0.5, 0.4, 0.3),
                        diffuse=(0.6, 0.7, 0.2), specular=(0.3, 0.3, 0.9), shininess=20.0)
    model = LightModel(ambient=(0.2, 0.2, 0.2), local_viewer=True, clamp=clamp,
                       orthographic_unattenuated=True)
    lights = _split_lights()

    def split(material, lights):
        basis = invlight.shade_basis_soa(columns(P), columns(n), material, lights, model,
                                         orthographic=ortho, channels=True)
        colours = invlight.basis_colours(material, lights, model, orthographic=ortho,
                                         dtype=jnp.float64)
        return basis, colours

    (constant, colours, factors, channels), (c0, cols0) = (
        jax.jit(split) if traced else split)(material, lights)
    per_point = np.reshape(ortho, (-1, 1)) if orthographic == "per point" else ortho
    expected = np.asarray(shade(P, n, material, lights, model, orthographic=per_point))
    rebuilt = [invlight.basis_channel(constant[k], colours[:, k], factors, model)
               for k in range(3)]
    np.testing.assert_allclose(np.stack(rebuilt, 1), expected, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(np.stack(channels, 1), expected, rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(c0), np.asarray(constant))
    np.testing.assert_array_equal(np.asarray(cols0), np.asarray(colours))
    # Concrete records: each light's diffuse (and specular: not the directional one's),
    # the ambient of the scaled ones: the spot's always, the attenuated one's unless the
    # orthographic rule makes it unattenuated at every point.  Traced: every term.
    expected_terms = 12 if traced else 8 + (orthographic is not True)
    assert colours.shape == (expected_terms, 3)


# --- derivatives -------------------------------------------------------------------------


def _flat_function(P, n, material, lights, model):
    """shade as a function of one flat float64 vector of every numeric field."""
    leaves, treedef = jax.tree_util.tree_flatten((material, lights, model))
    sizes = [np.size(x) for x in leaves]
    shapes = [np.shape(x) for x in leaves]
    x0 = np.concatenate([np.ravel(np.asarray(x, float)) for x in leaves])

    def f(x):
        parts = jnp.split(x, np.cumsum(sizes)[:-1])
        m, ls, lm = jax.tree_util.tree_unflatten(
            treedef, [p.reshape(s) for p, s in zip(parts, shapes)])
        return shade(P, n, m, ls, lm)

    return f, x0


@pytest.mark.slow  # (~40 s of the default run; the products' tests check derivatives there)
def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(4)
    material, lights, model = random_scene(rng, 3, True, clamp=False)
    P, n = random_points(rng, 20)
    f, x0 = _flat_function(P, n, material, lights, model)
    f_jit = jax.jit(f)
    fd = central_difference(lambda x: np.asarray(f_jit(jnp.asarray(x))), x0, h=1e-6)
    np.testing.assert_allclose(np.asarray(jax.jacfwd(f)(x0)), fd, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.jacrev(f)(x0)), fd, rtol=1e-5, atol=1e-6)


# The ends of GL's ranges and the degenerate geometry the numerics rules name.
EXTREMES = {
    "shininess 0": dict(shininess=0.0),
    "shininess tiny": dict(shininess=1e-7),
    "shininess 128": dict(shininess=128.0),
    "exponent 0": dict(spot_exponent=0.0),
    "exponent tiny": dict(spot_exponent=1e-7),
    "exponent 128": dict(spot_exponent=128.0),
    "cutoff 0": dict(spot_cutoff=0.0),
    "cutoff tiny": dict(spot_cutoff=1e-4),
    "cutoff 90": dict(spot_cutoff=90.0),
    "cutoff 180": dict(spot_cutoff=180.0),
    "k1 = k2 = 0": dict(attenuation=(1.0, 0.0, 0.0)),
    "k0 = 0": dict(attenuation=(0.0, 1.0, 0.0)),
    "huge k1 and k2": dict(attenuation=(1.0, 1e6, 1e6)),
    "directional": dict(position=(0.0, 0.0, 1.0, 0.0)),
    "light on the surface": dict(position=(0.0, 0.0, -1.0, 1.0)),
    "light 1e-12 off the surface": dict(position=(0.0, 0.0, -1.0 + 1e-12, 1.0)),
    "light 1e-30 off the surface": dict(position=(1e-30, 0.0, -1.0, 1.0)),
}


def _extreme_setup(case, dtype):
    mat_kw = {k: v for k, v in EXTREMES[case].items() if k == "shininess"}
    light_kw = {k: v for k, v in EXTREMES[case].items() if k != "shininess"}
    light_kw.setdefault("position", (0.3, 0.2, 0.5, 1.0))
    light_kw.setdefault("spot_cutoff", 45.0)
    light_kw.setdefault("spot_exponent", 2.0)
    light_kw.setdefault("attenuation", (1.0, 0.5, 0.25))
    material = Material(emission=(0.1, 0.1, 0.1), specular=(0.5, 0.5, 0.5),
                        **{"shininess": 10.0, **mat_kw})
    light = Light(ambient=(0.1, 0.1, 0.1), spot_direction=(0.0, 0.0, -1.0), **light_kw)
    # Points that hit the degenerate cases: n.VP = 0 exactly (grazing, light in the
    # tangent plane), a normal perpendicular to the view, the spot axis, the point where a
    # light on the surface sits, and an ordinary point.
    P = np.array([[0.0, 0.0, -1.0], [0.3, 0.2, -1.0], [0.5, -0.5, -2.0], [0.0, 0.0, -3.0],
                  [0.0, 0.0, 0.0]], dtype)
    n = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0],
                  [0.0, 0.0, 1.0]], dtype)
    return P, n, material, light


# In the default run: float64 with an infinite viewer; the rest (~35 s more) in the slow set.
@pytest.mark.parametrize(
    "dtype, local_viewer",
    [
        (np.float64, False),
        pytest.param(np.float64, True, marks=pytest.mark.slow),
        pytest.param(np.float32, False, marks=pytest.mark.slow),
        pytest.param(np.float32, True, marks=pytest.mark.slow),
    ],
)
def test_values_and_jacobians_finite_at_the_extremes(dtype, local_viewer):
    # Every case traced through the general path at once: the records of all cases are
    # stacked and vmapped, and jitted, so that each Jacobian mode compiles once (op by op,
    # eagerly, the three cost 30 s).
    cases = sorted(EXTREMES)
    setups = [_extreme_setup(case, dtype) for case in cases]
    P, n = setups[0][0], setups[0][1]
    stack = lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs]), dtype)  # noqa: E731
    materials = jax.tree_util.tree_map(stack, *[s[2] for s in setups])
    lights = jax.tree_util.tree_map(stack, *[s[3] for s in setups])
    model = LightModel(local_viewer=local_viewer, clamp=False)
    model = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), model)

    def f(m, li, lm):
        return shade(P, n, m, [li], lm)

    def finite(tree):
        leaves = [np.asarray(x).reshape(len(cases), -1) for x in jax.tree_util.tree_leaves(tree)]
        return np.all(np.isfinite(np.concatenate(leaves, axis=1)), axis=1)

    values = jax.jit(jax.vmap(f, in_axes=(0, 0, None)))(materials, lights, model)
    bad = [c for c, ok in zip(cases, finite(values)) if not ok]
    assert not bad, f"non-finite values: {bad}"
    for jac in (jax.jacfwd, jax.jacrev):
        J = jax.jit(jax.vmap(jac(f, argnums=(0, 1, 2)), in_axes=(0, 0, None)))(
            materials, lights, model
        )
        bad = [c for c, ok in zip(cases, finite(J)) if not ok]
        assert not bad, f"non-finite {jac.__name__}: {bad}"
    # The concrete, specialised path of each case gives the values of the traced one.
    for case, (_, _, m, li), traced in zip(cases, setups, np.asarray(values)):
        concrete = np.asarray(shade(P, n, m, [li], LightModel(local_viewer=local_viewer,
                                                                 clamp=False)))
        np.testing.assert_allclose(concrete, traced, err_msg=case,
                                   rtol=1e-5 if dtype == np.float32 else 1e-12, atol=1e-6)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_normalize_is_exact_and_finite_over_the_whole_exponent_range(dtype):
    # `_normalize` scales each vector by a power of two from its largest component's
    # exponent bits: from the smallest normal float to the largest finite vector, the unit
    # vector, the length and their derivatives (GL's geometry: (dv - u (u.dv)) / |v| and
    # u.dv) match float64 NumPy; below the smallest normal the vector counts as zero.
    # (XLA:CPU treats subnormal inputs as zero, so every component here is normal.)
    from invlight._shade import _normalize

    info = np.finfo(dtype)
    direction = np.array([0.6, -0.48, 0.64])  # unit, every component non-zero
    scales = np.array([info.tiny / 0.47, info.tiny * 3, 1e-20, 1.0, 1e20, info.max / 2])
    V = (scales[:, None] * direction).astype(dtype)
    dV = np.tile(np.array([0.3, 0.2, -0.1], dtype), (len(scales), 1))

    def f(x, y, z):
        unit, length = _normalize((x, y, z))
        return (*unit, length)

    cols = lambda A: tuple(jnp.asarray(A[:, i]) for i in range(3))  # noqa: E731
    values, tangents = jax.jit(lambda v, t: jax.jvp(f, v, t))(cols(V), cols(dV))
    values, tangents = np.stack(values, 1), np.stack(tangents, 1)
    v64 = V.astype(np.float64)
    length = np.sqrt(np.sum((v64 / scales[:, None]) ** 2, 1)) * scales
    unit = v64 / length[:, None]
    along = np.sum(unit * dV, 1)
    d_unit = (dV - unit * along[:, None]) / length[:, None]
    rtol = 4 * info.eps
    np.testing.assert_allclose(values[:, :3], unit, rtol=rtol)
    np.testing.assert_allclose(values[:, 3], length, rtol=rtol)
    # (true sizes below the smallest normal flush to zero: |v| near the largest float)
    np.testing.assert_allclose(tangents[:, :3], d_unit, rtol=rtol, atol=info.tiny)
    # (u.dv = 0.02 is a sum of terms of up to 0.18: its error is absolute)
    np.testing.assert_allclose(tangents[:, 3], along, rtol=rtol, atol=rtol)
    zero, subnormal = np.zeros(3, dtype), (direction * info.tiny / 4).astype(dtype)
    for v in (zero, subnormal):
        out, d = jax.jvp(f, tuple(jnp.asarray(c) for c in v), tuple(jnp.ones((), dtype) for _ in v))
        assert np.all(np.asarray(out) == 0) and np.all(np.asarray(d) == 0)


# --- model only what the scene requires --------------------------------------------------


def _primitives(material, lights, model=LightModel()):
    P, n = np.zeros((4, 3)), np.tile([0.0, 0.0, 1.0], (4, 1))
    jaxpr = jax.make_jaxpr(lambda P, n: shade(P, n, material, lights, model))(P, n)
    names = []

    def walk(j):
        for eqn in j.eqns:
            names.append(eqn.primitive.name)
            for param in eqn.params.values():
                for sub in param if isinstance(param, (tuple, list)) else (param,):
                    if hasattr(sub, "eqns"):
                        walk(sub)
                    elif hasattr(sub, "jaxpr") and hasattr(sub.jaxpr, "eqns"):
                        walk(sub.jaxpr)

    walk(jaxpr.jaxpr)
    return names


def test_absent_terms_are_not_computed():
    plain = Material()  # no emission, no specular
    full = Material(emission=(0.1, 0, 0), specular=WHITE, shininess=5.0)
    spot = Light(position=(0, 0, 0, 1), spot_cutoff=30.0, spot_exponent=2.0,
                 attenuation=(1.0, 0.1, 0.01))
    # GL's default light (directional, cutoff 180, att (1, 0, 0)) and no specular: no
    # pow, exp, log, cos, division by a distance; nothing spot- or attenuation-shaped.
    simple = _primitives(plain, [Light(specular=BLACK)])
    for absent in ("exp", "log", "pow", "cos", "custom_jvp_call"):
        assert absent not in simple
    everything = _primitives(full, [spot])
    assert everything.count("exp") == 2  # the specular and the spot power (`_pow`)
    assert "cos" in everything
    assert len(simple) < len(everything) / 3
    # Each feature alone adds its own work.
    spec_only = _primitives(full, [Light()])
    assert spec_only.count("exp") == 1 and "cos" not in spec_only
    cone_only = _primitives(plain, [Light(position=(0, 0, 0, 1), spot_cutoff=30.0)])
    assert "cos" in cone_only and "exp" not in cone_only  # exponent 0: a step
    att_only = _primitives(plain, [Light(position=(0, 0, 0, 1), attenuation=(1, 0.1, 0))])
    point_only = _primitives(plain, [Light(position=(0, 0, 0, 1))])
    assert len(att_only) > len(point_only) and "cos" not in att_only


# --- validation -------------------------------------------------------------------------


@pytest.mark.parametrize("record, kw, words", [
    (Material, dict(shininess=200.0), ["Material.shininess", "[0, 128]", "200"]),
    (Material, dict(shininess=-1.0), ["Material.shininess", "[0, 128]"]),
    (Material, dict(diffuse=(-0.1, 0.0, 0.0)), ["Material.diffuse", ">= 0", "-0.1"]),
    (Material, dict(diffuse=(1.0, 1.0)), ["Material.diffuse", "shape (3,)"]),
    (Material, dict(emission=(float("nan"), 0.0, 0.0)), ["Material.emission", "finite"]),
    (Light, dict(spot_cutoff=120.0), ["Light.spot_cutoff", "[0, 90] or be 180", "120"]),
    (Light, dict(spot_cutoff=-1.0), ["Light.spot_cutoff"]),
    (Light, dict(spot_exponent=129.0), ["Light.spot_exponent", "[0, 128]"]),
    (Light, dict(attenuation=(0.0, 0.0, 0.0)), ["Light.attenuation", "all zero"]),
    (Light, dict(attenuation=(1.0, -0.1, 0.0)), ["Light.attenuation", ">= 0"]),
    (Light, dict(position=(0.0, 0.0, 1.0)), ["Light.position", "shape (4,)"]),
    (Light, dict(position=(0.0, float("inf"), 1.0, 0.0)), ["Light.position", "finite"]),
    (Light, dict(spot_direction=(0.0, 0.0, 0.0)), ["Light.spot_direction", "non-zero"]),
    (LightModel, dict(ambient=(2.0, 0.0, -1.0)), ["LightModel.ambient", ">= 0"]),
    (LightModel, dict(local_viewer="yes"), ["LightModel.local_viewer"]),
])
def test_out_of_range_values_name_field_value_and_range(record, kw, words):
    with pytest.raises(ValueError) as info:
        record(**kw)
    for w in words:
        assert w in str(info.value)


def test_records_accept_lists_numpy_jax_and_keep_gl_defaults():
    light = Light()
    np.testing.assert_array_equal(light.position, (0, 0, 1, 0))
    np.testing.assert_array_equal(light.diffuse, (1, 1, 1))
    assert float(light.spot_cutoff) == 180.0
    np.testing.assert_array_equal(Material().ambient, (0.2, 0.2, 0.2))
    np.testing.assert_array_equal(Material().diffuse, (0.8, 0.8, 0.8))
    np.testing.assert_array_equal(LightModel().ambient, (0.2, 0.2, 0.2))
    assert not LightModel().local_viewer and LightModel().clamp
    m = Material(diffuse=jnp.ones(3, jnp.float32), specular=np.ones(3), shininess=3)
    assert m.diffuse.dtype == jnp.float32
    with pytest.raises(AttributeError):
        m.shininess = 4.0  # immutable


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="`normals`"):
        shade(np.zeros((3, 3)), np.zeros((2, 3)), Material(), [Light()])
    with pytest.raises(ValueError, match="`positions`"):
        shade(np.zeros((3, 4)), np.zeros((3, 4)), Material(), [Light()])


def test_public_surface():
    assert invlight.shade is shade
    assert isinstance(invlight.__version__, str)
