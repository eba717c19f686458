"""invlight.shade against Mesa's fixed-function lighting (llvmpipe through OSMesa).

Lit colours of points are read back from GL's feedback buffer, so the comparison is of
the lighting stage alone.  Points where the equation is discontinuous (a spot cone's
edge, n.VP = 0 where the highlight switches) are left out: there float32 rounding
decides which side a point lands on.  So is Mesa's one known deviation: with shininess
exactly 0 and n.h <= 0 it gives 0 where the spec's 0^0 = 1 gives 1.
"""

import math

import hypothesis.strategies as st
import mesa_gl
import numpy as np
import pytest
from helpers import random_points, random_scene
from hypothesis import given, settings

from invlight import Light, Material, shade

pytestmark = pytest.mark.mesa

OK, WHY = mesa_gl.available()
if not OK:
    pytest.skip(f"Mesa reference unavailable: {WHY}", allow_module_level=True)

TOL = 2e-5  # the bound; Mesa's float32 pow alone errs by up to 1.4e-5 at s = 128


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def well_posed(P, n, material, lights, margin=1e-4):
    """Points away from every discontinuity of the equation."""
    keep = np.ones(len(P), bool)
    for L in lights:
        pos = np.asarray(L.position, float)
        VP = _unit(np.broadcast_to(pos[:3], P.shape) if pos[3] == 0 else pos[:3] / pos[3] - P)
        keep &= np.abs(np.sum(n * VP, axis=1)) > margin
        if float(L.spot_cutoff) != 180:
            cos_a = -VP @ _unit(np.asarray(L.spot_direction, float))
            keep &= np.abs(cos_a - math.cos(math.radians(float(L.spot_cutoff)))) > margin
    return keep


def compare(P, n, material, lights, model):
    f32 = lambda t: np.asarray(t, np.float32)  # noqa: E731  GL sees float32 inputs
    P, n = f32(P), f32(n)
    expected = mesa_gl.shade_points(P, n, material, lights, model)
    got = np.asarray(shade(P, n, material, lights, model))
    keep = well_posed(P.astype(float), n.astype(float), material, lights)
    assert keep.mean() > 0.9
    err = np.abs(got - expected)[keep]
    assert err.max() <= TOL, f"max |invlight - Mesa| = {err.max():.2e}"
    return err


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 8), st.booleans())
def test_random_scenes_match_mesa(seed, n_lights, local_viewer):
    rng = np.random.default_rng(seed)
    material, lights, model = random_scene(rng, n_lights, local_viewer)
    P, n = random_points(rng, 2000, centre=(0.0, 0.0, 0.0), half_width=0.95)
    compare(P, n, material, lights, model)


@pytest.mark.parametrize("shininess", [1.0, 5.0, 64.0, 128.0])
@pytest.mark.parametrize("local_viewer", [False, True])
def test_highlights_match_mesa(shininess, local_viewer):
    rng = np.random.default_rng(int(shininess))
    material = Material(ambient=(0, 0, 0), diffuse=(0, 0, 0), specular=(1, 1, 1),
                        shininess=shininess)
    lights = [Light(position=(0.2, 0.5, 1.0, 0.0), diffuse=(0, 0, 0)),
              Light(position=(0.0, 0.0, 2.0, 1.0), diffuse=(0, 0, 0))]
    model = random_scene(rng, 1, local_viewer)[2]
    # Normals near the half vectors, so that the highlights are bright and steep.
    P, n = random_points(rng, 4000, centre=(0.0, 0.0, 0.0), half_width=0.9)
    n = _unit(np.array([0.1, 0.25, 1.0]) + 0.3 * rng.normal(size=P.shape))
    compare(P, n, material, lights, model)


def test_spotlights_of_every_width_match_mesa():
    rng = np.random.default_rng(7)
    material = Material(specular=(0.5, 0.5, 0.5), shininess=20.0)
    for cutoff, exponent in [(1.0, 0.0), (10.0, 128.0), (45.0, 2.0), (89.9, 0.0), (90.0, 1.0)]:
        light = Light(position=(0.0, 0.0, 1.5, 1.0), spot_direction=(0.0, 0.0, -1.0),
                      spot_cutoff=cutoff, spot_exponent=exponent, attenuation=(0.5, 0.2, 0.1))
        directional = Light(position=(0.0, 0.0, 1.0, 0.0), spot_cutoff=cutoff,
                            spot_direction=(0.1, 0.0, -1.0), spot_exponent=exponent)
        model = random_scene(rng, 1, False)[2]
        P, n = random_points(rng, 3000, centre=(0.0, 0.0, 0.0), half_width=0.95)
        compare(P, n, material, [light, directional], model)
