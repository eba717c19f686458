"""G-buffer: coverage, perspective-correct barycentrics, depth order, clipping, normals."""

import dataclasses

import numpy as np
import pytest
import trimesh

import invlight._gbuffer as gb
from invlight._camera import look_at, orbit, orthographic, perspective, pixel_ndc
from invlight._errors import InvlightError
from invlight._gbuffer import gbuffer


def to_ndc(m, points):
    """Clip-transform (N, 3) points; returns NDC (N, 3) and clip w (N,)."""
    h = np.c_[points, np.ones(len(points))] @ m.T
    return h[:, :3] / h[:, 3:], h[:, 3]


def screen_barycentrics(tri_xy, px, py):
    """2-D barycentrics of points (px, py) in a screen-space triangle, from edge functions."""

    def edge(a, b):
        return (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0])

    a, b, c = tri_xy
    area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    return np.stack([edge(b, c), edge(c, a), edge(a, b)], axis=-1) / area


def analytic(view, proj, w, h, verts, margin=1e-4):
    """Covered pixels and GL's perspective-correct barycentrics (spec eq. 3.9), analytically."""
    ndc, clip_w = to_ndc(proj @ view, verts)
    px, py = pixel_ndc(w, h)
    lam = screen_barycentrics(ndc[:, :2], px, py)
    # The test scenes keep every pixel centre clear of the edges, so coverage is unambiguous.
    assert np.abs(lam).min() > margin
    inside = np.flatnonzero((lam > 0).all(axis=1))
    persp = lam[inside] / clip_w
    return inside, persp / persp.sum(axis=1, keepdims=True)


def single_triangle(verts):
    return trimesh.Trimesh(np.asarray(verts, dtype=np.float64), [[0, 1, 2]], process=False)


def test_orthographic_triangle_coverage_and_barycentrics_exact():
    w, h = 37, 29
    verts = np.array([[-0.83, -0.71, 0.1], [0.77, -0.52, -0.2], [-0.11, 0.88, 0.3]])
    view = look_at((0.2, 0.1, 5.0), (0.0, 0.0, 0.0))
    proj = orthographic(-1.1, 1.05, -1.0, 1.02, 0.1, 10.0)
    g = gbuffer(single_triangle(verts), view, proj, w, h)
    inside, bary = analytic(view, proj, w, h, verts)
    np.testing.assert_array_equal(g.pixel, inside)
    np.testing.assert_array_equal(g.triangle, 0)
    np.testing.assert_allclose(g.barycentric, bary, atol=1e-9, rtol=0)
    np.testing.assert_allclose(g.position_world, bary @ verts, atol=1e-12)
    assert g.pixel.dtype == g.triangle.dtype == np.int64


def perspective_scene(offset=np.zeros(3)):
    w, h = 64, 48
    verts = np.array([[-1.2, -0.9, -0.5], [1.3, -0.6, 0.7], [0.1, 1.1, -1.4]]) + offset
    view = look_at(offset + [0.3, 0.2, 4.0], offset, up=(0.1, 1.0, 0.0))
    proj = perspective(50.0, w / h, 0.5, 20.0)
    return w, h, verts, view, proj


@pytest.mark.parametrize("offset", [np.zeros(3), np.array([1000.0, -500.0, 300.0])])
def test_perspective_tilted_triangle_barycentrics_are_perspective_correct(offset):
    # Far from the origin float32 (embree's precision) has ~1e-4 resolution; the float64
    # recomputation must still give 1e-9.
    w, h, verts, view, proj = perspective_scene(offset)
    g = gbuffer(single_triangle(verts), view, proj, w, h)
    inside, bary = analytic(view, proj, w, h, verts)
    np.testing.assert_array_equal(g.pixel, inside)
    np.testing.assert_allclose(g.barycentric, bary, atol=1e-9, rtol=0)
    # The same point, independently: intersect each pixel's line of sight with the plane.
    eye = np.linalg.solve(view, [0.0, 0.0, 0.0, 1.0])[:3]
    px, py = pixel_ndc(w, h)
    far = to_ndc(np.linalg.inv(proj @ view), np.c_[px, py, np.ones_like(px)][inside])[0]
    d = far - eye
    n = np.cross(verts[1] - verts[0], verts[2] - verts[0])
    t = ((verts[0] - eye) @ n) / (d @ n)
    np.testing.assert_allclose(g.position_world, eye + t[:, None] * d, atol=1e-9, rtol=0)


def test_eye_space_positions_and_normals_follow_the_view():
    w, h, verts, view, proj = perspective_scene()
    # A non-rigid view: eye-space normals must use the inverse transpose, as GL's do.
    view = np.diag([1.5, 0.7, 1.0, 1.0]) @ view
    g = gbuffer(single_triangle(verts), view, proj, w, h)
    assert len(g.pixel) > 100
    expected = g.position_world @ view[:3, :3].T + view[:3, 3]
    np.testing.assert_allclose(g.position_eye, expected, atol=1e-12)
    edges_eye = (verts[1:] - verts[0]) @ view[:3, :3].T
    np.testing.assert_allclose(g.normal_eye @ edges_eye.T, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(g.normal_eye, axis=1), 1.0, atol=1e-12)
    # A flat triangle's vertex normals are its face normal.
    face = np.cross(verts[1] - verts[0], verts[2] - verts[0])
    np.testing.assert_allclose(
        g.normal_world, np.broadcast_to(face / np.linalg.norm(face), g.normal_world.shape)
    )


def two_quads(z_a, z_b):
    """Two overlapping squares, faces 0-1 at z = z_a and faces 2-3 at z = z_b."""
    verts, faces = [], []
    for k, z in enumerate((z_a, z_b)):
        verts += [[-1.0, -1.0, z], [1.0, -1.0, z], [1.0, 1.0, z], [-1.0, 1.0, z]]
        faces += [[4 * k, 4 * k + 1, 4 * k + 2], [4 * k, 4 * k + 2, 4 * k + 3]]
    return trimesh.Trimesh(np.array(verts), np.array(faces), process=False)


@pytest.mark.parametrize("from_front", [True, False])
def test_nearest_hit_wins(from_front):
    mesh = two_quads(0.0, -1.0)
    eye_z = 5.0 if from_front else -6.0
    view = look_at((0.0, 0.0, eye_z), (0.0, 0.0, -0.5))
    g = gbuffer(mesh, view, perspective(20.0, 1.0, 0.1, 100.0), 16, 16)
    assert len(g.pixel) == 256
    np.testing.assert_array_equal(g.triangle // 2, 0 if from_front else 1)
    np.testing.assert_allclose(g.position_world[:, 2], 0.0 if from_front else -1.0, atol=1e-12)


@pytest.mark.parametrize(
    "near, far, seen",
    [(1.0, 10.0, 0), (4.0, 10.0, 1), (1.0, 4.0, 0), (1.0, 2.0, None), (6.0, 10.0, None)],
)
@pytest.mark.parametrize("ortho", [False, True])
def test_near_and_far_planes_clip_like_gl(near, far, seen, ortho):
    # Surfaces at depths 3 and 5: a clipped front surface reveals the one behind it.
    mesh = two_quads(0.0, -2.0)
    view = look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    if ortho:
        proj = orthographic(-0.5, 0.5, -0.5, 0.5, near, far)
    else:
        proj = perspective(10.0, 1.0, near, far)
    g = gbuffer(mesh, view, proj, 8, 8)
    if seen is None:
        assert len(g.pixel) == 0
    else:
        assert len(g.pixel) == 64
        np.testing.assert_array_equal(g.triangle // 2, seen)


def test_sphere_eye_normals_face_the_camera():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.3)
    for view in orbit(5, (0.0, 0.0, 0.0), 4.0, elevation_degrees=25.0):
        g = gbuffer(mesh, view, perspective(40.0, 4 / 3, 0.5, 20.0), 80, 60)
        assert len(g.pixel) > 1000
        facing = np.einsum("kc,kc->k", g.normal_eye, -g.position_eye)
        assert np.mean(facing > 0.0) > 0.99
        np.testing.assert_allclose(np.linalg.norm(g.normal_eye, axis=1), 1.0, atol=1e-12)
        # Smooth normals of a sphere centred at the origin point away from its centre.
        radial = g.position_world / np.linalg.norm(g.position_world, axis=1, keepdims=True)
        assert np.einsum("kc,kc->k", g.normal_world, radial).min() > 0.99
        np.testing.assert_allclose(g.barycentric.sum(axis=1), 1.0, atol=1e-12)
        assert g.barycentric.min() >= 0.0


def test_given_vertex_normals_are_used():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    view, proj = look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0)), perspective(40.0, 1.0, 0.5, 20.0)
    g = gbuffer(mesh, view, proj, 20, 20, vertex_normals=np.tile([0.0, 0.0, 2.0], (162, 1)))
    np.testing.assert_allclose(g.normal_world, np.broadcast_to([0, 0, 1.0], g.normal_world.shape))
    with pytest.raises(InvlightError, match="vertex_normals"):
        gbuffer(mesh, view, proj, 20, 20, vertex_normals=np.zeros((3, 3)))


def test_scatter_and_mask_round_trip():
    mesh = trimesh.creation.icosphere(subdivisions=3)
    w, h = 31, 23
    g = gbuffer(mesh, look_at((0, 0, 3), (0, 0, 0)), perspective(45, w / h, 0.1, 10), w, h)
    mask = g.mask
    assert mask.shape == (h, w) and mask.dtype == bool
    assert 0 < mask.sum() == len(g.pixel) < w * h
    np.testing.assert_array_equal(np.flatnonzero(mask), g.pixel)  # sorted, unique
    img = g.scatter(g.normal_eye)
    assert img.shape == (h, w, 3)
    np.testing.assert_array_equal(img[mask], g.normal_eye)
    np.testing.assert_array_equal(img[~mask], 0.0)
    rows, cols = np.divmod(g.pixel, w)
    np.testing.assert_array_equal(g.scatter(rows.astype(float)[:, None])[..., 0][mask], rows)
    np.testing.assert_array_equal(g.scatter(cols)[mask], cols)
    with pytest.raises(ValueError, match="scatter"):
        g.scatter(np.zeros((len(g.pixel) + 1, 3)))


def test_gbuffer_is_immutable():
    mesh = trimesh.creation.icosphere(subdivisions=1)
    g = gbuffer(mesh, look_at((0, 0, 3), (0, 0, 0)), perspective(45, 1, 0.1, 10), 8, 8)
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.width = 3
    with pytest.raises(ValueError):
        g.barycentric[0, 0] = 2.0


def test_view_that_misses_gives_empty_buffer():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    view = look_at((0.0, 0.0, 3.0), (0.0, 0.0, 10.0))  # looking away
    g = gbuffer(mesh, view, perspective(45.0, 1.0, 0.1, 10.0), 12, 10)
    assert len(g.pixel) == 0
    assert g.barycentric.shape == g.position_eye.shape == g.normal_world.shape == (0, 3)
    assert not g.mask.any() and g.mask.shape == (10, 12)
    assert g.scatter(np.zeros((0, 3))).shape == (10, 12, 3)
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    assert len(gbuffer(empty, view, perspective(45.0, 1.0, 0.1, 10.0), 4, 4).pixel) == 0


@pytest.mark.parametrize(
    "view, proj, field",
    [
        (np.zeros((4, 4)), None, "view"),
        (None, np.full((4, 4), np.inf), "projection"),
        (np.eye(3), None, "view"),
        (None, np.ones((4, 4)), "projection"),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1.0]]), None, "view"),
    ],
)
def test_invalid_matrices_raise_naming_the_field(view, proj, field):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    view = look_at((0, 0, 3), (0, 0, 0)) if view is None else view
    proj = perspective(45, 1, 0.1, 10) if proj is None else proj
    with pytest.raises(InvlightError, match=field):
        gbuffer(mesh, view, proj, 8, 8)


def test_rejects_non_mesh():
    with pytest.raises(InvlightError, match="mesh"):
        gbuffer("mesh.ply", np.eye(4), perspective(45, 1, 0.1, 10), 8, 8)


def test_triangle_backend_agrees(monkeypatch):
    pytest.importorskip("rtree")  # trimesh's pure-NumPy backend needs it
    from trimesh.ray.ray_triangle import RayMeshIntersector

    mesh = trimesh.creation.icosphere(subdivisions=2)
    args = (look_at((0, 1, 3), (0, 0, 0)), perspective(45, 1, 0.1, 10), 24, 24)
    expected = gbuffer(mesh, *args)
    monkeypatch.setattr(gb, "_Intersector", RayMeshIntersector)
    got = gbuffer(mesh.copy(), *args)
    np.testing.assert_array_equal(got.pixel, expected.pixel)
    np.testing.assert_allclose(got.position_world, expected.position_world, atol=1e-9)
