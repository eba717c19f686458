"""Camera checks (issue #12): a view's mesh coverage against its image's foreground."""

from __future__ import annotations

import numpy as np
import pytest

import data_synth
import invlight
from invlight import View
from invlight._check import check_cameras, format_checks

SIZE = (40, 40)


@pytest.fixture(scope="module")
def sets():
    out = {}
    for preset in data_synth.PRESETS:
        for noise, fmt in [("gaussian:0.01", "exr"), ("poisson:200,srgb", "png")]:
            out[preset, noise] = data_synth.make(
                preset, size=SIZE, views=3, noise=noise, format=fmt, seed=1
            )
    return out


@pytest.mark.parametrize("preset", list(data_synth.PRESETS))
def test_correct_cameras_pass_on_every_preset(sets, preset):
    for noise in ("gaussian:0.01", "poisson:200,srgb"):
        s = sets[preset, noise]
        checks = check_cameras(s.truth, list(s.images))
        assert [c.verdict for c in checks] == ["ok"] * 3, [c.message for c in checks]
        assert all(c.outside_fraction < 0.02 for c in checks)


def _broken(view: np.ndarray, kind: str) -> np.ndarray:
    if kind == "negated":
        m = view.copy()
        m[:3, :3] *= -1
        return m
    if kind == "inverse":  # camera-to-world where world-to-camera is expected
        return np.linalg.inv(view)
    if kind == "opencv":  # y down, z forward
        return np.diag([1.0, -1.0, -1.0, 1.0]) @ view
    if kind == "transposed":
        return view.T
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["negated", "inverse", "opencv", "transposed"])
@pytest.mark.parametrize("preset", ["spot_sphere", "torus_points", "vertex_gl", "orthographic"])
def test_broken_cameras_are_flagged_naming_the_view(sets, preset, kind):
    s = sets[preset, "gaussian:0.01"]
    views = list(s.truth.views)
    v = views[1]
    views[1] = View(v.image, v.width, v.height, _broken(v.view, kind), v.projection, v.encoding)
    scene = s.truth.replace(views=tuple(views))
    if kind == "transposed":  # a projective view matrix: the G-buffer refuses it outright
        with pytest.raises(invlight.InvlightError):
            check_cameras(scene, list(s.images))
        return
    checks = check_cameras(scene, list(s.images))
    assert checks[1].verdict == "bad", checks[1].message
    assert "views[1] (images/001.exr)" in checks[1].message
    assert "OpenCV" in checks[1].message and "camera-to-world" in checks[1].message
    assert [checks[0].verdict, checks[2].verdict] == ["ok", "ok"]


def test_a_blank_image_is_named(sets):
    s = sets["directional_emissive", "gaussian:0.01"]
    images = list(s.images)
    images[2] = np.zeros_like(images[2])
    checks = check_cameras(s.truth, images)
    assert checks[2].verdict == "blank" and "views[2]" in checks[2].message


def test_alpha_is_the_foreground_when_it_masks(sets):
    s = sets["torus_points", "gaussian:0.01"]
    gbufs = invlight.gbuffers(s.truth)
    images = []
    for image, gb in zip(s.images, gbufs):
        alpha = gb.mask.astype(np.float32)[..., None]
        images.append(np.concatenate([image, alpha], axis=2))
    # A shifted alpha: the user's own coverage says the object is elsewhere.
    images[0][..., 3] = np.roll(images[0][..., 3], 12, axis=1)
    checks = check_cameras(s.truth, images, gbufs)
    assert [c.source for c in checks] == ["alpha"] * 3
    assert checks[0].verdict != "ok" and [c.verdict for c in checks[1:]] == ["ok", "ok"]


def test_a_spotlit_scene_with_dark_mesh_is_no_false_alarm():
    # Most of the mesh unlit (no ambient anywhere): mesh pixels that look like background
    # are no evidence against the camera.
    s = data_synth.make("degenerate", size=SIZE, views=2, noise="gaussian:0.02", seed=3)
    assert all(c.verdict == "ok" for c in check_cameras(s.truth, list(s.images)))


def test_table_has_a_row_per_view(sets):
    s = sets["spot_sphere", "gaussian:0.01"]
    table = format_checks(check_cameras(s.truth, list(s.images)))
    lines = table.splitlines()
    assert len(lines) == 4 and "verdict" in lines[0] and lines[1].endswith("ok")


def test_the_image_filters_are_scipys():
    from scipy import ndimage

    from invlight._check import _dilate, _median3

    rng = np.random.default_rng(5)
    for shape in [(1, 1), (2, 7), (40, 40), (600, 301)]:
        x = rng.random(shape)
        x[rng.random(shape) < 0.3] = 0.5  # ties
        np.testing.assert_array_equal(_median3(x), ndimage.median_filter(x, 3, mode="nearest"))
        mask = rng.random(shape) < 0.02
        for n in (0, 1, 2, 5):
            np.testing.assert_array_equal(
                _dilate(mask, n), ndimage.binary_dilation(mask, iterations=n) if n else mask
            )
