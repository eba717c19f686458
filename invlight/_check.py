"""Camera checks: does each view's camera see the mesh where its image shows something?

A wrong camera convention is the most common mistake with a real image set, and a fit
accepts it: it just fits worse.  Before fitting, each view's coverage mask (the pixels the
mesh covers through that camera, from the G-buffer) is compared with the image's
foreground: its alpha channel when it has a useful one (alpha > 0), otherwise the pixels
clearly above the background level.

The strong signal is foreground *outside* the mesh: a correct camera explains every lit
pixel.  The converse (mesh pixels that look like background) is no evidence: a spotlight
or a light without ambient leaves parts of a correctly placed mesh black.  So the verdict
goes by the fraction of the foreground that falls outside the (slightly dilated) mask;
the overlap (IoU) of the two is reported beside it.

The two image filters (a 3x3 median, a dilation) are NumPy's few lines, equal to
scipy.ndimage's median_filter(mode="nearest") and binary_dilation: importing scipy.ndimage
costs ~0.4 s, a tenth of a fit, and a fit checks its cameras every time.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._camera import check_rotation
from ._errors import InvlightError

__all__ = ["ViewCheck", "check_cameras", "format_checks"]

# Fractions of the foreground outside the mesh: below WARN a view is fine; from BAD on its
# camera is wrong.  A correct camera leaves only noise specks and silhouette pixels outside.
WARN_OUTSIDE = 0.05
BAD_OUTSIDE = 0.2
_MIN_FOREGROUND = 16  # fewer foreground pixels than this say nothing about the camera
_DILATE = 2  # pixels of slack at the silhouette (filtering and rounding shift edges)

CAUSES = (
    "likely causes: OpenCV-style camera axes (y down, z forward: negate rows 1 and 2 of "
    "the view matrix), a transposed matrix, or a camera-to-world matrix given where "
    "world-to-camera is expected (invert it)"
)


@dataclasses.dataclass(frozen=True)
class ViewCheck:
    """The camera check of one view.

    `covered`: pixels the mesh covers through this camera; `foreground`: pixels the image
    shows something at (`source` says how that was decided: "alpha" or "brightness");
    `inside`: foreground pixels on the mesh; `outside_fraction`: the foreground's fraction
    off the (dilated) mesh; `iou`: |foreground ∩ covered| / |foreground ∪ covered|.
    `verdict`: "ok", "warn", "bad" (the camera does not match the image) or "blank" (the
    image shows nothing: it cannot be checked, and is probably the wrong file).
    """

    index: int
    image: str
    covered: int
    foreground: int
    inside: int
    outside_fraction: float
    iou: float
    source: str
    verdict: str
    message: str

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def _foreground(image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, str]:
    """The (H, W) bool foreground of an image and how it was found."""
    if image.shape[2] == 4:
        alpha = image[..., 3]
        if (alpha <= 0).any():  # an alpha that masks something is the user's own coverage
            return alpha > 0, "alpha"
    lum = image[..., :3].mean(axis=2).astype(np.float64)
    # A 3x3 median removes isolated noise (a speck on a black background) and keeps shapes.
    smooth = _median3(lum)
    # The background is what the mesh does not cover (all of it, when the camera is right;
    # a low quantile still finds it when a wrong camera puts the object there).
    pool = smooth[~mask] if (~mask).sum() >= _MIN_FOREGROUND else smooth.ravel()
    background = float(np.quantile(pool, 0.1))
    # Noise of the background: the spread of pixels about their local median.
    rest = (lum - smooth)[~mask] if (~mask).any() else (lum - smooth).ravel()
    noise = 1.4826 * float(np.median(np.abs(rest - np.median(rest))))
    span = float(np.quantile(smooth, 0.99)) - background
    margin = max(0.05 * span, 6.0 * noise, 2.0 / 255.0)
    return smooth > background + margin, "brightness"


def _median3(x: np.ndarray, rows: int = 256) -> np.ndarray:
    """The 3x3 median of each pixel of x (H, W), edges repeated outward: the nine
    neighbours' median by a sorting network of 19 compare-exchanges (Paeth's; Devillard's
    `opt_med9`), the same values as np.median's in a ninth of the time; by bands of
    `rows` rows, so that the nine values per pixel never take more than a band's memory."""
    padded = np.pad(x, 1, mode="edge")
    out = np.empty_like(x)
    w = x.shape[1]
    for r in range(0, x.shape[0], rows):
        h = min(rows, x.shape[0] - r)
        # In place, in ten buffers: fresh arrays would each fault in new pages.
        p = [padded[r + i : r + i + h, j : j + w].copy() for i in range(3) for j in range(3)]
        low = np.empty_like(p[0])
        for a, b in _MEDIAN9:
            np.minimum(p[a], p[b], out=low)
            np.maximum(p[a], p[b], out=p[b])
            p[a], low = low, p[a]
        out[r : r + h] = p[4]
    return out


# (Devillard, "Fast median search: an ANSI C implementation", 1998, after Paeth.)
_MEDIAN9 = (
    (1, 2), (4, 5), (7, 8), (0, 1), (3, 4), (6, 7), (1, 2), (4, 5), (7, 8),
    (0, 3), (5, 8), (4, 7), (3, 6), (1, 4), (2, 5), (4, 7), (4, 2), (6, 4), (4, 2),
)  # fmt: skip


def _dilate(mask: np.ndarray, iterations: int) -> np.ndarray:
    """`mask` grown by `iterations` pixels along rows and columns (the 4-neighbour cross,
    iterated: a diamond), nothing beyond the image."""
    for _ in range(iterations):
        grown = mask.copy()
        grown[1:] |= mask[:-1]
        grown[:-1] |= mask[1:]
        grown[:, 1:] |= mask[:, :-1]
        grown[:, :-1] |= mask[:, 1:]
        mask = grown
    return mask


def _check_view(i: int, view, image: np.ndarray, gb) -> ViewCheck:
    name = f"views[{i}] ({view.image})"
    mask = gb.mask
    covered = int(mask.sum())
    image = np.asarray(image, dtype=np.float32)
    if image.ndim != 3 or image.shape[:2] != mask.shape or image.shape[2] not in (3, 4):
        raise ValueError(f"{name}: image has shape {image.shape}, expected {mask.shape} RGB(A)")
    fg, source = _foreground(image, mask)
    n_fg = int(fg.sum())
    inside = int((fg & mask).sum())
    union = int((fg | mask).sum())
    iou = inside / union if union else 1.0
    try:
        check_rotation(view.view, f"{name}.view")
    except InvlightError as e:  # a Scene built in code skips the loader's check
        message = f"{e}; {CAUSES}"
        return ViewCheck(i, view.image, covered, n_fg, inside, 1.0, iou, source, "bad", message)
    if covered == 0:
        verdict = "bad"
        message = f"{name}: no pixel of this view sees the mesh (its camera looks away); {CAUSES}"
        return ViewCheck(i, view.image, 0, n_fg, 0, 1.0, 0.0, source, verdict, message)
    if n_fg < _MIN_FOREGROUND:
        message = (
            f"{name}: the image shows nothing ({n_fg} foreground pixels, the mesh covers "
            f"{covered}): a blank or wrong file? It cannot be checked, and a fit will not "
            "explain it"
        )
        return ViewCheck(i, view.image, covered, n_fg, inside, 0.0, iou, source, "blank", message)
    grown = _dilate(mask, _DILATE)
    outside = float((fg & ~grown).sum()) / n_fg
    if outside >= BAD_OUTSIDE:
        verdict = "bad"
    elif outside >= WARN_OUTSIDE:
        verdict = "warn"
    else:
        verdict = "ok"
    message = (
        f"{name}: {100 * outside:.0f}% of the image's foreground ({n_fg} pixels, by "
        f"{source}) lies off the mesh as this camera sees it (overlap IoU {iou:.2f})"
    )
    if verdict != "ok":
        message += f"; {CAUSES}"
    return ViewCheck(i, view.image, covered, n_fg, inside, outside, iou, source, verdict, message)


def check_cameras(scene, images, gbufs=None) -> list[ViewCheck]:
    """Check every view's camera against its image; one ViewCheck per view.

    `images`: one (H, W, 3) or RGBA (H, W, 4) linear float image per view (as
    `load_images` gives them); `gbufs`: the scene's G-buffers when already computed
    (`invlight.gbuffers(scene)`), else they are computed here.  Pure: prints nothing and
    raises nothing for a bad camera; the verdicts say.
    """
    if gbufs is None:
        from ._render import gbuffers

        gbufs = gbuffers(scene)
    if not (len(images) == len(gbufs) == len(scene.views)):
        raise ValueError(
            f"check_cameras: {len(images)} images and {len(gbufs)} G-buffers for "
            f"{len(scene.views)} views"
        )
    return [
        _check_view(i, view, image, gb)
        for i, (view, image, gb) in enumerate(zip(scene.views, images, gbufs))
    ]


def format_checks(checks: list[ViewCheck]) -> str:
    """A table of the checks, one view a row."""
    rows = [("view", "image", "covered", "foreground", "off mesh", "IoU", "by", "verdict")]
    for c in checks:
        rows.append(
            (
                str(c.index),
                c.image,
                str(c.covered),
                str(c.foreground),
                f"{100 * c.outside_fraction:.1f}%",
                f"{c.iou:.2f}",
                c.source,
                c.verdict,
            )
        )
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    return "\n".join(
        "  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows
    )
