"""The least-squares problem: residuals of predicted against observed covered pixels.

Observed images are linear (sRGB ones were decoded on load), RGB or RGBA: a pixel whose
alpha is 0 is left out of the residuals.  In a clamped (LDR) scene, and in any integer
image file (which saturates at 1 whatever the scene says), a pixel channel at the clip
level (>= 1) says only "at least this bright": it is censored,
contributing pred - obs only when the prediction is darker, nothing when brighter.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from invlight import Frames, InvlightError, prepare, shade_frames
from invlight._render import shade_frames_soa

from ._params import records

__all__ = [
    "LOSSES",
    "Problem",
    "Residuals",
    "clips_at_one",
    "make_problem",
    "predicted",
    "residuals",
    "split_views",
]

LOSSES = ("linear", "huber", "cauchy")


class Problem(eqx.Module):
    """The constant arrays of a fit (jit arguments, not baked-in constants)."""

    frames: Frames
    observed: list[jax.Array]  # (K, 3) per view
    censored: list[jax.Array]  # (K, 3) bool per view
    weights: list[jax.Array]  # () sqrt of each view's weight
    pixels: list[jax.Array]  # (K,) per view: the flat pixel index (row * W + column)


_INTEGER_FILES = (".png", ".tif", ".tiff", ".jpg", ".jpeg")


def clips_at_one(scene, i: int) -> bool:
    """Whether view `i`'s observed value 1 means "at least 1": in a clamped (LDR) scene,
    and in any integer file (PNG, TIFF, JPEG), which cannot hold more whatever the scene."""
    ext = scene.views[i].image.rsplit(".", 1)[-1].lower()
    return bool(scene.light_model.clamp) or f".{ext}" in _INTEGER_FILES


def make_problem(
    scene,
    images,
    gbufs,
    *,
    mode=None,
    dtype=jnp.float64,
    weights=None,
    subsample: float = 1.0,
    seed: int = 0,
) -> Problem:
    if len(images) != len(scene.views):
        raise InvlightError(f"images: {len(images)} given for {len(scene.views)} views")
    weights = [1.0] * len(scene.views) if weights is None else list(weights)
    if len(weights) != len(scene.views) or any(not (w >= 0) for w in weights):
        raise InvlightError(f"weights: need one weight >= 0 per view; got {weights}")
    rng = np.random.default_rng(seed)
    observed, censored, keep, pixels = [], [], [], []
    for i, (gb, image, view) in enumerate(zip(gbufs, images, scene.views)):
        image = np.asarray(image)
        if image.shape not in ((view.height, view.width, 3), (view.height, view.width, 4)):
            raise InvlightError(
                f"{view.image}: image is {image.shape[1::-1]} (WxH) with shape {image.shape}; "
                f"the scene says {view.width}x{view.height} RGB (or RGBA)"
            )
        if len(gb.pixel) == 0:
            # Its image says nothing about the lighting: a camera looking away from the mesh,
            # or a view matrix given transposed or inverted, which the user should hear of.
            raise InvlightError(
                f"views[{i}] ({view.image}): no pixel of this view sees the mesh; is its "
                "camera looking away, or its view matrix transposed or inverted?"
            )
        obs = image.reshape(-1, image.shape[2])[gb.pixel]
        # An RGBA image's alpha is its coverage: a pixel with alpha 0 is not observed.
        opaque = obs[:, 3] > 0 if image.shape[2] == 4 else np.ones(len(obs), bool)
        obs = obs[:, :3]
        if not np.all(np.isfinite(obs)):
            raise InvlightError(f"{view.image}: non-finite pixel values on the mesh")
        k = rng.random(len(obs)) < subsample if subsample < 1.0 else np.ones(len(obs), bool)
        k &= opaque
        keep.append(k)
        pixels.append(jnp.asarray(np.asarray(gb.pixel)[k], jnp.int32))
        observed.append(jnp.asarray(obs[k], dtype))
        censored.append(jnp.asarray((obs[k] >= 1.0) & clips_at_one(scene, i)))
    if sum(len(o) for o in observed) == 0:
        raise InvlightError("views: no pixel of any view sees the mesh; nothing to fit")
    frames = prepare(scene, mode, dtype, gbufs, keep)
    weights = [jnp.asarray(np.sqrt(w), dtype) for w in weights]
    return Problem(frames, observed, censored, weights, pixels)


def split_views(problem: Problem, r) -> list[np.ndarray]:
    """The flat vector of `residuals` (linear loss) as one (K_i, 3) array per view, without
    the views' weights (NaN for a view of weight 0)."""
    r = np.asarray(r, np.float64).reshape(-1, 3)
    per_view = np.split(r, np.cumsum([len(o) for o in problem.observed])[:-1])
    return [
        v / float(w) if float(w) > 0 else np.full_like(v, np.nan)
        for v, w in zip(per_view, problem.weights)
    ]


def predicted(material, lights, light_model, problem: Problem, spot_smoothing=None):
    return shade_frames(material, lights, light_model, problem.frames, spot_smoothing)


def _robust(r, loss: str, scale: float):
    """Residuals whose squares are the robust loss rho(r^2) (scipy's convention)."""
    if loss == "linear":
        return r
    z = (r / scale) ** 2
    if loss == "huber":
        rho = jnp.where(z <= 1, z, 2 * jnp.sqrt(jnp.where(z <= 1, 1, z)) - 1)
    else:  # cauchy
        rho = jnp.log1p(z)
    # sign(r) sqrt(rho) scale, with a double where so the root's derivative at 0 is finite.
    positive = rho > 0
    root = jnp.sqrt(jnp.where(positive, rho, 1))
    return jnp.where(positive, jnp.sign(r) * root * scale, 0)


def residuals(
    material,
    lights,
    light_model,
    problem: Problem,
    *,
    spot_smoothing=None,
    loss: str = "linear",
    loss_scale: float = 0.05,
):
    """One flat residual vector over every kept pixel channel of every view (view by view,
    pixel by pixel, channel-minor: each view's (K_i, 3) residuals, flattened)."""
    # Channel by channel over all views at once (the shading's own layout), interleaved
    # once at the end: per-view pieces cost more than the shading in a Jacobian pass.
    channels = shade_frames_soa(material, lights, light_model, problem.frames, spot_smoothing)
    join = lambda xs: xs[0] if len(xs) == 1 else jnp.concatenate(xs)  # noqa: E731
    obs, cens = join(problem.observed), join(problem.censored)
    w = join([jnp.broadcast_to(w, (len(o),)) for w, o in zip(problem.weights, problem.observed)])
    out = []
    for c, pred in enumerate(channels):
        r = pred - obs[:, c]
        r = jnp.where(cens[:, c], jnp.minimum(r, 0), r)
        out.append(w * r)
    return _robust(jnp.stack(out, axis=1).reshape(-1), loss, loss_scale)


class Residuals(eqx.Module):
    """The residuals as a function of the free parameters' values (not their transforms):
    `Residuals(scene, params)(values, problem, spot_smoothing=None)` is the flat residual
    vector of `residuals`, jittable and differentiable in `values`.  The one residual
    function of the fit's start and analysis, and of the benchmark's peers."""

    scene: object = eqx.field(static=True)
    params: tuple = eqx.field(static=True)
    loss: str = eqx.field(static=True, default="linear")
    loss_scale: float = eqx.field(static=True, default=0.05)

    def __call__(self, values, problem: Problem, spot_smoothing=None):
        m, ls, lm = records(self.scene, list(self.params), values)
        return residuals(
            m,
            ls,
            lm,
            problem,
            spot_smoothing=spot_smoothing,
            loss=self.loss,
            loss_scale=self.loss_scale,
        )
