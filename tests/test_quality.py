"""Goodness of fit (issue #12): residuals against the noise the images allow."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import data_synth
import fitters
import invlight
from fitters._problem import clips_at_one
from fitters._quality import (
    ABSOLUTE_FLOOR,
    _local_sigma,
    _quantiles,
    assess,
    assess_fit,
    image_metrics,
    noise_floor,
    quantisation_floor,
    ssim,
    view_residuals,
)

W = H = 40


def _grid(n_views=3, rng=None, sigma=0.01, width=W):
    """Residuals of n views on a full W x W grid: pixel indices 0..W*W-1."""
    rng = rng or np.random.default_rng(0)
    pixels = [np.arange(width * width) for _ in range(n_views)]
    residuals = [rng.normal(0, sigma, (width * width, 3)) for _ in range(n_views)]
    return residuals, pixels


def _names(n):
    return [f"views[{i}]" for i in range(n)]


# --- the floor ------------------------------------------------------------------------------


def test_quantisation_floor_of_linear_and_srgb_files():
    v = np.linspace(0.0, 1.0, 1001)
    assert quantisation_floor(v, 8) == pytest.approx(1 / 255 / np.sqrt(12))
    assert quantisation_floor(v, 16) == pytest.approx(1 / 65535 / np.sqrt(12))
    # sRGB codes are dense near black (linear step = slope of the decode / 255).
    dark, bright = quantisation_floor([0.001], 8, "srgb"), quantisation_floor([0.9], 8, "srgb")
    assert dark == pytest.approx(1 / 12.92 / 255 / np.sqrt(12))
    assert bright > 8 * dark
    assert quantisation_floor(v, None) < 1e-7  # float32 EXR


def test_noise_floor_reads_the_bit_depth_of_the_file(tmp_path):
    s = data_synth.make("degenerate", size=(16, 16), views=1, format="png", noise="bits:16")
    s.write(tmp_path / "set")
    scene = invlight.load_scene(tmp_path / "set" / "scene.json")
    obs = np.full((10, 3), 0.5)
    assert noise_floor(scene, 0, obs) == pytest.approx(1 / 65535 / np.sqrt(12))
    assert noise_floor(scene, 0, obs, sigma=0.01) == pytest.approx(0.01, rel=1e-4)
    # Without the file (images in memory) the extension decides: PNG 8-bit.
    assert noise_floor(s.scene, 0, obs) == pytest.approx(1 / 255 / np.sqrt(12))


# --- the verdict on synthetic residuals -------------------------------------------------------


@pytest.mark.parametrize("sigma", [0.002, 0.01, 0.05])
def test_white_noise_is_good_at_any_level(sigma):
    r, px = _grid(sigma=sigma)
    a = assess(r, [1e-3] * 3, _names(3), pixels=px, widths=[W] * 3)
    q = a.fit_quality
    assert q["verdict"] == "good", q["reason"]
    assert q["ratio"] == pytest.approx(1.0, abs=0.1)
    assert q["reduced_chi2_vs_floor"] == pytest.approx(1.0, abs=0.2)
    assert q["outlier_views"] == [] and a.warnings == []
    v = a.views[0]
    assert v["pixels"] == W * W and v["rmse"] == pytest.approx(sigma, rel=0.1)
    assert v["abs_residual_p50"] < v["abs_residual_p90"] < v["abs_residual_p99"]
    assert v["local_sigma"] == pytest.approx(sigma, rel=0.1)
    assert v["mad_sigma"] == pytest.approx(sigma, rel=0.1)


def test_views_on_two_threads_are_assessed_as_on_one(monkeypatch):
    # Views of 16k pixels or more (on average) are assessed on two threads, smaller ones
    # on one (`_per_view`): the same stats either way.
    import fitters._quality as quality

    r, px = _grid(n_views=4, sigma=0.01, width=64)
    r[1] = r[1] * 0 + 0.02  # one value for every pixel: ties throughout
    one = assess(r, [1e-3] * 4, _names(4), pixels=px, widths=[64] * 4)
    monkeypatch.setattr(quality, "_THREADED", 1)
    monkeypatch.setattr(quality, "ThreadPoolExecutor", _Counting)
    monkeypatch.setattr(_Counting, "made", 0)
    two = assess(r, [1e-3] * 4, _names(4), pixels=px, widths=[64] * 4)
    assert _Counting.made == 1
    assert two.views == one.views and two.fit_quality == one.fit_quality


class _Counting(ThreadPoolExecutor):
    """A ThreadPoolExecutor that counts how many are made."""

    made = 0

    def __init__(self, *args, **kwargs):
        type(self).made += 1
        super().__init__(*args, **kwargs)


def test_heteroscedastic_noise_is_good():
    # Poisson-like: sigma grows with brightness across the image.
    rng = np.random.default_rng(1)
    level = np.linspace(0.01, 1.0, W * W)[:, None]
    r = [rng.normal(0, 1, (W * W, 3)) * np.sqrt(level / 300) for _ in range(3)]
    a = assess(r, [0.0] * 3, _names(3), pixels=[np.arange(W * W)] * 3, widths=[W] * 3)
    assert a.fit_quality["verdict"] == "good", a.fit_quality["reason"]


def test_a_smooth_systematic_error_is_poor_even_when_large_noise_hides_it_from_mad():
    r, px = _grid(sigma=0.01)
    y, x = np.divmod(np.arange(W * W), W)
    error = 0.1 * np.sin(x / 7.0)[:, None] * np.cos(y / 9.0)[:, None]
    r = [ri + error for ri in r]
    a = assess(r, [1e-3] * 3, _names(3), pixels=px, widths=[W] * 3)
    assert a.fit_quality["verdict"] == "poor"
    assert "does not explain the images" in a.fit_quality["reason"]


def test_quantisation_alone_is_good():
    # Residuals of a perfect fit to 8-bit data: uniform rounding errors, some constant
    # over flat regions (neighbours then agree, and only the floor explains them).
    rng = np.random.default_rng(2)
    step = 1 / 255
    r = [rng.uniform(-step / 2, step / 2, (W * W, 3)) for _ in range(2)]
    r.append(np.full((W * W, 3), 0.45 * step))
    floors = [quantisation_floor(np.linspace(0, 1, 100), 8)] * 3
    a = assess(r, floors, _names(3), pixels=[np.arange(W * W)] * 3, widths=[W] * 3)
    assert a.fit_quality["verdict"] == "good", a.fit_quality["reason"]


def test_float_precision_residuals_are_never_poor():
    r = [np.full((100, 3), 3e-5), np.full((100, 3), -2e-5)]
    a = assess(r, [0.0, 0.0], _names(2), pixels=[np.arange(100)] * 2, widths=[10, 10])
    assert a.fit_quality["verdict"] == "good"
    assert a.fit_quality["noise_floor"] >= ABSOLUTE_FLOOR


def test_an_outlier_view_is_named_with_what_to_do():
    r, px = _grid(n_views=4, sigma=0.01)
    y, x = np.divmod(np.arange(W * W), W)
    r[2] = r[2] * 0 + 0.3 * (1 + np.sin(x / 11.0))[:, None]  # a black image: r = prediction
    names = [f"views[{i}] (images/00{i}.png)" for i in range(4)]
    a = assess(r, [1e-3] * 4, names, pixels=px, widths=[W] * 4)
    q = a.fit_quality
    assert q["verdict"] == "poor" and q["outlier_views"] == [2]
    assert [v["outlier"] for v in a.views] == [False, False, True, False]
    (warning,) = [w for w in a.warnings if "far worse" in w]
    assert "views[2] (images/002.png)" in warning
    assert "--loss huber" in warning and "--drop-views 2" in warning
    ratios = [v["ratio"] for v in a.views]
    assert f"{ratios[2]:.3g}x its noise" in warning
    assert f"their median: {np.median(ratios[:2] + ratios[3:]):.3g}x their noise" in warning


def test_without_pixel_positions_the_mad_stands_in():
    r, _ = _grid(sigma=0.01)
    a = assess(r, [1e-3] * 3, _names(3))
    assert a.fit_quality["verdict"] == "good"
    assert a.views[0]["local_sigma"] is None


def test_censored_zeros_do_not_shrink_the_noise_estimate():
    r, px = _grid(sigma=0.01)
    for ri in r:
        ri[: W * W // 2] = 0.0  # half the channels clipped and censored
    a = assess(r, [1e-3] * 3, _names(3), pixels=px, widths=[W] * 3)
    assert a.fit_quality["verdict"] == "good"
    assert a.views[0]["local_sigma"] == pytest.approx(0.01, rel=0.15)


def test_local_sigma_pairs_covered_neighbours_only():
    """The differences are those of covered pixels whose right-hand or lower neighbour is
    covered too (never across a row's end) and both non-zero: a pair-by-pair reference."""
    rng = np.random.default_rng(5)
    width, height = 23, 17
    pixel = np.sort(rng.choice(width * height, 250, replace=False))
    r = rng.normal(0, 0.01, (250, 3))
    r[rng.random((250, 3)) < 0.1] = 0.0  # censored channels
    at = {int(p): k for k, p in enumerate(pixel)}
    d2 = []
    for k, p in enumerate(pixel):
        for q in ([p + 1] if (p + 1) % width else []) + [p + width]:
            if int(q) in at:
                a, b = r[k], r[at[int(q)]]
                d2 += [(x - y) ** 2 for x, y in zip(a, b) if x != 0 and y != 0]
    d2 = np.array(d2)
    kept = d2[d2 <= np.quantile(d2, 0.95)]
    want = np.sqrt(np.mean(kept) / (2 * 0.7589))
    assert _local_sigma(r, pixel, width) == pytest.approx(want, rel=1e-12)


def test_image_metrics_are_scikit_images():
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    rng = np.random.default_rng(3)
    width, height = 20, 16
    pixel = np.sort(rng.choice(width * height, 150, replace=False))
    observed = rng.random((150, 3))
    r = rng.normal(0, 0.02, (150, 3))
    got = image_metrics(observed, r, pixel, width)
    assert got["psnr"] == pytest.approx(
        peak_signal_noise_ratio(observed, observed + r, data_range=1.0), rel=1e-12
    )
    rows, cols = np.divmod(pixel, width)
    a, b = np.zeros((height, width, 3)), np.zeros((height, width, 3))
    a.reshape(-1, 3)[pixel], b.reshape(-1, 3)[pixel] = observed, observed + r
    box = np.s_[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
    ssim = structural_similarity(a[box], b[box], data_range=1.0, channel_axis=2)
    assert got["ssim"] == pytest.approx(ssim, rel=1e-12)
    assert image_metrics(observed, 0 * r, pixel, width)["psnr"] == float("inf")


@pytest.mark.parametrize("shape", [(7, 7, 3), (9, 31, 3), (64, 48, 1), (150, 97, 3)])
def test_ssim_is_scikit_images(shape):
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(shape[1])
    a = rng.random(shape) * 0.3 + np.linspace(0, 0.6, shape[1])[None, :, None]
    for b in (a + rng.normal(0, 0.02, shape), np.clip(a * 1.3, 0, 1), a[::-1].copy()):
        want = structural_similarity(a, b, data_range=1.0, channel_axis=2)
        assert ssim(a, b) == pytest.approx(want, rel=1e-12, abs=1e-14)
    assert ssim(a, a) == pytest.approx(1.0, rel=1e-14)


def test_bad_arguments():
    with pytest.raises(ValueError, match="assess"):
        assess([np.zeros((3, 3))], [0.0, 0.0], ["a"])


# --- end to end: fits of real sets ----------------------------------------------------------


def _true_value(scene, name: str) -> float:
    """The value of a fit parameter's name ("lights.0.diffuse[1]") in `scene`."""
    group, _, index = name.partition("[")
    kind, *light, field = group.split(".")
    record = scene.lights[int(light[0])] if kind == "lights" else getattr(scene, kind)
    value = np.asarray(getattr(record, field), np.float64)
    return float(value[int(index[:-1])] if index else value)


def _assess_fit(scene, images, result):
    gbufs = invlight.gbuffers(scene)
    fitted = invlight.render(result.scene, gbufs=gbufs, dtype=np.float64)
    clamp = [clips_at_one(scene, i) for i in range(len(scene.views))]
    r, pixels, observed = view_residuals(images, fitted, gbufs, clamp=clamp)
    floors = [noise_floor(scene, i, observed[i]) for i in range(len(r))]
    names = [f"views[{i}] ({v.image})" for i, v in enumerate(scene.views)]
    return assess(r, floors, names, pixels=pixels, widths=[v.width for v in scene.views])


def _png_set(tmp_path, preset, noise, views=3):
    s = data_synth.make(preset, size=(W, H), views=views, noise=noise, format="png", seed=2)
    s.write(tmp_path / preset)
    scene = invlight.load_scene(tmp_path / preset / "scene.json")
    return s, scene, invlight.load_images(scene)


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["directional_emissive", "spot_sphere"])
def test_good_8_bit_sets_with_clipped_highlights_are_good(tmp_path, preset):
    # directional_emissive is an HDR scene: its PNGs clip the highlights (censored).
    s, scene, images = _png_set(tmp_path, preset, "none")
    result = fitters.fit(scene, images)
    a = _assess_fit(scene, images, result)
    assert a.fit_quality["verdict"] == "good", a.fit_quality["reason"]


@pytest.mark.slow
def test_a_good_set_is_good_and_a_black_view_is_poor(tmp_path):
    s, scene, images = _png_set(tmp_path, "directional_emissive", "gaussian:0.01")
    good = _assess_fit(scene, images, fitters.fit(scene, images))
    assert good.fit_quality["verdict"] == "good", good.fit_quality["reason"]
    assert good.fit_quality["ratio"] < 1.5
    images[1] = np.zeros_like(images[1])
    bad = _assess_fit(scene, images, fitters.fit(scene, images))
    assert bad.fit_quality["verdict"] == "poor"
    assert bad.fit_quality["ratio"] > 3
    # assess_fit, what the CLI calls, agrees.
    gbufs = invlight.gbuffers(scene)
    again = assess_fit(scene, images, gbufs, fitters.fit(scene, images, gbufs=gbufs).scene)
    assert again.fit_quality["verdict"] == "poor"


@pytest.mark.slow
def test_huber_recovers_the_truth_from_the_good_views_of_a_black_view_set():
    # 8 views, one black; Huber at the noise's scale: the black view's pull is bounded.
    s = data_synth.make("directional_emissive", size=(32, 32), views=8, noise="gaussian:0.005")
    images = list(s.images)
    images[3] = np.zeros_like(images[3])
    result = fitters.fit(s.scene, images, loss="huber", loss_scale=0.005)
    for p in result.parameters:
        true = _true_value(s.truth, p["name"])
        assert p["value"] == pytest.approx(true, rel=0.03, abs=0.002), p["name"]
    a = _assess_fit(s.scene, images, result)
    assert a.fit_quality["outlier_views"] == [3]
    assert "views[3]" in a.fit_quality["reason"] and "--drop-views 3" in a.fit_quality["reason"]


@pytest.mark.parametrize("n", [1, 2, 3, 16, 1001, 8193, 40000])
def test_quantiles_are_numpys(n):
    """Equal to np.quantile to the last bit, ties included: a noise-free render's flat
    regions give one residual value to most pixels (large arrays are bracketed by sampled
    values first, and a tied value is counted there rather than partitioned)."""
    rng = np.random.default_rng(n)
    q = [0.0, 0.001, 0.5, 0.5, 0.9, 0.95, 0.99, 1.0]
    flat = rng.standard_normal(n)
    flat[rng.random(n) < 0.7] = 0.25  # most values one value
    sparse = np.where(rng.random(n) < 0.01, 1.0, 0.0)  # almost all zero
    ordered = np.sort(rng.standard_normal(n))[::-1].copy()
    for x in (
        rng.standard_normal(n) ** 2,
        rng.integers(0, 3, n).astype(float),
        flat,
        sparse,
        ordered,
    ):
        np.testing.assert_array_equal(_quantiles(x, q), np.quantile(x, q))
