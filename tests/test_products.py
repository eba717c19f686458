"""The Gauss-Newton products of a fit (`Residuals.gauss_newton`: JᵀJ, Jᵀr, r), which
never form a per-pixel Jacobian, against the Jacobian itself (jax.jacfwd of the
residuals), in both shading modes, with censoring, robust losses and several chunks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import data_synth
import fitters
import invlight
from invlight.pytree import replace


def _case(preset, shading, clipped=None, subsample=1.0, loss="linear"):
    s = data_synth.make(preset, views=2, size=(28, 28), seed=1, shading=shading)
    scene, images = s.scene, s.images
    if clipped:
        # Integer files, whose pixels at 1 are censored (HDR scenes included): observed
        # images scaled by `clipped` and clipped, so that the prediction passes some
        # censored pixels (derivative 0 there) and not others.
        views = [dataclasses.replace(v, image=f"view{i}.png") for i, v in enumerate(scene.views)]
        scene = scene.replace(views=tuple(views))
        images = [np.minimum(im * clipped, 1.0) for im in images]
    problem = fitters.make_problem(scene, images, invlight.gbuffers(scene), subsample=subsample)
    params = fitters.free_parameters(s.scene)
    values = jnp.asarray([p.get(s.truth) for p in params]) * 1.03
    return fitters.Residuals(scene, tuple(params), loss), values, problem


CASES = [
    ("spot_sphere", "fragment", None, 1.0, "linear"),
    ("spot_sphere", "vertex", None, 1.0, "linear"),
    ("spot_sphere", "vertex", 1.3, 1.0, "linear"),
    ("extremes", "fragment", 1.3, 1.0, "linear"),
    ("orthographic", "vertex", None, 1.0, "huber"),
    # In the slow set (each ~10-15 s of the default run): clipping in fragment mode and
    # in a clamped vertex scene, huber on a pixel subsample, cauchy.
    pytest.param("spot_sphere", "vertex", None, 0.5, "huber", marks=pytest.mark.slow),
    pytest.param("vertex_gl", "vertex", 1.6, 1.0, "linear", marks=pytest.mark.slow),
    pytest.param("spot_sphere", "fragment", 1.3, 1.0, "linear", marks=pytest.mark.slow),
    pytest.param("vertex_gl", "vertex", 1.6, 1.0, "cauchy", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("preset, shading, clipped, subsample, loss", CASES)
def test_products_equal_the_jacobians(preset, shading, clipped, subsample, loss):
    with jax.enable_x64(True):
        residuals, values, problem = _case(preset, shading, clipped, subsample, loss)
        G, g, r = jax.jit(residuals.gauss_newton)(values, problem)
        J = jax.jit(jax.jacfwd(residuals))(values, problem)  # (op by op: ~10 s a case)
        r0 = jax.jit(residuals)(values, problem)
    if clipped:
        # Censored pixels both passed (r = 0: derivative 0, or 1/2 at a tie) and not.
        cens = np.asarray(problem.censored)
        passed = cens & (np.asarray(r0).reshape(-1, 3) == 0)
        assert cens.any()
        if not residuals.scene.light_model.clamp:  # (GL's clamp keeps predictions <= 1)
            assert passed.any() and (cens & ~passed).any()
    scale = np.abs(J.T @ J).max()
    np.testing.assert_allclose(fitters.flat_residuals(r), r0, rtol=0, atol=1e-13)
    np.testing.assert_allclose(G, J.T @ J, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(g, J.T @ r0, rtol=0, atol=1e-12 * np.sqrt(scale) * np.abs(r0).max())


# (The fragment case in the slow set: the same loop, ~12 s of the default run.)
@pytest.mark.parametrize("shading", [pytest.param("fragment", marks=pytest.mark.slow), "vertex"])
def test_products_blocked_equal_unblocked(shading, monkeypatch):
    # The nonlinear tangents a block of points at a time (`_rest_tangents`), blocks that
    # do not divide the points (the last one overlaps the one before), against one block
    # and against the whole chunk at once (the lights' geometry given, as a fit's is).
    import fitters._problem as products

    with jax.enable_x64(True):
        residuals, values, problem = _case("spot_sphere", shading)
        assert problem.frames.chunks[0].geometry is not None
        points = problem.frames.chunks[0].positions[0].shape[0]
        whole = jax.jit(residuals.gauss_newton)(values, problem)
        monkeypatch.setattr(products, "WHOLE_CHUNK", 0)
        monkeypatch.setattr(products, "POINT_BLOCK", 97)
        assert points > 3 * 97 and points % 97
        blocked = jax.jit(residuals.gauss_newton)(values, problem)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(blocked)):
        np.testing.assert_allclose(b, a, rtol=1e-13, atol=1e-13 * np.abs(a).max())


@pytest.mark.parametrize("shading", ["fragment", "vertex"])
def test_a_float32_problem_is_the_float64_one_rounded(shading):
    # make_problem builds in float64 and converts (fitters._problem.in_precision), and a
    # fit makes its float32 levels by converting the float64 problems it also needs: one
    # built in float32 must be the float64 one rounded, array by array, but for the
    # lights' geometry, which a float32 problem leaves to the shading.
    s = data_synth.make("vertex_gl", views=2, size=(28, 28), seed=1, shading=shading)
    gbufs = invlight.gbuffers(s.scene)
    with jax.enable_x64(True):
        wide = fitters.make_problem(s.scene, s.images, gbufs, subsample=0.5)
        narrow = fitters.make_problem(s.scene, s.images, gbufs, dtype=jnp.float32, subsample=0.5)
    assert all(c.geometry is not None for c in wide.frames.chunks)
    assert all(c.geometry is None for c in narrow.frames.chunks)
    wide = replace(wide, frames=invlight.without_light_geometry(wide.frames))
    (a, tree_a), (b, tree_b) = jax.tree.flatten(wide), jax.tree.flatten(narrow)
    assert tree_a == tree_b
    floats = 0
    for x, y in zip(a, b):
        if not isinstance(x, jax.Array):
            assert x == y
            continue
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            floats += 1
            assert x.dtype == np.float64 and y.dtype == np.float32
            np.testing.assert_array_equal(x.astype(np.float32), y)
        else:
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
    assert floats > 10


@pytest.mark.parametrize(
    "preset, shading",
    [
        ("torus_points", "fragment"),  # three positional lights
        ("vertex_gl", "vertex"),  # GL's clamp, two lights
        # (~14 s each of the default run: in the slow set)
        pytest.param("directional_emissive", "vertex", marks=pytest.mark.slow),  # directional
        pytest.param("orthographic", "fragment", marks=pytest.mark.slow),  # mixed, unattenuated
    ],
)
def test_the_light_geometry_computed_once_is_the_one_computed_in_the_shading(preset, shading):
    # A fit's problem holds its lights' geometry, computed once on the host
    # (`invlight.with_light_geometry`); the products shade from it.  They must be those
    # shaded from the points themselves, and a light whose position is free (traced)
    # must have its geometry computed in the shading.
    s = data_synth.make(preset, views=2, size=(28, 28), seed=1, shading=shading)
    scene = s.scene
    views = list(scene.views)  # a non-rigid view: a chunk of its own, in eye space
    views[1] = dataclasses.replace(views[1], view=np.diag([1.2, 0.9, 1.0, 1.0]) @ views[1].view)
    scene = scene.replace(views=tuple(views))
    params = fitters.free_parameters(scene)
    with jax.enable_x64(True):
        problem = fitters.make_problem(scene, s.images, invlight.gbuffers(scene))
        assert all(c.geometry is not None for c in problem.frames.chunks)
        bare = replace(problem, frames=invlight.without_light_geometry(problem.frames))
        for free in (params, [*params, *fitters.free_parameters(scene, ["lights.0.position"])]):
            residuals = fitters.Residuals(scene, tuple(free))
            v = jnp.asarray([p.get(s.truth) for p in free]) * 1.03
            given = jax.jit(residuals.gauss_newton)(v, problem)
            shaded = jax.jit(residuals.gauss_newton)(v, bare)
            for a, b in zip(jax.tree.leaves(given), jax.tree.leaves(shaded)):
                a, b = np.asarray(a), np.asarray(b)
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14 * np.abs(b).max())
