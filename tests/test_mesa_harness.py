"""The Mesa reference harness, checked against hand-computed values (no invlight here).

If these fail, comparisons of invlight against Mesa mean nothing, so each test
pins one piece of the harness (state set-up, feedback parsing and order, matrix
and light-space conventions, image orientation) with a value worked out by hand.
"""

from types import SimpleNamespace

import mesa_gl
import numpy as np
import pytest

pytestmark = pytest.mark.mesa

OK, REASON = mesa_gl.available()
if not OK:
    pytest.skip(REASON, allow_module_level=True)

# GL computes in float32; a few ulp of 1 covers every value below except pow.
ATOL = 2e-6


def material(**kw):
    fields = dict(
        emission=[0, 0, 0], ambient=[0, 0, 0], diffuse=[0, 0, 0], specular=[0, 0, 0], shininess=0.0
    )
    return SimpleNamespace(**(fields | kw))


def light(**kw):
    # GL's defaults for a light other than LIGHT0: no colour, directional along +z.
    fields = dict(
        position=[0, 0, 1, 0],
        ambient=[0, 0, 0],
        diffuse=[0, 0, 0],
        specular=[0, 0, 0],
        spot_direction=[0, 0, -1],
        spot_exponent=0.0,
        spot_cutoff=180.0,
        attenuation=[1, 0, 0],
    )
    return SimpleNamespace(**(fields | kw))


def light_model(ambient=(0, 0, 0), local_viewer=False):
    return SimpleNamespace(ambient=list(ambient), local_viewer=local_viewer, clamp=True)


def one_point(mat, lights, lm=None, position=(0, 0, 0), normal=(0, 0, 1)):
    out = mesa_gl.shade_points([position], [normal], mat, lights, lm or light_model())
    assert out.shape == (1, 3)
    return out[0]


def test_context_info():
    info = mesa_gl.info()
    assert info["renderer"] and info["version"]
    assert info["max_lights"] >= 8


def test_emission_only():
    e = [0.1, 0.25, 0.7]
    np.testing.assert_allclose(one_point(material(emission=e), []), e, atol=ATOL)


def test_global_ambient_only():
    a_cm, a_cs = np.array([0.5, 0.8, 0.2]), np.array([0.4, 0.3, 0.9])
    got = one_point(material(ambient=a_cm), [], light_model(ambient=a_cs))
    np.testing.assert_allclose(got, a_cm * a_cs, atol=ATOL)


def test_directional_diffuse():
    d_cm, d_cl = np.array([0.9, 0.5, 0.3]), np.array([0.7, 1.0, 0.6])
    to_light = np.array([1.0, 2.0, 2.0]) / 3.0  # unit, so n·L is exact in decimal
    normals = np.array([[0, 0, 1], [1, 0, 0], [0, 0, -1], [0.6, 0.0, 0.8]])
    got = mesa_gl.shade_points(
        np.zeros((4, 3)),
        normals,
        material(diffuse=d_cm),
        [light(position=[*to_light, 0], diffuse=d_cl)],
        light_model(),
    )
    n_dot_l = np.maximum(normals @ to_light, 0)  # 2/3, 1/3, 0 (back side), 1.4/3
    np.testing.assert_allclose(got, n_dot_l[:, None] * d_cm * d_cl, atol=ATOL)


def test_positional_attenuation_seed_example():
    # The seed's worked example: k = (1, 0.1, 0.05), d = 2 -> att = 1 / 1.4.
    lit = light(position=[0, 0, 1.5, 1], diffuse=[1, 1, 1], attenuation=[1, 0.1, 0.05])
    got = one_point(material(diffuse=[0.7, 0.7, 0.7]), [lit], position=(0, 0, -0.5))
    np.testing.assert_allclose(got, 0.7 / 1.4, atol=ATOL)


def test_light_ambient_is_attenuated_and_spotted():
    lit = light(
        position=[0, 0, 1.5, 1],
        ambient=[1, 0.5, 0.25],
        attenuation=[0, 0, 1],
        spot_direction=[0, 0, -1],
        spot_cutoff=45.0,
        spot_exponent=1.0,
    )
    got = one_point(material(ambient=[0.8, 0.8, 0.8]), [lit], position=(0, 0, -0.5))
    np.testing.assert_allclose(got, 0.8 * np.array([1, 0.5, 0.25]) / 4, atol=ATOL)


@pytest.mark.parametrize("angle, expected", [(10.0, np.cos(np.radians(10)) ** 2), (40.0, 0.0)])
def test_spotlight_inside_outside(angle, expected):
    # Light at (0, 0, 0.5) pointing down -z with a 30 degree cone, exponent 2; the
    # point sits `angle` degrees off the axis at distance 0.5, on the light's side.
    t = np.radians(angle)
    point = (0.5 * np.sin(t), 0.0, 0.5 - 0.5 * np.cos(t))
    lit = light(position=[0, 0, 0.5, 1], ambient=[1, 1, 1], spot_cutoff=30.0, spot_exponent=2.0)
    got = one_point(material(ambient=[1, 1, 1]), [lit], position=point)
    np.testing.assert_allclose(got, expected, atol=ATOL)


def test_specular_power():
    # Directional light along +z with an infinite viewer: h = (0, 0, 1) exactly,
    # so with a normal (0, 0, c) the highlight is c**s with n·h = c exact.
    c = np.array([1.0, 0.9, 0.5, 0.25])
    normals = np.stack([np.zeros(4), np.zeros(4), c], axis=1)
    for s in (1.0, 10.0, 128.0):
        got = mesa_gl.shade_points(
            np.zeros((4, 3)),
            normals,
            material(specular=[1, 1, 1], shininess=s),
            [light(specular=[1, 1, 1])],
            light_model(),
        )
        # llvmpipe's pow is exp2(s*log2(x)) from polynomials: relative error ~1.1e-7*s.
        np.testing.assert_allclose(got[:, 0], c**s, rtol=2e-7 * s + 1e-6, atol=1e-30)


def test_local_viewer_half_vector():
    # The light is straight above the point (VP = +z). An infinite viewer has E = +z,
    # so h = +z and n·h = 1; a local viewer looks from the origin, off the point's
    # normal, which tilts h and dims the highlight to h_z**s.
    point, normal = (0.5, 0.0, -0.5), (0.0, 0.0, 1.0)
    lit = light(position=[0.5, 0, 0.5, 1], specular=[1, 1, 1])
    mat = material(specular=[1, 1, 1], shininess=4.0)
    e = -np.array(point) / np.linalg.norm(point)
    h = (np.array([0, 0, 1.0]) + e) / np.linalg.norm(np.array([0, 0, 1.0]) + e)
    got_local = one_point(mat, [lit], light_model(local_viewer=True), point, normal)
    got_inf = one_point(mat, [lit], light_model(local_viewer=False), point, normal)
    np.testing.assert_allclose(got_local, h[2] ** 4, rtol=1e-5)
    np.testing.assert_allclose(got_inf, 1.0, atol=ATOL)


def test_colours_are_clamped():
    got = one_point(material(emission=[2.0, 0.5, -1.0]), [])
    np.testing.assert_allclose(got, [1.0, 0.5, 0.0], atol=ATOL)


def test_many_points_keep_their_order():
    # More points than one feedback draw holds, each with its own colour.
    n = 70_000
    t = np.linspace(0, np.pi, n)
    normals = np.stack([np.sin(t), np.zeros(n), np.cos(t)], axis=1)
    rng = np.random.default_rng(1)
    positions = rng.uniform(-0.99, 0.99, (n, 3))
    got = mesa_gl.shade_points(
        positions, normals, material(diffuse=[1, 1, 1]), [light(diffuse=[1, 1, 1])], light_model()
    )
    assert got.shape == (n, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got[:, 1], np.maximum(np.cos(t), 0), atol=ATOL)


def test_points_outside_clip_volume_are_rejected():
    with pytest.raises(ValueError, match="clip volume"):
        mesa_gl.shade_points([(0, 0, 1.0)], [(0, 0, 1)], material(), [], light_model())


def test_too_many_lights_rejected():
    lights = [light()] * (mesa_gl.info()["max_lights"] + 1)
    with pytest.raises(ValueError, match="GL_MAX_LIGHTS"):
        mesa_gl.shade_points([(0, 0, 0)], [(0, 0, 1)], material(), lights, light_model())


def test_invalid_parameter_raises_and_context_recovers():
    from OpenGL.error import GLError

    with pytest.raises(GLError):  # GL rejects a cutoff outside [0, 90] and 180
        one_point(material(), [light(spot_cutoff=100.0)])
    np.testing.assert_allclose(one_point(material(emission=[0.5] * 3), []), 0.5, atol=ATOL)


def test_no_state_leaks_between_calls():
    bright = [light(ambient=[1, 1, 1], diffuse=[1, 1, 1])] * 8
    mat = material(ambient=[0.1, 0.1, 0.1], diffuse=[0.1, 0.1, 0.1])
    one_point(mat, bright, light_model(ambient=[1, 1, 1], local_viewer=True))
    got = one_point(mat, [light(diffuse=[0.5, 0.5, 0.5])])
    np.testing.assert_allclose(got, 0.05, atol=ATOL)


def test_eight_lights_sum():
    lights = [light(position=[0, 0, 1, 0], diffuse=[0.1 * (i + 1)] * 3) for i in range(8)]
    got = one_point(material(diffuse=[0.25, 0.25, 0.25]), lights)
    np.testing.assert_allclose(got, 0.25 * 3.6, atol=ATOL)


# --- render -----------------------------------------------------------------------------------

IDENTITY = np.eye(4)


def quad(x0, x1, y0, y1, z=0.0):
    vertices = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    return vertices, normals, np.array([[0, 1, 2], [0, 2, 3]])


def centres(width, height):
    """NDC of every pixel centre, row 0 at the top (docs/scene-format.md)."""
    x = 2 * (np.arange(width) + 0.5) / width - 1
    y = 1 - 2 * (np.arange(height) + 0.5) / height
    return np.meshgrid(x, y)


def test_render_quad_emission():
    e = [0.2, 0.4, 0.9]
    w, h = 32, 24
    img = mesa_gl.render(
        *quad(-0.5, 0.5, -0.25, 0.75),
        IDENTITY,
        IDENTITY,
        w,
        h,
        material(emission=e),
        [],
        light_model(),
    )
    assert img.shape == (h, w, 3) and img.dtype == np.float32
    x, y = centres(w, h)
    covered = (np.abs(x) < 0.5) & (y > -0.25) & (y < 0.75)  # no centre lies on an edge
    np.testing.assert_array_equal(img[covered], np.broadcast_to(np.float32(e), (covered.sum(), 3)))
    np.testing.assert_array_equal(img[~covered], 0.0)
    # The quad is off-centre upwards, so the top rows hold more of it (row 0 = top).
    assert covered[: h // 2].sum() > covered[h // 2 :].sum()


def test_render_triangle_coverage():
    w, h = 40, 30
    tri = np.array([[-0.83, -0.71, 0.0], [0.77, -0.29, 0.0], [-0.13, 0.87, 0.0]])
    img = mesa_gl.render(
        tri,
        np.tile([0, 0, 1.0], (3, 1)),
        [[0, 1, 2]],
        IDENTITY,
        IDENTITY,
        w,
        h,
        material(emission=[1, 1, 1]),
        [],
        light_model(),
    )
    x, y = centres(w, h)

    def edge(a, b):
        return (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])

    e = np.stack([edge(tri[0], tri[1]), edge(tri[1], tri[2]), edge(tri[2], tri[0])])
    inside = np.all(e > 0, axis=0)  # counter-clockwise
    assert np.min(np.abs(e)) > 1e-6  # the vertices were chosen so no centre is on an edge
    np.testing.assert_array_equal(img[..., 0] == 1.0, inside)
    np.testing.assert_array_equal(img[~inside], 0.0)


def test_render_moves_lights_with_the_view():
    # The view turns the world 90 degrees about y. A world-space light and spot
    # that face the camera after that turn light the quad fully; if they were
    # used as eye-space vectors (not moved by the view) n·L would be 0 and the
    # spot would miss, giving black.
    c, s = 0.0, 1.0
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    view = np.eye(4)
    view[:3, :3] = rot
    verts, normals, faces = quad(-0.5, 0.5, -0.5, 0.5)
    to_world = rot.T  # eye -> world for directions and (here) points
    lit = light(
        position=[*(to_world @ [0, 0, 1]), 0],
        diffuse=[1, 1, 1],
        spot_direction=to_world @ [0, 0, -1],
        spot_cutoff=45.0,
    )
    img = mesa_gl.render(
        verts @ to_world.T,
        normals @ to_world.T,
        faces,
        view,
        IDENTITY,
        16,
        16,
        material(diffuse=[0.6, 0.6, 0.6]),
        [lit],
        light_model(),
    )
    np.testing.assert_allclose(img[8, 8], 0.6, atol=ATOL)


def perspective(fovy_deg, aspect, near, far):
    f = 1 / np.tan(np.radians(fovy_deg) / 2)
    return np.array(
        [
            [f / aspect, 0, 0, 0],
            [0, f, 0, 0],
            [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)],
            [0, 0, -1, 0],
        ]
    )


def test_render_interpolates_vertex_colours_perspective_correctly():
    # One vertex lit (colour 1), two unlit (n·L = 0): each pixel's colour is that
    # vertex's barycentric weight, perspective-correct in eye space (GL's rule).
    w, h = 48, 48
    proj = perspective(60.0, 1.0, 0.5, 20.0)
    tri = np.array([[-1.5, -0.8, -1.5], [1.5, -0.8, -1.5], [0.0, 1.5, -8.0]])
    normals = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0]])
    img = mesa_gl.render(
        tri,
        normals,
        [[0, 1, 2]],
        IDENTITY,
        proj,
        w,
        h,
        material(diffuse=[1, 1, 1]),
        [light(diffuse=[1, 1, 1])],
        light_model(),
    )
    x, y = centres(w, h)
    # Ray through each pixel centre, hit with the triangle's plane, 3-D barycentrics.
    rays = np.stack([x / proj[0, 0], y / proj[1, 1], -np.ones_like(x)], axis=-1)
    a, b, c = tri
    nrm = np.cross(b - a, c - a)
    hit = rays * ((a @ nrm) / (rays @ nrm))[..., None]
    lam_c = np.cross(b - a, hit - a) @ nrm / (nrm @ nrm)
    lam_b = np.cross(hit - a, c - a) @ nrm / (nrm @ nrm)
    inside = (lam_c > 0.02) & (lam_b > 0.02) & (1 - lam_b - lam_c > 0.02)  # away from edges
    assert inside.sum() > 100
    # Screen-space (affine) interpolation would be off by up to 0.4 here.
    np.testing.assert_allclose(img[inside, 0], lam_c[inside], atol=1e-5)


def test_render_depth_test():
    # Two overlapping quads. With the identity projection NDC z = eye z, so the quad
    # at z = -0.2 has the smaller window depth and wins under GL_LESS although the
    # other one is drawn after it.
    v1, n1, f1 = quad(-0.5, 0.5, -0.5, 0.5, z=0.3)
    v2, n2, f2 = quad(-0.5, 0.5, -0.5, 0.5, z=-0.2)
    verts = np.concatenate([v2, v1])
    normals = np.concatenate([n2, n1])
    # Per-quad colour through the normal: quad 1 faces the light, quad 2 half.
    normals[:4] = [0.6, 0.0, 0.8]
    faces = np.concatenate([f2, f1 + 4])
    img = mesa_gl.render(
        verts,
        normals,
        faces,
        IDENTITY,
        IDENTITY,
        8,
        8,
        material(diffuse=[1, 1, 1]),
        [light(diffuse=[1, 1, 1])],
        light_model(),
    )
    np.testing.assert_allclose(img[4, 4], 0.8, atol=ATOL)


def test_render_timed():
    img, seconds = mesa_gl.render_timed(
        *quad(-1, 1, -1, 1),
        IDENTITY,
        IDENTITY,
        64,
        64,
        material(emission=[1, 1, 1]),
        [],
        light_model(),
        repeats=2,
    )
    assert img.shape == (64, 64, 3)
    assert 0 < seconds < 10
