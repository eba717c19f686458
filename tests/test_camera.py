"""Cameras: GL's matrix formulas, the pixel-centre convention and the rays through pixels."""

import numpy as np
import pytest

from invlight._camera import (
    check_matrix,
    is_orthographic,
    look_at,
    orbit,
    orthographic,
    perspective,
    pixel_ndc,
    pixel_rays,
)
from invlight._errors import InvlightError


def apply(m, p):
    """Apply a 4x4 matrix to a 3-D point, with the homogeneous divide."""
    h = m @ np.append(p, 1.0)
    return h[:3] / h[3]


def test_look_at_puts_eye_at_origin_and_target_on_minus_z():
    eye, target = np.array([1.0, 2.0, 3.0]), np.array([-0.5, 0.25, -1.0])
    v = look_at(eye, target, up=(0.0, 1.0, 0.0))
    np.testing.assert_allclose(apply(v, eye), 0.0, atol=1e-12)
    dist = np.linalg.norm(target - eye)
    np.testing.assert_allclose(apply(v, target), [0.0, 0.0, -dist], atol=1e-12)
    r = v[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) > 0.0
    # World up stays up on screen: it has a positive eye-space y.
    assert (r @ [0.0, 1.0, 0.0])[1] > 0.0
    np.testing.assert_array_equal(v[3], [0.0, 0.0, 0.0, 1.0])


def test_look_at_rejects_degenerate_input():
    with pytest.raises(InvlightError, match="target - eye"):
        look_at((1.0, 1.0, 1.0), (1.0, 1.0, 1.0))
    with pytest.raises(InvlightError, match="up"):
        look_at((0.0, 5.0, 0.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))


def test_perspective_matches_glu_formula():
    fovy, aspect, near, far = 50.0, 1.6, 0.3, 40.0
    f = 1.0 / np.tan(np.radians(fovy) / 2.0)
    expected = np.array(
        [
            [f / aspect, 0, 0, 0],
            [0, f, 0, 0],
            [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)],
            [0, 0, -1, 0],
        ]
    )
    p = perspective(fovy, aspect, near, far)
    np.testing.assert_allclose(p, expected, rtol=1e-15, atol=0.0)
    assert not is_orthographic(p)
    # The near and far planes land on NDC z = -1 and +1.
    assert apply(p, [0.0, 0.0, -near])[2] == pytest.approx(-1.0, abs=1e-12)
    assert apply(p, [0.0, 0.0, -far])[2] == pytest.approx(1.0, abs=1e-12)
    # The top of the frustum at depth d is y = d tan(fovy / 2).
    d = 7.0
    assert apply(p, [0.0, d * np.tan(np.radians(fovy) / 2), -d])[1] == pytest.approx(1.0)


@pytest.mark.parametrize(
    "args, field",
    [
        ((0.0, 1.0, 0.1, 10.0), "fovy"),
        ((45.0, -1.0, 0.1, 10.0), "aspect"),
        ((45.0, 1.0, 0.0, 10.0), "near"),
        ((45.0, 1.0, 2.0, 1.0), "near"),
    ],
)
def test_perspective_rejects_bad_parameters(args, field):
    with pytest.raises(InvlightError, match=field):
        perspective(*args)


def test_orthographic_matches_gl_formula():
    left, right, bottom, top, near, far = -2.0, 3.0, -1.0, 1.5, -0.5, 8.0
    o = orthographic(left, right, bottom, top, near, far)
    assert is_orthographic(o)
    np.testing.assert_allclose(apply(o, [left, bottom, -near]), [-1, -1, -1], atol=1e-12)
    np.testing.assert_allclose(apply(o, [right, top, -far]), [1, 1, 1], atol=1e-12)
    with pytest.raises(InvlightError, match="left, right"):
        orthographic(1.0, 1.0, -1.0, 1.0, 0.1, 10.0)


def test_orbit_cameras_all_look_at_target():
    target, radius, elevation, n = np.array([0.5, -1.0, 2.0]), 4.0, 30.0, 7
    views = orbit(n, target, radius, elevation_degrees=elevation, start_degrees=15.0)
    assert len(views) == n
    eyes = []
    for v in views:
        np.testing.assert_allclose(apply(v, target), [0.0, 0.0, -radius], atol=1e-12)
        eye = np.linalg.solve(v, [0.0, 0.0, 0.0, 1.0])[:3]
        eyes.append(eye - target)
        assert eye[1] - target[1] == pytest.approx(radius * np.sin(np.radians(elevation)))
    # Evenly spaced in azimuth: consecutive cameras are 360/n degrees apart about up.
    az = np.degrees(np.arctan2([e[0] for e in eyes], [e[2] for e in eyes]))
    steps = np.mod(np.diff(np.append(az, az[0] + 360.0)), 360.0)
    np.testing.assert_allclose(steps, 360.0 / n, atol=1e-9)
    assert az[0] == pytest.approx(15.0)


def test_orbit_with_z_up():
    views = orbit(4, (0.0, 0.0, 0.0), 2.0, elevation_degrees=10.0, up=(0.0, 0.0, 1.0))
    for v in views:
        eye = np.linalg.solve(v, [0.0, 0.0, 0.0, 1.0])[:3]
        assert eye[2] == pytest.approx(2.0 * np.sin(np.radians(10.0)))
        assert (v[:3, :3] @ [0.0, 0.0, 1.0])[1] > 0.0


def test_pixel_ndc_convention():
    x, y = pixel_ndc(4, 2)
    # Row 0 is the top row; index = i * W + j.
    np.testing.assert_allclose(x, [-0.75, -0.25, 0.25, 0.75] * 2)
    np.testing.assert_allclose(y, [0.5] * 4 + [-0.5] * 4)


def test_centre_ray_of_odd_image_points_at_target():
    eye, target = np.array([2.0, 1.0, 5.0]), np.array([0.0, 0.5, 0.0])
    w, h, near = 101, 77, 0.25
    view, proj = look_at(eye, target), perspective(40.0, w / h, near, 30.0)
    origins, dirs = pixel_rays(view, proj, w, h)
    assert origins.shape == dirs.shape == (w * h, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    centre = (h // 2) * w + w // 2
    forward = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(dirs[centre], forward, atol=1e-12)
    # Rays start on the near plane, at eye-space depth -near.
    depth = np.array([apply(view, o)[2] for o in origins[::997]])
    np.testing.assert_allclose(depth, -near, atol=1e-12)
    # Every ray comes from the eye.
    to_origin = origins - eye
    cross = np.cross(to_origin, dirs)
    np.testing.assert_allclose(cross, 0.0, atol=1e-12)


def test_projected_point_lands_in_the_pixel_whose_ray_passes_through_it():
    w, h = 40, 30
    view = look_at((1.0, 2.0, 6.0), (0.0, 0.0, 0.0))
    proj = perspective(45.0, w / h, 0.5, 50.0)
    origins, dirs = pixel_rays(view, proj, w, h)
    rng = np.random.default_rng(0)
    for point in rng.uniform(-1.5, 1.5, size=(20, 3)):
        ndc = apply(proj @ view, point)
        j = int(np.floor((ndc[0] + 1.0) / 2.0 * w))
        i = int(np.floor((1.0 - ndc[1]) / 2.0 * h))  # row 0 at the top
        assert 0 <= i < h and 0 <= j < w
        # The pixel's ray is the closest of all rays to the point, within half a pixel.
        offsets = point - origins
        miss = np.linalg.norm(offsets - (offsets * dirs).sum(1, keepdims=True) * dirs, axis=1)
        assert np.argmin(miss) == i * w + j


@pytest.mark.parametrize("ortho", [False, True])
def test_points_on_a_pixel_ray_project_to_its_centre(ortho):
    w, h = 7, 5
    view = look_at((1.0, 2.0, 6.0), (0.0, 0.0, 0.0))
    proj = orthographic(-2, 2, -1, 1, 0.5, 50) if ortho else perspective(45, w / h, 0.5, 50)
    origins, dirs = pixel_rays(view, proj, w, h)
    for i, j in [(0, 0), (1, 5), (4, 6), (2, 3)]:
        k = i * w + j
        for s in (0.0, 3.0, 20.0):
            ndc = apply(proj @ view, origins[k] + s * dirs[k])
            centre = [2 * (j + 0.5) / w - 1, 1 - 2 * (i + 0.5) / h]
            np.testing.assert_allclose(ndc[:2], centre, atol=1e-12)


def test_row_zero_is_the_top():
    view = look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0))
    origins, dirs = pixel_rays(view, perspective(60.0, 1.0, 1.0, 10.0), 8, 8)
    assert dirs[0, 1] > 0.0 and dirs[0, 0] < 0.0  # first pixel: top left
    assert dirs[-1, 1] < 0.0 and dirs[-1, 0] > 0.0  # last pixel: bottom right


def test_orthographic_rays_are_parallel():
    eye, target = np.array([3.0, -1.0, 2.0]), np.array([0.0, 0.0, 0.0])
    view = look_at(eye, target, up=(0.0, 0.0, 1.0))
    origins, dirs = pixel_rays(view, orthographic(-2.0, 2.0, -1.0, 1.0, 0.5, 9.0), 9, 5)
    forward = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(dirs, np.broadcast_to(forward, dirs.shape), atol=1e-12)
    # Origins fill the 4 x 2 window: pixel centres are 4/9 and 2/5 apart.
    eye_xy = np.array([apply(view, o)[:2] for o in origins])
    np.testing.assert_allclose(eye_xy[0], [-2.0 + 2.0 / 9.0, 1.0 - 1.0 / 5.0], atol=1e-12)
    np.testing.assert_allclose(eye_xy[-1], [2.0 - 2.0 / 9.0, -1.0 + 1.0 / 5.0], atol=1e-12)


@pytest.mark.parametrize(
    "m, why",
    [
        (np.eye(3), "4x4"),
        (np.full((4, 4), np.nan), "non-finite"),
        (np.diag([1.0, 1.0, 1.0, 0.0]), "singular"),
        ([["a"] * 4] * 4, "4x4"),
    ],
)
def test_check_matrix_rejects_and_names_the_field(m, why):
    with pytest.raises(InvlightError, match=f"scene.views.3.view.*{why}"):
        check_matrix(m, "scene.views.3.view")


def test_check_matrix_condition_test_is_relative():
    # A tiny but perfectly conditioned matrix is fine; a near-singular one of unit size is not.
    np.testing.assert_array_equal(check_matrix(1e-9 * np.eye(4), "m"), 1e-9 * np.eye(4))
    with pytest.raises(InvlightError, match="singular"):
        check_matrix(np.diag([1.0, 1.0, 1.0, 1e-14]), "m")


def test_pixel_rays_validates_its_inputs():
    with pytest.raises(InvlightError, match="projection"):
        pixel_rays(np.eye(4), np.zeros((4, 4)), 4, 4)
    with pytest.raises(InvlightError, match="width"):
        pixel_rays(np.eye(4), perspective(45.0, 1.0, 1.0, 2.0), 0, 4)
