"""Goodness of fit: do the fitted parameters explain the images, view by view?

A fit that converges has found the best parameters of the model, not shown that the model
describes the images.  This module compares the residuals at the solution with the noise
the images allow, and returns a verdict, `good` or `poor` with its reason.

The noise a view allows is the largest of
- its encoding's quantisation floor: step / sqrt(12) per sample, where the step of an
  8- or 16-bit file is 1/255 or 1/65535 in its encoded units, mapped to linear units by
  the slope of the sRGB decode at the observed value for sRGB files; float EXR files
  round to float32 (a relative step of 2^-23), effectively nothing;
- a known noise sigma, when the caller has one (a synthetic set's noise spec);
- the noise measured from the residuals themselves, by *differences of neighbouring
  pixels*: sensor noise is independent from pixel to pixel, so for neighbours a and b,
  E[(r_a - r_b)^2] / 2 is the noise variance, while a model error (a wrong parameter, a
  wrong image, a misplaced camera) varies smoothly across the image and cancels in the
  difference.  This is what separates a noisy but correct set (residual rms ~ the local
  estimate) from a systematically wrong fit (residual rms far above it), where a MAD of
  the residuals alone would not: a wrong fit has a large MAD too.  Without pixel
  positions the MAD of the residuals stands in, and only the floor can call a fit poor.
- ABSOLUTE_FLOOR (1e-4 of full scale), the accuracy a float32 fit stops at: residuals
  below it are never called poor.

Verdict `poor` when the pooled residual rms exceeds POOR_RATIO times the pooled noise, or
when some view is an outlier: its rms both exceeds POOR_RATIO times its own noise and,
relative to its noise, OUTLIER_RATIO times the median of the other views' (a robust
outlier test: the median ignores the bad views).  Everything here is NumPy.
"""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

__all__ = [
    "ABSOLUTE_FLOOR",
    "OUTLIER_RATIO",
    "POOR_RATIO",
    "Assessment",
    "assess",
    "assess_fit",
    "image_metrics",
    "noise_floor",
    "quantisation_floor",
    "ssim",
    "view_residuals",
]

POOR_RATIO = 3.0  # residual rms / noise above this: the model does not explain the images
OUTLIER_RATIO = 2.0  # a view's rms/noise over the other views' median of it: an outlier
ABSOLUTE_FLOOR = 1e-4  # linear units: a float32 fit's accuracy; never poor below it
_MAD = 1.4826  # MAD -> sigma for a normal distribution
# E[x^2 | x^2 below its 95th percentile] / E[x^2] for a normal x: trimming the largest 5% of
# the squared differences (edges, where a model error is not smooth) leaves this much.
_TRIM, _TRIMMED_FRACTION = 0.95, 0.7589


# --- the floor from the encoding ---------------------------------------------------------------


def _srgb_decode_slope(code: np.ndarray) -> np.ndarray:
    """d(linear)/d(code) of the sRGB decode, code in [0, 1]."""
    return np.where(
        code <= 0.04045,
        1.0 / 12.92,
        (2.4 / 1.055) * ((np.maximum(code, 0.04045) + 0.055) / 1.055) ** 1.4,
    )


def _srgb_encode(x: np.ndarray) -> np.ndarray:
    power = 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055
    return np.where(x <= 0.0031308, x * 12.92, power)


def quantisation_floor(observed, bits: int | None, encoding: str = "linear") -> float:
    """The rms rounding error (linear units) of storing `observed` (linear values, any shape)
    at `bits` per sample (8 or 16; None: float32, as EXR) with `encoding` ("linear" or "srgb")."""
    v = np.asarray(observed, dtype=np.float64).ravel()
    if v.size == 0:
        return 0.0
    if bits is None:  # float32: half a unit in the last place, relative
        step = np.abs(v) * 2.0**-23
    else:
        code_step = 1.0 / (2**bits - 1)
        if encoding == "srgb":
            step = _srgb_decode_slope(_srgb_encode(np.clip(v, 0.0, 1.0))) * code_step
        else:
            step = np.full(v.shape, code_step)
    return float(np.sqrt(np.mean(step**2) / 12.0))


_BITS_BY_EXTENSION = {".png": 8, ".tif": 16, ".tiff": 16, ".jpg": 8, ".jpeg": 8, ".exr": None}


def noise_floor(scene, i: int, observed, *, sigma: float | None = None) -> float:
    """The noise floor (linear units, rms per sample) of view `i` of `scene`: its image's
    quantisation floor at the `observed` linear values (the fitted pixels, any shape),
    combined in quadrature with a known noise `sigma` when given.

    The bit depth is read from the image file's header; without the file (images given in
    memory) it goes by the extension: PNG and JPEG 8, TIFF 16, EXR float.
    """
    from invlight import InvlightError, image_bits

    view = scene.views[i]
    try:
        bits = image_bits(scene.image_path(i))
    except InvlightError:
        bits = _BITS_BY_EXTENSION.get(Path(view.image).suffix.lower(), 8)
    q = quantisation_floor(observed, bits, view.encoding)
    return float(np.hypot(q, sigma or 0.0))


# --- residuals from images -------------------------------------------------------------------


def view_residuals(images, fitted, gbufs, *, clamp=True):
    """Per view, the linear residuals fitted - observed at the pixels a fit uses.

    `images`: the observed (H, W, 3) or RGBA (H, W, 4) linear images; `fitted`: the
    renders at the solution (`invlight.render(result.scene, gbufs=gbufs)`); `gbufs`: the
    G-buffers.  Covered pixels only, alpha-0 pixels left out; with `clamp` (a bool, or one
    per view: `[fitters._problem.clips_at_one(scene, i) ...]`, an LDR scene or an integer
    file) a channel observed at >= 1 is censored as the fit censors it (a prediction
    brighter than the clip level is no error).  Returns three lists: residuals (K, 3), the flat
    pixel indices (K,) and the observed values (K, 3).
    """
    residuals, pixels, observed = [], [], []
    clamps = [clamp] * len(gbufs) if isinstance(clamp, bool) else list(clamp)
    for image, fit, gb, clamp in zip(images, fitted, gbufs, clamps):
        image = np.asarray(image, dtype=np.float64)
        flat = image.reshape(-1, image.shape[2])[gb.pixel]
        keep = flat[:, 3] > 0 if image.shape[2] == 4 else np.ones(len(flat), bool)
        obs = flat[keep, :3]
        pred = np.asarray(fit, dtype=np.float64).reshape(-1, 3)[gb.pixel][keep]
        r = pred - obs
        if clamp:
            r = np.where(obs >= 1.0, np.minimum(r, 0.0), r)
        residuals.append(r)
        pixels.append(np.asarray(gb.pixel)[keep])
        observed.append(obs)
    return residuals, pixels, observed


# --- the assessment ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Assessment:
    """`views`: one stats dict per view (FIT.json's `stats.views`); `fit_quality`: the
    verdict (FIT.json's `stats.fit_quality`); `warnings`: sentences for the user."""

    views: list[dict]
    fit_quality: dict
    warnings: list[str]

    @property
    def poor(self) -> bool:
        return self.fit_quality["verdict"] == "poor"


def _local_sigma(r: np.ndarray, pixel: np.ndarray, width: int) -> float | None:
    """Noise sigma from differences of horizontally and vertically neighbouring residuals
    (both non-zero: an exact 0 is a censored channel), trimmed of the largest 5%."""
    R = _in_box(r, *_box(pixel, width))  # (an uncovered pixel is 0: no difference with it)
    nonzero = R != 0
    across = (R[:, 1:] - R[:, :-1])[nonzero[:, 1:] & nonzero[:, :-1]]
    down = (R[1:] - R[:-1])[nonzero[1:] & nonzero[:-1]]
    d2 = np.concatenate([across, down]) ** 2
    if d2.size < 16:
        return None
    cut = _quantiles(d2, [_TRIM])[0]
    kept = d2[d2 <= cut]
    return float(np.sqrt(np.mean(kept) / (2.0 * _TRIMMED_FRACTION)))


def _box(pixel, width: int) -> tuple[np.ndarray, int, int]:
    """(each pixel's flat index in the bounding box of `pixel` (flat indices into an image
    `width` wide), the box's height and width)."""
    rows, cols = np.divmod(np.asarray(pixel), width)
    top, left = rows.min(), cols.min()
    w = int(cols.max() - left + 1)
    return (rows - top) * w + (cols - left), int(rows.max() - top + 1), w


def _in_box(x, index, h: int, w: int) -> np.ndarray:
    """(h, w, C): the rows of x (K, C) at `index` of the box, 0 elsewhere."""
    out = np.zeros((h * w, x.shape[1]))
    out[index] = x
    return out.reshape(h, w, x.shape[1])


def _quantiles(x: np.ndarray, q) -> np.ndarray:
    """np.quantile(x, q) (its default, linear interpolation between order statistics),
    each from the two order statistics it lies between (`_order_statistics`).  The
    median of 36k values in 0.34 ms against np.quantile's 0.83, 0.09 against 0.48 with
    half of them one value; p50, p90 and p99 together as fast as np.quantile."""
    x = np.ravel(x)
    position = np.asarray(q, np.float64) * (x.size - 1)
    lo = np.floor(position).astype(np.intp)
    pairs = {k: _order_statistics(x, int(k)) for k in np.unique(lo)}
    below, above = np.array([pairs[k] for k in lo]).reshape(-1, 2).T
    t, step = position - lo, above - below
    return np.where(t >= 0.5, above - step * (1 - t), below + step * t)  # NumPy's lerp


_SELECT_AT_ONCE = 8192  # up to this many values: one np.partition
_SAMPLE = 1024  # about this many values sampled to bracket an order statistic


def _order_statistics(x: np.ndarray, k: int) -> tuple[float, float]:
    """(sorted(x)[k], sorted(x)[k + 1]) of finite 1-D x (the k-th twice for the last k).

    NumPy's partition at one order statistic slows down with ties there, in proportion
    to their share (36k values: 0.8 ms, 4 ms with half of them one value, as the
    residuals of a noise-free render's flat regions are).  So a large x is first cut
    down to the values strictly between two sampled ones that bracket the k-th (Floyd and
    Rivest's selection): a tied value common enough to slow the partition is sampled, so
    it is a bracket, counted rather than partitioned.  Each pass removes at least the
    brackets."""
    kth, following = _select(x, k)
    return kth, kth if following == math.inf else following


def _select(x: np.ndarray, k: int) -> tuple[float, float]:
    """`_order_statistics`, with inf for the one after the last."""
    above = math.inf  # the least value of the whole x above every value of x now
    while x.size > _SELECT_AT_ONCE:
        sample = np.sort(x[:: x.size // _SAMPLE])
        j = k * (sample.size - 1) / (x.size - 1)  # the k-th's expected rank in the sample
        spread = 2 * math.sqrt(sample.size)  # 4 standard deviations of that rank, or more
        low = sample[max(math.floor(j - spread), 0)]
        high = sample[min(math.ceil(j + spread), sample.size - 1)]
        n_below = np.count_nonzero(x < low)
        if k < n_below:
            x, above = x[x < low], low
            continue
        n_low = np.count_nonzero(x <= low)
        if k < n_low:
            return low, low if k + 1 < n_low else _least_above(x, low, above)
        n_inside = np.count_nonzero(x < high)
        if k < n_inside:
            x, k, above = x[(x > low) & (x < high)], k - n_low, high
            continue
        n_high = np.count_nonzero(x <= high)
        if k < n_high:
            return high, high if k + 1 < n_high else _least_above(x, high, above)
        x, k = x[x > high], k - n_high
    part = np.partition(x, k)
    return part[k], part[k + 1 :].min() if k + 1 < x.size else above


def _least_above(x: np.ndarray, value, above):
    """The least entry of x above `value`, else `above`."""
    return np.min(x, where=x > value, initial=above)


def _median(x: np.ndarray) -> float:
    """np.median(x) (to its last bit or so): 3x faster, one partition (x finite)."""
    return _quantiles(x, [0.5])[0]


def _view_stats(r: np.ndarray, floor: float, pixel, width) -> dict:
    r = np.asarray(r, dtype=np.float64).reshape(-1, 3) if np.size(r) else np.zeros((0, 3))
    a = np.abs(r)
    nz = r[r != 0]
    mad = _MAD * float(_median(np.abs(nz - _median(nz)))) if nz.size else 0.0
    local = None if pixel is None or len(r) == 0 else _local_sigma(r, pixel, int(width))
    measured = mad if local is None else local
    noise = max(floor, measured, ABSOLUTE_FLOOR)
    rmse = float(np.sqrt(np.mean(r**2))) if r.size else 0.0
    p50, p90, p99 = (float(x) for x in _quantiles(a, [0.5, 0.9, 0.99])) if r.size else (0.0,) * 3
    return {
        "rmse": rmse,
        "pixels": int(len(r)),
        "abs_residual_p50": p50,
        "abs_residual_p90": p90,
        "abs_residual_p99": p99,
        "mad_sigma": mad,
        "local_sigma": local,
        "floor": float(floor),
        "noise": noise,
        "ratio": rmse / noise,
    }


def assess(
    residuals,
    floors,
    names,
    *,
    pixels=None,
    widths=None,
    n_params: int = 0,
) -> Assessment:
    """Judge a fit by its residuals.

    `residuals`: per view, the linear residuals (K_i, 3) at the solution (prediction minus
    observation, censored channels already applied as 0 or min(r, 0)); `floors`: per view,
    the noise floor from `noise_floor`; `names`: per view, how to name it to the user
    (e.g. "views[2] (images/002.png)").  `pixels` and `widths` (optional, recommended):
    per view, the flat pixel index i*W + j of each residual row (ascending, as a G-buffer's
    `pixel`) and the image width, for the local noise estimate.  `n_params`: the number of
    fitted parameters, for the reduced chi2.
    """
    n = len(residuals)
    if not (len(floors) == len(names) == n) or n == 0:
        raise ValueError(f"assess: {n} residual arrays, {len(floors)} floors, {len(names)} names")
    pixels = [None] * n if pixels is None else list(pixels)
    widths = [None] * n if widths is None else list(widths)
    stats = _per_view(
        lambda i: _view_stats(residuals[i], floors[i], pixels[i], widths[i]),
        range(n),
        sum(np.size(r) // 3 for r in residuals),
    )
    views = [{"name": name, **s} for name, s in zip(names, stats)]
    counts = np.array([3 * v["pixels"] for v in views], dtype=np.float64)
    sq = np.array([v["rmse"] ** 2 for v in views]) * counts
    noise2 = np.array([v["noise"] ** 2 for v in views]) * counts
    total = counts.sum()
    rms = float(np.sqrt(sq.sum() / total)) if total else 0.0
    noise = float(np.sqrt(noise2.sum() / total)) if total else ABSOLUTE_FLOOR
    floor = float(np.sqrt(np.sum(np.square(floors) * counts) / total)) if total else 0.0
    dof = max(total - n_params, 1.0)
    chi2 = float(sq.sum() / (dof * noise**2))
    ratio = rms / noise

    outliers = []
    if n >= 2:
        ratios = np.array([v["ratio"] for v in views])
        for i, v in enumerate(views):
            others = float(np.median(np.delete(ratios, i)))
            v["outlier"] = bool(
                v["ratio"] > POOR_RATIO and v["ratio"] > OUTLIER_RATIO * max(others, 1.0)
            )
            if v["outlier"]:
                outliers.append(i)
    else:
        views[0]["outlier"] = False

    warnings, reasons = [], []
    if outliers:
        # The test is on rms / noise, and so is the sentence: a view of low noise can be an
        # outlier at an rms below the others'.
        listed = ", ".join(
            f"{views[i]['name']} (rms {views[i]['rmse']:.3g}, {views[i]['ratio']:.3g}x its noise)"
            for i in outliers
        )
        others = float(np.median([v["ratio"] for i, v in enumerate(views) if i not in outliers]))
        text = (
            f"{listed} fit{'s' if len(outliers) == 1 else ''} far worse than the other views "
            f"(their median: {others:.3g}x their noise): a bad image (a blank or wrong file) or "
            "a wrong camera? "
            f"Refit with --loss huber to discount {'it' if len(outliers) == 1 else 'them'}, or "
            f"leave {'it' if len(outliers) == 1 else 'them'} out with "
            f"--drop-views {','.join(str(i) for i in outliers)}"
        )
        warnings.append(text)
        reasons.append(text)
    if ratio > POOR_RATIO:
        text = (
            f"the residual rms {rms:.3g} is {ratio:.1f}x the noise the images allow "
            f"({noise:.3g}): the model does not explain the images (a wrong camera, a wrong "
            "or bad image, or lighting the model cannot describe)"
        )
        warnings.append(text)
        reasons.insert(0, text)
    verdict = "poor" if reasons else "good"
    reason = (
        "; ".join(reasons)
        if reasons
        else f"the residual rms {rms:.3g} is at the noise the images allow ({noise:.3g})"
    )
    quality = {
        "verdict": verdict,
        "reason": reason,
        "residual_rms": rms,
        "noise_floor": noise,
        "quantisation_floor": floor,
        "ratio": ratio,
        "reduced_chi2_vs_floor": chi2,
        "outlier_views": outliers,
    }
    return Assessment(views, quality, warnings)


def assess_problem(scene, problem, r, n_params: int = 0) -> Assessment:
    """`assess` of a fit's residuals `r` (the flat, linear-loss vector of `residuals` on
    `problem`, every covered pixel) against each view's `noise_floor`; views are named
    "views[i] (image)"."""
    from ._problem import per_view, split_views

    residuals = split_views(problem, r)
    observed = per_view(problem, problem.observed)
    floors = [noise_floor(scene, i, o) for i, o in enumerate(observed)]
    names = [f"views[{i}] ({v.image})" for i, v in enumerate(scene.views)]
    pixels = [np.asarray(p) for p in problem.pixels]
    widths = [v.width for v in scene.views]
    result = assess(residuals, floors, names, pixels=pixels, widths=widths, n_params=n_params)
    views = scene.views

    def metrics(i):
        return image_metrics(observed[i], residuals[i], pixels[i], views[i].width)

    found = _per_view(metrics, range(len(views)), sum(len(p) for p in pixels))
    for stats, metric in zip(result.views, found):
        stats.update(metric)
    return result


_THREADED = 16384  # pixels per view (on average) from which `_per_view` uses two threads


def _per_view(fn, views, pixels: int) -> list:
    """[fn(i) for i in views] of views with `pixels` in all, on two threads when they
    are large: NumPy's partitions and arithmetic release the GIL, for long enough on
    large arrays (8 views of 48k pixels: 167 -> 118 ms, 27k: 87 -> 75 ms), not on small
    ones (8 of 12k: 46 ms on one thread, 52 ms on two)."""
    views = list(views)
    if len(views) < 2 or pixels < _THREADED * len(views):
        return [fn(i) for i in views]
    with ThreadPoolExecutor(2, thread_name_prefix="invlight-assess") as pool:
        return list(pool.map(fn, views))


def image_metrics(observed, r, pixel, width: int) -> dict:
    """PSNR and SSIM of the fitted view against the observed one (linear values, data
    range 1): PSNR over the fitted pixels, SSIM over the box that holds them (the pixels
    not fitted equal in both).  Both as scikit-image's metrics compute them (a test holds
    them equal), here in NumPy: their modules import scipy (0.3-0.7 s, a tenth of a fit)."""
    if len(pixel) == 0 or not np.all(np.isfinite(r)):
        return {"psnr": None, "ssim": None}
    mse = float(np.mean(np.square(r, dtype=np.float64)))
    psnr = float("inf") if mse == 0 else 10 * math.log10(1.0 / mse)
    box = _box(pixel, width)
    if min(box[1:]) < SSIM_WINDOW:
        return {"psnr": psnr, "ssim": None}
    return {"psnr": psnr, "ssim": ssim(_in_box(observed, *box), _in_box(observed + r, *box))}


SSIM_WINDOW = 7


def ssim(a, b, k: int = SSIM_WINDOW) -> float:
    """The mean structural similarity of images a and b (H, W, C), data range 1:
    skimage.metrics.structural_similarity(a, b, data_range=1, channel_axis=2) (Wang et
    al. 2004 with a uniform k x k window, sample covariances, the mean over the windows
    that lie inside the image, then over the channels)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    height, width = a.shape[0] - k + 1, a.shape[1] - k + 1
    # A channel at a time, each plane's sums in arrays that stay in cache (the planes of
    # all three channels at once: 1.7x slower, the same values).  The formula needs the
    # variances only summed, so four planes: x, y, x^2 + y^2 and xy.
    rows, u = np.empty((height, a.shape[1])), np.empty((4, height, width))
    c1, c2 = 0.01**2, 0.03**2
    sample = k**2 / (k**2 - 1)
    means = []
    for c in range(a.shape[2]):
        x, y = np.ascontiguousarray(a[..., c]), np.ascontiguousarray(b[..., c])
        for plane, out in zip((x, y, x * x + y * y, x * y), u):
            _window_sums(plane, k, rows, out)
        ux, uy, usq, uxy = u / k**2
        vxy = sample * (uxy - ux * uy)
        sum_v = sample * (usq - ux * ux - uy * uy)  # vx + vy
        s = (2 * ux * uy + c1) * (2 * vxy + c2) / ((ux**2 + uy**2 + c1) * (sum_v + c2))
        means.append(s.mean())
    return float(np.mean(means))


def _window_sums(x, k: int, rows, out):
    """`out` (h, w) := the sums over every k x k window inside the plane x (H, W): k
    shifted slices added down the rows into `rows` (h, W), then k along them (5x faster
    than running sums, whose pass down the columns is strided)."""
    h, w = out.shape
    np.copyto(rows, x[:h])
    for i in range(1, k):
        rows += x[i : i + h]
    np.copyto(out, rows[:, :w])
    for i in range(1, k):
        out += rows[:, i : i + w]
    return out


def assess_fit(scene, images, gbufs, fitted_scene, *, mode=None, n_params: int = 0) -> Assessment:
    """`assess` of a fit from its inputs: renders `fitted_scene` (the fit's `result.scene`)
    on `gbufs` in float64, takes the residuals over the pixels the fit used (`view_residuals`
    with the fit's censoring) and each view's `noise_floor`, and names views as
    "views[i] (image)"."""
    import jax
    import jax.numpy as jnp

    from invlight import render

    from ._problem import clips_at_one

    with jax.enable_x64(True):
        fitted = render(fitted_scene, mode=mode, dtype=jnp.float64, gbufs=gbufs)
    clamp = [clips_at_one(scene, i) for i in range(len(scene.views))]
    r, pixels, observed = view_residuals(images, fitted, gbufs, clamp=clamp)
    floors = [noise_floor(scene, i, observed[i]) for i in range(len(r))]
    names = [f"views[{i}] ({v.image})" for i, v in enumerate(scene.views)]
    widths = [v.width for v in scene.views]
    return assess(r, floors, names, pixels=pixels, widths=widths, n_params=n_params)
