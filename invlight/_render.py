"""Rendering: the lighting equation evaluated over each view's covered pixels.

Geometry is fixed, so everything about it is computed once per view (`prepare`) and kept
as constants; only shading runs per evaluation, on the compact set of covered pixels
(fragment mode) or of the vertices their triangles use (vertex mode).

- fragment: the equation per pixel, at the interpolated eye-space point, with the
  interpolated, renormalised normal.
- vertex: the equation per mesh vertex (normals normalised, as with GL_NORMALIZE),
  clamped per vertex when the light model clamps, then interpolated across each triangle
  with perspective-correct barycentrics: what fixed-function GL does.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._camera import is_orthographic
from ._gbuffer import GBuffer, gbuffer
from ._records import Light, LightModel, Material, is_concrete
from ._shade import shade

__all__ = ["ViewData", "gbuffers", "light_to_eye", "prepare", "render", "shade_view"]

MODES = ("fragment", "vertex")


class ViewData(eqx.Module):
    """The constant, compact inputs of shading one view.

    fragment: `positions`/`normals` are the K covered pixels' eye-space points.
    vertex: they are the M vertices used by the covered triangles, and each covered
    pixel blends the colours of `corners` (K, 3) with `weights` (K, 3).
    """

    positions: jax.Array
    normals: jax.Array
    # The view matrix is static (a hashable tuple), so that under jit the lights moved by
    # it stay concrete and `shade` can still leave out what they do not use.
    view: tuple[tuple[float, ...], ...] = eqx.field(static=True)
    corners: jax.Array | None = None
    weights: jax.Array | None = None
    orthographic: bool = eqx.field(default=False, static=True)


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
    return eqx.tree_at(lambda li: (li.position, li.spot_direction), light, moved)


def gbuffers(scene) -> list[GBuffer]:
    """One G-buffer per view of `scene` (ray casting; the expensive, once-only part)."""
    return [
        gbuffer(scene.mesh, v.view, v.projection, v.width, v.height, scene.vertex_normals)
        for v in scene.views
    ]


def _static(m) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(x) for x in row) for row in np.asarray(m))


def _unit_rows(v):
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(n > 0, n, 1)


def _view_data(scene, view, gb: GBuffer, mode: str, dtype) -> ViewData:
    ortho = is_orthographic(view.projection)
    if mode == "fragment":
        return ViewData(
            jnp.asarray(gb.position_eye, dtype),
            jnp.asarray(gb.normal_eye, dtype),
            _static(view.view),
            orthographic=ortho,
        )
    faces = np.asarray(scene.mesh.faces)[gb.triangle]
    used, corners = np.unique(faces, return_inverse=True)
    V = np.asarray(scene.mesh.vertices, np.float64)[used]
    M = np.asarray(view.view, np.float64)
    positions = V @ M[:3, :3].T + M[:3, 3]
    normals = _unit_rows(
        np.asarray(scene.vertex_normals, np.float64)[used] @ np.linalg.inv(M[:3, :3])
    )
    return ViewData(
        jnp.asarray(positions, dtype),
        jnp.asarray(normals, dtype),
        _static(M),
        corners=jnp.asarray(corners.reshape(-1, 3), jnp.int32),
        weights=jnp.asarray(gb.barycentric, dtype),
        orthographic=ortho,
    )


def prepare(scene, mode: str | None = None, dtype=jnp.float32, gbufs=None) -> list[ViewData]:
    """Per-view shading inputs for `scene` in `mode` (default: the scene's shading)."""
    mode = scene.shading if mode is None else mode
    if mode not in MODES:
        raise ValueError(f"`mode` must be one of {MODES}; got {mode!r}")
    gbufs = gbuffers(scene) if gbufs is None else gbufs
    return [_view_data(scene, v, gb, mode, dtype) for v, gb in zip(scene.views, gbufs)]


def shade_view(
    material: Material,
    lights: Sequence[Light],
    light_model: LightModel,
    data: ViewData,
    spot_smoothing=None,
):
    """Colours of one view's covered pixels, (K, 3); `lights` are in world space."""
    eye_lights = [light_to_eye(light, data.view) for light in lights]
    colours = shade(
        data.positions,
        data.normals,
        material,
        eye_lights,
        light_model,
        orthographic=data.orthographic,
        spot_smoothing=spot_smoothing,
    )
    if data.corners is None:
        return colours
    return jnp.einsum("kc,kcd->kd", data.weights, colours[data.corners])


def render(scene, *, mode: str | None = None, dtype=jnp.float32, gbufs=None, data=None):
    """One float image (H, W, 3) per view of `scene`, with the scene's parameters.

    Background pixels are 0.  `mode` overrides the scene's shading; pass `gbufs` (from
    `gbuffers`) or `data` (from `prepare`) to reuse the geometry of an earlier call.
    """
    gbufs = gbuffers(scene) if gbufs is None else gbufs
    data = prepare(scene, mode, dtype, gbufs) if data is None else data

    @jax.jit
    def colours(data):
        # The scene's parameters are closed over as constants: only what it uses is traced.
        return [shade_view(scene.material, scene.lights, scene.light_model, d) for d in data]

    return [gb.scatter(np.asarray(c)) for gb, c in zip(gbufs, colours(data))]
