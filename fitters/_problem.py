"""The least-squares problem: residuals of predicted against observed covered pixels.

Observed images are linear (sRGB ones were decoded on load), RGB or RGBA: a pixel whose
alpha is 0 is left out of the residuals.  In a clamped (LDR) scene, and in any integer
image file (which saturates at 1 whatever the scene says), a pixel channel at the clip
level (>= 1) says only "at least this bright": it is censored,
contributing pred - obs only when the prediction is darker, nothing when brighter.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from invlight import (
    NO_SPOT,
    Chunk,
    Frames,
    InvlightError,
    basis_channel,
    basis_colours,
    blend,
    on_device,
    prepare,
    shade_basis,
    shade_frames_soa,
    with_light_geometry,
    without_light_geometry,
)
from invlight.pytree import Record, field, is_array, replace

from ._params import (
    COLOUR_FIELDS,
    Parameter,
    all_groups,
    group_value,
    jacobian_blocks,
    records,
)

__all__ = [
    "LOSSES",
    "Problem",
    "Residuals",
    "clips_at_one",
    "flat_residuals",
    "in_precision",
    "make_problem",
    "per_view",
    "residuals",
    "split_views",
    "sum_of_squares",
]

LOSSES = ("linear", "huber", "cauchy")


class Problem(Record):
    """The constant arrays of a fit (jit arguments, not baked-in constants).

    The pixels of every view are joined, view by view (each view's in its G-buffer's
    order): the residuals are computed over all of them at once, and joining them in
    each evaluation would cost a fifth of it."""

    frames: Frames
    observed: jax.Array  # (K, 3) over all views
    censored: jax.Array  # (K, 3) bool
    weight: jax.Array  # (K,) the sqrt of each pixel's view weight
    weights: list[jax.Array]  # () the sqrt of each view's weight
    pixels: list[jax.Array]  # (K_i,) per view: the flat pixel index (row * W + column)
    # Per chunk of `frames`: in vertex mode, which vertex pairs its pixels blend (`Pairs`),
    # for the Gauss-Newton products in vertex space; None in fragment mode.
    pairs: list[Pairs | None]


class Pairs(Record):
    """The interpolation W (pixels x vertices) of a vertex-mode chunk, laid out for the
    Gauss-Newton products in vertex space: the vertex pairs (a, b), a <= b, that its
    pixels blend (the corner pairs of each covered triangle, in ascending order of a),
    and each pixel's nine corner pairs (j1, j2) as indices into them (both orders of two
    corners to the one pair), with weights w_kj1 w_kj2: the sparsity of the symmetric
    M = Wᵀ diag(d) W, whose entry for a pair a < b is kept as M_ab + M_ba.

    `base` is M for d = the squared view weights, which it is for the linear loss but at
    censored pixels (the clipped ones, `censored`: a fixed, usually small set), so that a
    fit's products scatter only those: the full scatter over 9 pairs per pixel costs
    several forward evaluations."""

    corners: tuple[jax.Array, jax.Array, jax.Array]  # (K,) vertex indices each
    weights: tuple[jax.Array, jax.Array, jax.Array]  # (K,) barycentrics each
    a: jax.Array  # (P,) the pairs' first vertices, ascending
    b: jax.Array  # (P,) their second, b >= a
    pair: jax.Array  # (K, 9) each pixel's corner pairs, indices into (a, b)
    pair_weight: jax.Array  # (K, 9)
    base: jax.Array  # (P,): M for d = the squared view weights
    censored: jax.Array  # (C,) the pixels with a censored channel

    @classmethod
    def of(cls, chunk: Chunk, weight: np.ndarray, censored: np.ndarray) -> Pairs:
        """`weight` (K,): each pixel's view weight (sqrt); `censored` (K,): whether any of
        its channels is censored."""
        corners = np.stack([np.asarray(c, np.int64) for c in chunk.corners], axis=1)  # (K, 3)
        w = np.stack([np.asarray(x, np.float64) for x in chunk.weights], axis=1)
        m = int(corners.max()) + 1 if corners.size else 1
        # The covered triangles (their corner triples), then the pairs of their corners.
        triangles, triangle = np.unique(
            (corners[:, 0] * m + corners[:, 1]) * m + corners[:, 2], return_inverse=True
        )
        t = np.stack([triangles // (m * m), (triangles // m) % m, triangles % m], axis=1)
        first, second = np.repeat(t, 3, axis=1), np.tile(t, (1, 3))  # the 9 corner pairs
        keys, pair = np.unique(
            (np.minimum(first, second) * m + np.maximum(first, second)).ravel(),
            return_inverse=True,
        )
        dtype = chunk.weights[0].dtype
        i32 = lambda x: _host(x, np.int32)  # noqa: E731
        pixel_pair = pair.reshape(-1, 9)[triangle.ravel()]
        pair_weight = np.repeat(w, 3, axis=1) * np.tile(w, (1, 3))
        base = np.bincount(
            pixel_pair.ravel(), (pair_weight * weight[:, None] ** 2).ravel(), len(keys)
        )
        return cls(
            chunk.corners,
            chunk.weights,
            i32(keys // m),
            i32(keys % m),
            i32(pixel_pair),
            _host(pair_weight, dtype),
            _host(base, dtype),
            i32(np.flatnonzero(censored)),
        )

    def transpose(self, x, m: int):
        """Wᵀ x: pixel values x (K,) summed onto the m vertices they blend, (m,)."""
        out = jnp.zeros(m, x.dtype)
        for i, w in zip(self.corners, self.weights):
            out = out.at[i].add(w * x, mode="promise_in_bounds")
        return out

    def gram(self, d, pixels=None):
        """The entries of M = Wᵀ diag(d) W, one per pair and channel (P, 3), for pixel
        weights d (K, 3); with `pixels` (C,), the sum over those pixels only, d (C, 3)."""
        pair, weight = (self.pair, self.pair_weight) if pixels is None else (
            self.pair[pixels], self.pair_weight[pixels]
        )  # fmt: skip
        values = (weight[:, :, None] * d[:, None, :]).reshape(-1, 3)  # (9K, 3)
        return jax.ops.segment_sum(values, pair.reshape(-1), self.a.shape[0])

    def linear_gram(self, a, w):
        """M (P, 3) for the derivatives a (three (K,) channels) of the linear loss's
        residuals, which are the view weights w (K,) but at the censored pixels: `base`
        plus their difference there."""
        if self.censored.shape[0] == 0:
            return jnp.broadcast_to(self.base[:, None], (self.base.shape[0], 3))
        c = self.censored
        d = jnp.stack([x[c] ** 2 - w[c] ** 2 for x in a], axis=1)  # (C, 3): a few pixels
        return self.base[:, None] + self.gram(d, c)

    def quadratic(self, M, J):
        """J M Jᵀ (n_b, n_b) for vertex tangents J (n_b, m) and M's entries (P,): H + Hᵀ
        with H = sum over the pairs of (M_ab / 2) J[:, a] J[:, b]ᵀ (each pair once, a <= b:
        half the gathers of both orders, which cost most here)."""
        rows = J[:, self.b] * (M / 2)[None, :]  # (n_b, P)
        Y = jax.ops.segment_sum(rows.T, self.a, J.shape[1], indices_are_sorted=True)
        H = J @ Y
        return H + H.T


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
    """The problem of `scene`'s views: their covered pixels (a random fraction `subsample`
    of them, by `seed`), built in float64 and converted to `dtype` (`in_precision`)."""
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
        pixels.append(_host(np.asarray(gb.pixel)[k], np.int32))
        seen = np.compress(k, obs, axis=0)  # (obs[k], 4-10x faster)
        observed.append(seen)
        censored.append(seen >= 1.0 if clips_at_one(scene, i) else np.zeros(seen.shape, bool))
    if sum(len(o) for o in observed) == 0:
        raise InvlightError("views: no pixel of any view sees the mesh; nothing to fit")
    f64 = jnp.float64
    frames = prepare(scene, mode, f64, gbufs, keep, device=False)  # (put with the rest)
    wide = jax.dtypes.canonicalize_dtype(dtype) == jax.dtypes.canonicalize_dtype(f64)
    if wide:  # (`in_precision` leaves it out of a narrower problem)
        frames = with_light_geometry(frames, scene.lights, scene.light_model)
    root = np.sqrt(np.asarray(weights, np.float64))
    weight = np.repeat(root, [len(o) for o in observed])
    censored = np.concatenate(censored)
    pairs = _pairs(frames, weight, censored)
    problem = Problem(
        frames,
        _host(np.concatenate(observed), f64),
        _host(censored, bool),
        _host(weight, f64),
        [_host(w, f64) for w in root],
        pixels,
        pairs,
    )
    if not wide:
        return in_precision(problem, dtype)
    return on_device(problem)


def in_precision(problem: Problem, dtype) -> Problem:
    """`problem` with its floating arrays in `dtype` (how `make_problem` builds one in a
    precision other than float64, and how a fit makes its float32 levels from the float64
    ones it also needs, without building them again).  Below float64 the lights' geometry
    is left out, and shaded from the points as the precision computes it: a float32 solve
    from the float64 geometry rounded took another path through an ill-conditioned case
    (k2 = 50, `tests/test_fit_extremes.py`) and stopped at k0 = 0.0011 instead of 0.5."""
    dtype = jax.dtypes.canonicalize_dtype(dtype)

    def convert(x):
        floating = is_array(x) and np.issubdtype(x.dtype, np.floating)
        return np.asarray(x).astype(dtype) if floating else x

    if dtype != jax.dtypes.canonicalize_dtype(jnp.float64):
        problem = replace(problem, frames=without_light_geometry(problem.frames))
    return on_device(jax.tree.map(convert, problem))


def _host(x, dtype) -> np.ndarray:
    """`x` converted by NumPy to what JAX makes of `dtype` (`on_device` puts it there)."""
    return np.asarray(x, jax.dtypes.canonicalize_dtype(dtype))


def _pairs(frames: Frames, w, censored) -> list[Pairs | None]:
    """Each chunk's `Pairs` (vertex mode) or None (fragment mode), given each pixel's
    sqrt view weight `w` (K,) and `censored` (K, 3).  A chunk's pixels are consecutive
    in the views' order."""
    vertex = any(chunk.corners is not None for chunk in frames.chunks)
    cens = censored.any(axis=1) if vertex else None  # (fragment mode needs none)
    found, start = [], 0
    for chunk in frames.chunks:
        if chunk.corners is None:
            found.append(None)
            start += chunk.positions[0].shape[0]
            continue
        k = chunk.weights[0].shape[0]
        found.append(Pairs.of(chunk, w[start : start + k], cens[start : start + k]))
        start += k
    return found


def per_view(problem: Problem, x) -> list[np.ndarray]:
    """`x` (K, ...) over all of the problem's pixels, split into its views'."""
    return np.split(np.asarray(x), np.cumsum([len(p) for p in problem.pixels])[:-1])


def split_views(problem: Problem, r) -> list[np.ndarray]:
    """The flat vector of `residuals` (linear loss) as one (K_i, 3) array per view, without
    the views' weights (NaN for a view of weight 0)."""
    views = per_view(problem, np.asarray(r, np.float64).reshape(-1, 3))
    return [
        v / float(w) if float(w) > 0 else np.full_like(v, np.nan)
        for v, w in zip(views, problem.weights)
    ]


def sum_of_squares(channels) -> float:
    """The residuals' sum of squares from their three channels (`Residuals.gauss_newton`)."""
    return float(sum(np.dot(c, c) for c in (np.asarray(x, np.float64) for x in channels)))


def flat_residuals(channels) -> np.ndarray:
    """The flat residual vector (channel-minor, as `residuals` gives it) from the three
    channels' (K,) residuals that `Residuals.gauss_newton` gives."""
    return np.stack([np.asarray(c, np.float64) for c in channels], axis=1).reshape(-1)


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
    return _interleave(
        [_residual(problem, c, pred, loss, loss_scale) for c, pred in enumerate(channels)]
    )


def _residual(problem: Problem, c: int, pred, loss: str, loss_scale: float):
    """Channel c's residuals (K,) over all views from its predictions (K,): weighted,
    censored, robust.  Elementwise in `pred`."""
    r = pred - problem.observed[:, c]
    r = jnp.where(problem.censored[:, c], jnp.minimum(r, 0), r)
    return _robust(problem.weight * r, loss, loss_scale)


def _interleave(channels):
    return jnp.stack(channels, axis=1).reshape(-1)


class Residuals(Record):
    """The residuals as a function of the free parameters' values (not their transforms):
    `Residuals(scene, params)(values, problem, spot_smoothing=None)` is the flat residual
    vector of `residuals`, jittable and differentiable in `values`.  The one residual
    function of the fit's start and analysis, and of the benchmark's peers."""

    scene: object = field(static=True)
    params: tuple = field(static=True)
    loss: str = field(static=True, default="linear")
    loss_scale: float = field(static=True, default=0.05)
    # Inside a compiled program (`fitters._programs`): the values of `fixed_colours`, its
    # inputs; () elsewhere, where they are the scene's own.
    colours: tuple = ()

    def __call__(self, values, problem: Problem, spot_smoothing=None):
        m, ls, lm = self.records(values)
        return residuals(
            m,
            ls,
            lm,
            problem,
            spot_smoothing=spot_smoothing,
            loss=self.loss,
            loss_scale=self.loss_scale,
        )

    @property
    def spotlit(self) -> bool:
        """Whether a spot cone's edge (so its smoothing) can matter: a cutoff is free, or
        some light's is below 180."""
        return any(p.field == "spot_cutoff" for p in self.params) or any(
            float(np.asarray(li.spot_cutoff)) != NO_SPOT for li in self.scene.lights
        )

    def fixed_colours(self) -> tuple[Parameter, ...]:
        """The colour groups (material, light and global ambient colours) that are not free
        and not zero.  A compiled program takes their values as inputs (`colour_values`)
        rather than as constants of its code: sets that differ only in such colours (known
        lights, a measured material) share their programs.  Zero ones stay constants, and
        so does everything else the shading specialises on (GL's attenuation (1, 0, 0),
        directional lights, cutoff 180): the program's structure."""
        return self._fixed_colours

    # Found once per residual (its scene and parameters are fixed): every call of a
    # compiled program asks for them, 0.13 ms each, a quarter of a kept result's return.
    @functools.cached_property
    def _fixed_colours(self) -> tuple[Parameter, ...]:
        free = {p.group for p in self.params}
        colours = (Parameter.named(g) for g in all_groups(self.scene))
        return tuple(
            p
            for p in colours
            if p.field in COLOUR_FIELDS
            and p.group not in free
            and np.any(group_value(self.scene, p.group))
        )

    def colour_values(self) -> tuple[np.ndarray, ...]:
        """The scene's values of `fixed_colours`, float64."""
        return self._colour_values

    @functools.cached_property
    def _colour_values(self) -> tuple[np.ndarray, ...]:
        return tuple(group_value(self.scene, p.group) for p in self.fixed_colours())

    def with_colours(self, colours) -> Residuals:
        """This residual with `fixed_colours` at `colours` (a program's inputs)."""
        return replace(self, colours=tuple(colours))

    def records(self, values):
        """(material, lights, light_model) at the free parameters' `values` (`records`),
        with `fixed_colours` at `colours` where they are given (in the values' dtype)."""
        if not self.colours:
            return records(self.scene, list(self.params), values)
        values = [values[k] for k in range(len(self.params))]
        dtype = jnp.result_type(*values)
        colours = [jnp.asarray(c, dtype) for c in self.colours]
        return records(self.scene, [*self.params, *self.fixed_colours()], [*values, *colours])

    def key(self) -> str:
        """What a trace of this residual depends on besides its arguments' arrays (a
        compiled program's key, `fitters._programs`): the records' values but the free
        ones and `fixed_colours` (inputs of the program: everything else is concrete in
        it), the free parameters and the loss."""
        colours = [
            Parameter.named(f"{p.group}[{i}]") for p in self.fixed_colours() for i in range(3)
        ]
        inputs = [*self.params, *colours]
        material, lights, model = records(self.scene, inputs, np.full(len(inputs), np.nan))
        leaves, treedef = jax.tree.flatten((material, tuple(lights), model))
        values = [np.asarray(x).tolist() for x in leaves]
        names = [p.name for p in self.params]
        return f"{treedef} {values} {names} {self.loss} {self.loss_scale!r}"

    def gauss_newton(self, values, problem: Problem, spot_smoothing=None):
        """(JᵀJ, Jᵀr, r) at `values`, J the Jacobian of the residuals in the values, r as
        its three channels (K,) (`flat_residuals` makes the flat vector: interleaving it
        here would cost a tenth of the evaluation): `gauss_newton_blocks` assembled.  The
        fit assembles them on the host instead (`fitters._analysis.value_gram`)."""
        n = len(self.params)
        Gs, gs, r = self.gauss_newton_blocks(values, problem, spot_smoothing)
        G, g = jnp.zeros((n, n), values.dtype), jnp.zeros(n, values.dtype)
        for idx, Gc, gc in zip(self.block_index(problem), Gs, gs):
            G = G.at[np.ix_(idx, idx)].add(Gc)
            g = g.at[idx].add(gc)
        return G, g, r

    def block_index(self, problem: Problem) -> list[np.ndarray]:
        """The parameters (indices) of each of `gauss_newton_blocks`' blocks, per chunk
        per channel c those whose tangents reach c (a colour reaches only its own)."""
        return self._channel_index * len(problem.frames.chunks)

    @functools.cached_property
    def _channel_index(self) -> list[np.ndarray]:
        blocks = jacobian_blocks(self.params)
        return [
            np.array([b[j] for b, channels in blocks for j in _reaching(channels, c)], np.intp)
            for c in range(3)
        ]

    def gauss_newton_blocks(self, values, problem: Problem, spot_smoothing=None):
        """(the blocks of JᵀJ, those of Jᵀr, r): per chunk per channel, the products of the
        tangents of the parameters that reach it (`block_index`), which JᵀJ and Jᵀr sum
        (each block a product of its own: scattering them into n x n arrays inside the
        program would be a dozen more small kernels to compile).

        Only the shaded points are differentiated: the pixels in fragment mode, the
        vertices in vertex mode (often 5-10x fewer), whose tangents reach the pixels only
        through the interpolation, a fixed linear map W.  The residuals' own
        post-processing (weights, censoring, robust loss) is elementwise, a per-pixel
        derivative a, so per channel JᵀJ = J_vᵀ (Wᵀ diag(a²) W) J_v and Jᵀr = J_vᵀ Wᵀ(a r):
        the sparse vertex-pair matrix of `Pairs`, no per-pixel tangent of any parameter.
        Colours and the rest are differentiated as separate blocks (a colour's tangent
        never passes through the lighting terms).
        """
        blocks = jacobian_blocks(self.params)
        points, point_tangents = _point_rows(self, values, problem, spot_smoothing, blocks)
        # The pixels: per chunk, per channel; r and its derivative a, elementwise.
        preds = [blend(c, p) for c, p in zip(problem.frames.chunks, points)]
        join = lambda xs: xs[0] if len(xs) == 1 else jnp.concatenate(xs)  # noqa: E731
        r, a = [], []
        for c in range(3):
            post = lambda x, c=c: _residual(problem, c, x, self.loss, self.loss_scale)  # noqa: E731
            pred = join([p[c] for p in preds])
            rc, ac = jax.jvp(post, (pred,), (jnp.ones_like(pred),))
            r.append(rc)
            a.append(ac)
        Gs, gs = [], []
        start = 0
        for i, (chunk, pairs) in enumerate(zip(problem.frames.chunks, problem.pairs)):
            m = chunk.positions[0].shape[0]  # points
            k = m if pairs is None else chunk.weights[0].shape[0]  # pixels
            ak = [x[start : start + k] for x in a]
            rk = [x[start : start + k] for x in r]
            if pairs is not None:  # vertex: back to the vertices through Wᵀ
                back = [pairs.transpose(x * y, m) for x, y in zip(ak, rk)]
                if self.loss == "linear":
                    M = pairs.linear_gram(ak, problem.weight[start : start + k])
                else:
                    M = pairs.gram(jnp.stack([x * x for x in ak], axis=1))
            # Per channel, the tangents (n_c, m) of the parameters that reach it, one array
            # each (in `block_index`'s order): one product each for G and g.
            J = []
            for c in range(3):
                rows = [t[i][c] for (_, channels), t in zip(blocks, point_tangents)
                        if _reaching(channels, c)]  # fmt: skip
                J.append(rows[0] if len(rows) == 1 else jnp.concatenate(rows))
            for c, Jc in enumerate(J):
                if pairs is None:  # fragment: the points are the pixels
                    A = Jc * ak[c][None, :]
                    Gc, gc = A @ A.T, A @ (ak[c] * rk[c])
                else:
                    Gc, gc = pairs.quadratic(M[:, c], Jc), Jc @ back[c]
                Gs.append(Gc)
                gs.append(gc)
            start += k
        return Gs, gs, tuple(r)


def _reaching(channels, c: int) -> list[int]:
    """The members of a Jacobian block that reach channel c (None: every channel)."""
    return [j for j, ch in enumerate(channels) if ch in (None, c)]


def _point_rows(res: Residuals, values, problem: Problem, spot_smoothing, blocks):
    """(every chunk's point colours (three (M,) channels), and per Jacobian block (of
    `jacobian_blocks`), per chunk, per channel c the tangents (n_c, M) of the block's
    members that reach c), from one pass over the points (`shade_basis` with its
    channels): the nonlinear values' tangents (shininess, attenuation, the spot) in
    forward mode through the lighting, the colours' from the basis images.  The colours
    enter only through the basis' constant and T x 3 colours, scalars, whose tangents come
    from the records alone (`basis_colours`: no point shaded); the factors are those of
    the pass."""
    chunks = problem.frames.chunks
    model = res.scene.light_model
    shade = lambda *r: [shade_basis(*r, c, spot_smoothing, channels=True) for c in chunks]  # noqa: E731
    rest = next((b for b, channels in blocks if channels[0] is None), None)
    if rest is None:
        primal = shade(*res.records(list(values)))
    else:
        primal, tangent = zip(
            *(_rest_tangents(res, values, rest, c, spot_smoothing) for c in chunks)
        )
    tangents = []
    for b, channels in blocks:
        if b is rest:
            tangents.append([list(t) for t in tangent])
            continue
        reach = [_reaching(channels, c) for c in range(3)]
        block_rows = []
        for chunk, (constant, colours, factors, _) in zip(chunks, primal):
            colouring = lambda *r, chunk=chunk: _basis_colours(r, chunk)  # noqa: E731
            _, (dconstant, dcolours) = _block_tangents(res, values, b, colouring)
            size = chunk.positions[0].shape[0]
            rows = []
            for c in range(3):
                # The members reaching c by static indices (slices that fuse into the rows'
                # computation; an index array is a gather, one small kernel to compile each).
                pick = lambda x, c=c: jnp.stack([x[j] for j in reach[c]])[:, None]  # noqa: E731
                d = pick(dconstant[:, c])
                for t, f in enumerate(factors):
                    d = d + f[None, :] * pick(dcolours[:, t, c])
                if model.clamp:  # the channel's slope in its sum: GL's clamp (1/2 on the edge)
                    channel = lambda k, c=c: basis_channel(k, colours[:, c], factors, model)  # noqa: E731
                    _, slope = jax.jvp(channel, (constant[c],), (jnp.ones_like(constant[c]),))
                    d = d * slope[None, :]
                rows.append(jnp.broadcast_to(d, (len(reach[c]), size)))
            block_rows.append(rows)
        tangents.append(block_rows)
    return [p[3] for p in primal], tangents


POINT_BLOCK = 2048  # points per block of the nonlinear tangents (in cache: invlight's BLOCK)
_MOVING = ("position", "spot_direction")  # a light's fields that move its geometry
# Points up to which a chunk whose lights' geometry is given is differentiated at once,
# not a block at a time: its linearisation keeps ~20 values per point in memory.
WHOLE_CHUNK = 1 << 20


def _rest_tangents(res: Residuals, values, rest, chunk: Chunk, spot_smoothing):
    """(shade_basis(..., channels=True) of the chunk at `values`, and per channel the
    tangents (q, M) of the values `rest`), a block of points at a time: the loop carries
    plain arrays, each block differentiated inside it (not a loop differentiated, which
    JAX traces twice to find which of its carries have tangents).  With the lights'
    geometry given (`invlight.with_light_geometry`: no light moves), a point's shading is
    a few products and powers, and a chunk of up to WHOLE_CHUNK points is differentiated
    at once: the loop's writes cost more than cache saves."""
    size = chunk.positions[0].shape[0]
    given = chunk.geometry is not None and not any(p.field in _MOVING for p in res.params)
    if given and size <= WHOLE_CHUNK:
        # The lights' geometry given (none moves): the tangents of the whole chunk at once.
        shade = lambda *r: shade_basis(*r, chunk, spot_smoothing, channels=True)  # noqa: E731
        primal, tangents = _row_tangents(res, values, rest, shade)
        return primal, list(tangents)
    block = min(size, POINT_BLOCK)

    def one(sub):
        shade = lambda *r: shade_basis(*r, sub, spot_smoothing, channels=True)  # noqa: E731
        (_, _, factors, channels), dchannels = _row_tangents(res, values, rest, shade)
        return list(factors) + list(channels) + list(dchannels)

    constant, colours = _basis_colours(res.records(list(values)), chunk)
    T = colours.shape[0]
    if size <= block:
        out = one(chunk)
    else:

        def body(i, out):
            at = jnp.minimum(i * block, size - block)
            got = one(_slice(chunk, at, block))
            return [
                jax.lax.dynamic_update_slice_in_dim(o, g, at, o.ndim - 1) for o, g in zip(out, got)
            ]

        q, dtype = len(rest), values.dtype
        zero = [jnp.zeros(size, dtype) for _ in range(T + 3)] + [
            jnp.zeros((q, size), dtype) for _ in range(3)
        ]
        out = jax.lax.fori_loop(0, -(-size // block), body, zero)
    return (constant, colours, tuple(out[:T]), tuple(out[T : T + 3])), out[T + 3 :]


def _basis_colours(records, chunk: Chunk):
    """The chunk's basis constant and colours (`shade_basis`'), from the records alone."""
    return basis_colours(*records, orthographic=chunk.orthographic, dtype=chunk.positions[0].dtype)


def _slice(chunk: Chunk, at, size: int) -> Chunk:
    """The chunk's points at.. at + size alone (`at` may be traced)."""
    cut = lambda x: jax.lax.dynamic_slice_in_dim(x, at, size)  # noqa: E731
    part = lambda v: None if v is None else tuple(cut(x) for x in v)  # noqa: E731
    ortho = chunk.orthographic
    geometry = None if chunk.geometry is None else tuple(
        None if g is None else replace(g, arrays={k: cut(x) for k, x in g.arrays.items()})
        for g in chunk.geometry
    )  # fmt: skip
    return replace(
        chunk, positions=part(chunk.positions), normals=part(chunk.normals),
        eye=part(chunk.eye), orthographic=cut(ortho) if np.ndim(ortho) else ortho,
        corners=None, weights=None, geometry=geometry,
    )  # fmt: skip


def _row_tangents(res: Residuals, values, block, shade):
    """(shade(...) at `values`, and the tangents (q, M) of its channels (its last output)
    for each of the q values `block`): linearised once, the linear map then applied to one
    value's unit tangent at a time in a loop.  XLA:CPU computes every shared term of a
    stacked (q, M) tangent again for each row (`_block_tangents`); the loop's body reads
    them once computed (the fragment-mode products 20 % faster, the compile no longer)."""
    at, y = _shading_of(res, values, block, shade)
    out, tangent = jax.linearize(at, y)
    q = len(block)

    def row(j, rows):
        got = tangent((jnp.arange(q) == j).astype(y.dtype))[-1]
        return [jax.lax.dynamic_update_index_in_dim(r, g, j, 0) for r, g in zip(rows, got)]

    zero = [jnp.zeros((q, c.shape[0]), c.dtype) for c in out[-1]]
    return out, jax.lax.fori_loop(0, q, row, zero)


def _block_tangents(res: Residuals, values, block, shade):
    """(shade(material, lights, light_model) at `values`, and its tangents for each of
    the values `block`, stacked first), in forward mode with the other values constant."""
    at, y = _shading_of(res, values, block, shade)
    eye = jnp.eye(len(block), dtype=values.dtype)
    return jax.vmap(lambda t: jax.jvp(at, (y,), (t,)), out_axes=(None, 0))(eye)


def _shading_of(res: Residuals, values, block, shade):
    """(y -> shade(material, lights, light_model) with the values `block` at y and the
    others at `values`, and those values of `block`)."""
    n = values.shape[0]

    def at(yb):
        ys = [values[k] for k in range(n)]
        for j, k in enumerate(block):
            ys[k] = yb[j]
        return shade(*res.records(ys))

    return at, values[jnp.array(block)]
