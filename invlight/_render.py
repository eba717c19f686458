"""Rendering: the lighting equation evaluated over each view's covered pixels.

Geometry is fixed, so everything about it is computed once (`prepare`) and kept as
constant arrays; only shading runs per evaluation, on the compact set of covered pixels
(fragment mode) or of the vertices their triangles use (vertex mode).

- fragment: the equation per pixel, at the interpolated point, with the interpolated,
  renormalised normal.
- vertex: the equation per mesh vertex (normals normalised, as with GL_NORMALIZE),
  clamped per vertex when the light model clamps, then interpolated across each triangle
  with perspective-correct barycentrics: what fixed-function GL does.

GL lights in eye space.  The equation is invariant under rotations and translations, so
views whose matrix is rigid (look-at cameras) are shaded together in world space, with
each point's own vector to the eye: one evaluation (and one compiled graph) for all of
them.  A view with any other matrix (a scale, a shear) is shaded in its own eye space.

Layout: structure of arrays throughout (see `_shade`): each chunk keeps its points,
normals and eye vectors as (x, y, z) tuples of (M,) arrays, vertex mode's corners and
weights as three (K,) arrays each, and `shade_frames_soa` returns the pixels' channels as
three flat (K,) arrays over all views.  In vertex mode the equation (and, in a fit, its
tangents) is evaluated at the vertices only, and each pixel channel is
w0 c[i0] + w1 c[i1] + w2 c[i2]: three weighted gathers.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._cache import cached_arrays
from ._camera import is_orthographic
from ._gbuffer import GBuffer, gbuffer
from ._records import Light, LightModel, Material, is_concrete
from ._scene import SHADINGS
from ._shade import _interleave, light_geometry, shade_basis_soa, shade_soa
from .pytree import Record, combine, field, filter_jit, partition, replace

__all__ = [
    "Chunk",
    "Frames",
    "blend",
    "shade_basis",
    "shade_points",
    "gbuffers",
    "light_to_eye",
    "with_light_geometry",
    "without_light_geometry",
    "prepare",
    "render",
    "shade_frames",
    "shade_frames_soa",
]

_IDENTITY = tuple(tuple(float(i == j) for j in range(4)) for i in range(4))


class Chunk(Record):
    """Points shaded together, in the frame that `frame` (static, world -> frame) names.

    Structure of arrays: a vector field is a tuple (x, y, z) of (M,) arrays.  fragment: the
    points are the covered pixels.  vertex: they are the vertices the covered triangles
    use, and pixel k blends the colours of its corners `corners[j][k]` with the weights
    `weights[j][k]`, j = 0, 1, 2.
    """

    positions: tuple[jax.Array, jax.Array, jax.Array]  # (M,) each
    normals: tuple[jax.Array, jax.Array, jax.Array]  # (M,) each
    eye: tuple[jax.Array, jax.Array, jax.Array] | None  # unit vectors to the eye; None: GL's
    orthographic: jax.Array | bool  # (M,) per point, or one bool
    frame: tuple[tuple[float, ...], ...] = field(static=True)
    corners: tuple[jax.Array, jax.Array, jax.Array] | None = None  # (K,) indices each
    weights: tuple[jax.Array, jax.Array, jax.Array] | None = None  # (K,) barycentrics each
    # Per light, its geometry at the points (`with_light_geometry`), or None: computed
    # from the points when shaded.
    geometry: tuple[LightGeometry | None, ...] | None = None


class LightGeometry(Record):
    """A light's geometry at a chunk's points (`light_geometry`: (M,) arrays by name),
    for the light it was computed for (static: its position and spot direction in the
    chunk's frame); shading uses it for that light only."""

    arrays: dict
    position: tuple[float, ...] = field(static=True)
    spot_direction: tuple[float, ...] = field(static=True)

    def serves(self, light: Light) -> bool:
        """Whether `light` (in the chunk's frame) is the one it was computed for."""
        fixed = is_concrete(light.position) and is_concrete(light.spot_direction)
        return fixed and (self.position, self.spot_direction) == _light_key(light)


def _light_key(light: Light) -> tuple[tuple[float, ...], tuple[float, ...]]:
    return tuple(np.asarray(light.position, np.float64).tolist()), tuple(
        np.asarray(light.spot_direction, np.float64).tolist()
    )


def with_light_geometry(frames: Frames, lights, light_model) -> Frames:
    """`frames` (NumPy, `prepare(..., device=False)`) with each chunk's light geometry:
    for a fit, whose lights do not move, the part of the shading that depends on the points
    and the lights' positions alone, computed once (float64) rather than at every
    evaluation of its products.  A light whose position or direction a fit frees is
    traced, and `shade_basis` computes its geometry from the points then."""
    chunks = []
    for chunk in frames.chunks:
        moved = _moved(lights, chunk)
        geometry = tuple(
            LightGeometry(
                light_geometry(chunk.positions, chunk.normals, chunk.eye, li, light_model),
                *_light_key(li),
            )
            for li in moved
        )
        chunks.append(replace(chunk, geometry=geometry))
    return replace(frames, chunks=chunks)


def without_light_geometry(frames: Frames) -> Frames:
    """`frames` with no light geometry: every light shaded from the points."""
    return replace(frames, chunks=[replace(c, geometry=None) for c in frames.chunks])


def _moved(lights, chunk: Chunk):
    """The lights in the chunk's frame."""
    return lights if chunk.frame == _IDENTITY else [light_to_eye(li, chunk.frame) for li in lights]


class Frames(Record):
    """All views' shading inputs; `counts` (static) is each view's number of pixels."""

    chunks: list[Chunk]
    counts: tuple[int, ...] = field(static=True)


def _static(m) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(x) for x in row) for row in np.asarray(m))


def _unit_rows(v):
    """The rows of v (N, 3) scaled to unit length (zero rows kept): np.linalg.norm's
    lengths, summed by columns (3x faster over (N, 3))."""
    n = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])
    return v / np.where(n > 0, n, 1)[:, None]


def _transform(m, x):
    # Concrete values stay NumPy, so that `shade` still sees what a light does not use.
    if is_concrete(x):
        return np.asarray(m, np.float64) @ np.asarray(x, np.float64)
    return jnp.asarray(m, x.dtype) @ x


def light_to_eye(light: Light, view) -> Light:
    """The light as glLightfv stores it with `view` as the modelview: its position moved by
    the full matrix, its spot direction by the upper-left 3x3."""
    view = np.asarray(view, np.float64)
    moved = (_transform(view, light.position), _transform(view[:3, :3], light.spot_direction))
    return replace(light, position=moved[0], spot_direction=moved[1])


def gbuffers(scene) -> list[GBuffer]:
    """One G-buffer per view of `scene` (ray casting; the expensive, once-only part).  Kept
    in the cache while it is on (`cached_arrays`), by the mesh, its normals and the views'
    cameras and sizes."""
    parts = [scene.mesh.vertices, scene.mesh.faces, scene.vertex_normals]
    for v in scene.views:
        parts += [np.array([v.width, v.height]), v.view, v.projection]

    def cast():
        out = {}
        for i, v in enumerate(scene.views):
            gb = gbuffer(scene.mesh, v.view, v.projection, v.width, v.height, scene.vertex_normals)
            out.update({f"{i}.{name}": getattr(gb, name) for name in _GBUFFER_ARRAYS})
        return out

    arrays = cached_arrays("gbuffers", parts, cast)
    views = []
    for i, v in enumerate(scene.views):
        fields = {name: arrays[f"{i}.{name}"] for name in _GBUFFER_ARRAYS}
        for a in fields.values():
            a.setflags(write=False)
        views.append(GBuffer(v.width, v.height, **fields))
    return views


_GBUFFER_ARRAYS = tuple(
    f.name for f in dataclasses.fields(GBuffer) if f.name not in ("width", "height")
)


def _is_rigid(view) -> bool:
    R = np.asarray(view, np.float64)[:3, :3]
    return bool(np.allclose(R.T @ R, np.eye(3), atol=1e-9))


def _points(scene, view, gb: GBuffer, mode: str, keep, rigid: bool):
    """(positions, normals, eye or None, corners, weights) of one view in its frame."""
    M = np.asarray(view.view, np.float64)
    kept = lambda x: np.compress(keep, x, axis=0)  # noqa: E731 (x[keep], 4-10x faster)
    if mode == "fragment":
        if rigid:
            P, n = kept(gb.position_world), kept(gb.normal_world)
        else:
            P, n = kept(gb.position_eye), kept(gb.normal_eye)
        corners = weights = None
    else:
        faces = np.asarray(scene.mesh.faces)[gb.triangle[keep]]
        # The vertices the pixels blend, ascending, and each corner's index among them:
        # np.unique(faces, return_inverse=True) without its sort (vertex ids are dense).
        seen = np.zeros(len(scene.mesh.vertices), bool)
        seen[faces] = True
        used, corners = np.flatnonzero(seen), (np.cumsum(seen) - 1)[faces]
        weights = kept(gb.barycentric)
        P = np.asarray(scene.mesh.vertices, np.float64)[used]
        n = np.asarray(scene.vertex_normals, np.float64)[used]
        if not rigid:
            # Points move by the view; normals by its inverse transpose: n_eye = n inv(M3).
            P, n = P @ M[:3, :3].T + M[:3, 3], n @ np.linalg.inv(M[:3, :3])
        n = _unit_rows(n)
    if not rigid:
        return P, n, None, corners, weights
    # The eye's direction in world space: from each point to the camera centre with a local
    # viewer, else the eye-space +z axis, which is the rotation's third row.
    if scene.light_model.local_viewer:
        centre = -M[:3, :3].T @ M[:3, 3]
        E = _unit_rows(centre[None, :] - P)
    else:
        E = np.broadcast_to(M[2, :3], P.shape)
    return P, n, E, corners, weights


def prepare(
    scene, mode: str | None = None, dtype=jnp.float32, gbufs=None, keep=None, *, device=True
) -> Frames:
    """The shading inputs of every view of `scene` in `mode` (default: the scene's).

    `keep`, one boolean mask per view over its covered pixels, shades only those (pixel
    subsampling for fitters).  `device=False` leaves the arrays in NumPy, for a caller
    that adds its own and puts them all with one `on_device` (or converts them first)."""
    mode = scene.shading if mode is None else mode
    if mode not in SHADINGS:
        raise ValueError(f"`mode` must be one of {SHADINGS}; got {mode!r}")
    gbufs = gbuffers(scene) if gbufs is None else gbufs
    keep = [np.ones(len(gb.pixel), bool) for gb in gbufs] if keep is None else keep
    # Consecutive rigid views share one world-space chunk; any other view is its own.
    groups: list[list[int]] = []
    rigid = [_is_rigid(v.view) for v in scene.views]
    for i in range(len(scene.views)):
        if i > 0 and rigid[i] and rigid[i - 1]:
            groups[-1].append(i)
        else:
            groups.append([i])
    chunks = [_chunk(scene, [(i, gbufs[i], keep[i]) for i in g], mode, dtype) for g in groups]
    frames = Frames(chunks, tuple(int(k.sum()) for k in keep))
    return on_device(frames) if device else frames


def on_device(tree):
    """`tree` with its NumPy arrays put on the device, in one transfer (one by one, the
    puts cost more than building the arrays).  Arrays are converted by NumPy first: a
    conversion on the device would compile a small program per shape."""
    arrays, rest = partition(tree)
    return combine(jax.device_put(arrays), rest)


def _chunk(scene, members, mode, dtype) -> Chunk:
    rigid = _is_rigid(scene.views[members[0][0]].view)
    parts = [_points(scene, scene.views[i], gb, mode, k, rigid) for i, gb, k in members]
    ortho = [is_orthographic(scene.views[i].projection) for i, _, _ in members]

    def rows(x, kind=dtype):  # (M, 3) parts -> a tuple of three (M,) arrays
        x = np.asarray(np.concatenate(x), jax.dtypes.canonicalize_dtype(kind))
        return tuple(np.ascontiguousarray(x[:, j]) for j in range(3))

    P, n = rows([p[0] for p in parts]), rows([p[1] for p in parts])
    eye = rows([p[2] for p in parts]) if rigid else None
    if all(ortho) or not any(ortho):
        orthographic = bool(ortho[0])
    else:
        orthographic = np.concatenate([np.full(len(p[0]), o) for p, o in zip(parts, ortho)])
    frame = _IDENTITY if rigid else _static(scene.views[members[0][0]].view)
    if mode == "fragment":
        return Chunk(P, n, eye, orthographic, frame)
    offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    corners = rows([p[3] + o for p, o in zip(parts, offsets)], jnp.int32)
    weights = rows([p[4] for p in parts])
    return Chunk(P, n, eye, orthographic, frame, corners, weights)


def _take(values, index):
    # The indices are in range by construction: no clamping.
    return values.at[index].get(mode="promise_in_bounds")


def shade_points(material, lights, light_model, chunk: Chunk, spot_smoothing=None):
    """The colours of the chunk's points (its pixels in fragment mode, its vertices in
    vertex mode) as three (M,) channels; `lights` in world space."""
    return _on_chunk(shade_soa, material, lights, light_model, chunk, spot_smoothing)


def shade_basis(
    material, lights, light_model, chunk: Chunk, spot_smoothing=None, *, channels=False
):
    """`shade_points` split into what the colours multiply, (constant (3,), colours
    (T, 3), T factors (M,)), and with `channels` the points' colours too, from the same
    pass: see `shade_basis_soa`."""
    return _on_chunk(
        shade_basis_soa, material, lights, light_model, chunk, spot_smoothing, channels=channels
    )


def _on_chunk(kernel, material, lights, light_model, chunk: Chunk, spot_smoothing, **options):
    moved = _moved(lights, chunk)
    if chunk.geometry is not None and kernel is shade_basis_soa:
        options["geometry"] = [
            g.arrays if g is not None and g.serves(li) else None
            for g, li in zip(chunk.geometry, moved, strict=True)
        ]
    return kernel(
        chunk.positions,
        chunk.normals,
        material,
        moved,
        light_model,
        orthographic=chunk.orthographic,
        spot_smoothing=spot_smoothing,
        eye=chunk.eye,
        **options,
    )


def blend(chunk: Chunk, channels):
    """The chunk's pixel colours, three (K,) channels, from its points' (`shade_points`):
    in vertex mode each pixel blends its triangle's corners, three weighted gathers a
    channel (the interpolation, linear in the vertex colours)."""
    if chunk.corners is None:
        return tuple(channels)
    (i0, i1, i2), (w0, w1, w2) = chunk.corners, chunk.weights
    return tuple(w0 * _take(c, i0) + w1 * _take(c, i1) + w2 * _take(c, i2) for c in channels)


def _shade_chunk(material, lights, light_model, chunk: Chunk, spot_smoothing):
    """The chunk's pixel colours as three (K,) channels."""
    return blend(chunk, shade_points(material, lights, light_model, chunk, spot_smoothing))


def shade_frames_soa(
    material: Material,
    lights: Sequence[Light],
    light_model: LightModel,
    frames: Frames,
    spot_smoothing=None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Colours of every view's (kept) covered pixels as channels (r, g, b), each (K,) over
    all views in order (view by view, each view's pixels in its G-buffer's order);
    `lights` in world space.  `frames.counts` cuts them into views."""
    colours = [
        _shade_chunk(material, lights, light_model, c, spot_smoothing) for c in frames.chunks
    ]
    if len(colours) == 1:
        return colours[0]
    return tuple(jnp.concatenate(c) for c in zip(*colours))


def shade_frames(
    material: Material,
    lights: Sequence[Light],
    light_model: LightModel,
    frames: Frames,
    spot_smoothing=None,
) -> list[jax.Array]:
    """Colours of each view's (kept) covered pixels, (K_i, 3); `lights` in world space."""
    flat = _interleave(shade_frames_soa(material, lights, light_model, frames, spot_smoothing))
    return jnp.split(flat, np.cumsum(frames.counts)[:-1].tolist())


def render(scene, *, mode: str | None = None, dtype=jnp.float32, gbufs=None, frames=None):
    """One float image (H, W, 3) per view of `scene`, with the scene's parameters.

    Background pixels are 0.  `mode` overrides the scene's shading; pass `gbufs` (from
    `gbuffers`) or `frames` (from `prepare`) to reuse the geometry of an earlier call.
    """
    gbufs = gbuffers(scene) if gbufs is None else gbufs
    frames = prepare(scene, mode, dtype, gbufs) if frames is None else frames
    colours = _colours(scene.material, tuple(scene.lights), scene.light_model, frames)
    return [gb.scatter(np.asarray(c)) for gb, c in zip(gbufs, colours)]


@filter_jit
def _colours(material, lights, light_model, frames):
    # The records are arguments (traced: the general path), so that rendering a scene
    # again, or another scene of the same shapes, reuses the compiled function.
    return shade_frames(material, lights, light_model, frames)
