"""Named synthetic scenes with known truth: what each one is for, and why it can be fitted.

Every preset builds its TRUE scene for a number of views and an image size.  Between them
they free every parameter of the lighting equation and use every kind of light
(directional, point, spot).  Two gauges of the equation decide what a preset may free:

- colour: a light's colour times the material's colour is all the images see, so a preset
  never frees the material's diffuse (specular, ambient) together with the same term of a
  light, unless another light or term with a fixed colour pins one of them;
- attenuation scale: (k0, k1, k2) -> c (k0, k1, k2) divides the whole light by c, exactly
  as dividing its colours (or the material colours it multiplies) by c does.  Something
  unattenuated, or a fixed colour seen through the same attenuation, must pin it.

Each preset's `gauge` says what pins them; the `degenerate` preset deliberately leaves the
attenuation scale free, so that a fit must report it as not identifiable.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import trimesh

from invlight import Light, LightModel, Material, Scene, View, orbit, orthographic, perspective

__all__ = ["PRESETS", "Preset", "describe_presets"]

BLACK = (0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named synthetic scene.

    `build(views, width, height)` returns the true Scene (its views' image names are
    placeholders that `make` replaces).  `purpose` says what the preset tests and `gauge`
    what pins the scale and colour gauges of its free parameters.
    """

    name: str
    purpose: str
    gauge: str
    build: Callable[[int, int, int], Scene]
    views: int = 8
    size: tuple[int, int] = (96, 96)
    format: str = "exr"

    @property
    def description(self) -> str:
        return f"{self.purpose} Gauge: {self.gauge}"


# --- meshes: each part with its exact vertex normals ------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Part:
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray


def _sphere(centre, radius: float, subdivisions: int = 4) -> _Part:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    unit = np.asarray(m.vertices, np.float64)
    unit = unit / np.linalg.norm(unit, axis=1, keepdims=True)
    return _Part(radius * unit + np.asarray(centre, np.float64), np.asarray(m.faces), unit)


def _ground(half: float, n: int, y: float = 0.0) -> _Part:
    """A square at height y, n x n quads facing +y: vertices enough for vertex shading."""
    t = np.linspace(-half, half, n + 1)
    x, z = np.meshgrid(t, t, indexing="ij")
    vertices = np.stack([x.ravel(), np.full(x.size, y), z.ravel()], axis=1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    a, b, c, d = i, i + 1, i + n + 1, i + n + 2  # (x, z), (x, z+1), (x+1, z), (x+1, z+1)
    # Counter-clockwise seen from above (+y).
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([b, d, c], -1)]).reshape(-1, 3)
    normals = np.broadcast_to(np.array([0.0, 1.0, 0.0]), vertices.shape)
    return _Part(vertices, faces, np.array(normals))


def _trimesh_part(mesh: trimesh.Trimesh, offset=(0.0, 0.0, 0.0)) -> _Part:
    """A trimesh solid with its area-weighted vertex normals, moved by `offset`."""
    normals = np.asarray(mesh.vertex_normals, np.float64)
    vertices = np.asarray(mesh.vertices, np.float64) + np.asarray(offset, np.float64)
    return _Part(vertices, np.asarray(mesh.faces), normals)


def _box(extents, centre) -> _Part:
    """A box with flat faces: each face has its own three vertices and the face's normal."""
    m = trimesh.creation.box(extents=extents)
    corners = np.asarray(m.vertices, np.float64)[np.asarray(m.faces)].reshape(-1, 3)
    faces = np.arange(len(corners)).reshape(-1, 3)
    normals = np.repeat(np.asarray(m.face_normals, np.float64), 3, axis=0)
    return _Part(corners + np.asarray(centre, np.float64), faces, normals)


def _combine(*parts: _Part) -> tuple[trimesh.Trimesh, np.ndarray]:
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    normals = np.concatenate([p.normals for p in parts])
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return mesh, normals / np.linalg.norm(normals, axis=1, keepdims=True)


# --- cameras ---------------------------------------------------------------------------------


def _perspective_views(n, width, height, target, radius, elevation, fovy, start=20.0):
    proj = perspective(fovy, width / height, 0.1 * radius, 4.0 * radius)
    return tuple(
        View("images/0.exr", width, height, v, proj)
        for v in orbit(n, target, radius, elevation, start)
    )


def _scene(mesh_normals, material, lights, model, views, shading, free) -> Scene:
    mesh, normals = mesh_normals
    return Scene(mesh, normals, material, tuple(lights), model, views, shading, tuple(free))


# --- the presets ------------------------------------------------------------------------------


def _spot_sphere(n, width, height) -> Scene:
    mesh = _combine(_ground(4.0, 48), _sphere((0.0, 0.8, 0.0), 0.8))
    # A spotlight 2.2 above the ground, tilted ~25 degrees from vertical: its cone meets
    # the ground in an ellipse whose edge the cameras see, at distances from the light of
    # 1.6 (top of the sphere) to ~4 (far end of the ellipse).
    position = np.array([1.2, 2.2, 0.9])
    aim = np.array([-0.3, 0.0, -0.2])
    light = Light(
        position=(*position, 1.0),
        ambient=(0.4, 0.4, 0.4),
        diffuse=(1.0, 0.95, 0.85),
        specular=(1.0, 1.0, 1.0),
        spot_direction=aim - position,
        spot_exponent=6.0,
        spot_cutoff=40.0,
        attenuation=(0.5, 0.2, 0.08),
    )
    material = Material(
        ambient=(0.35, 0.3, 0.25),
        diffuse=(0.7, 0.5, 0.3),
        specular=(0.6, 0.6, 0.6),
        shininess=24.0,
    )
    model = LightModel(ambient=(0.2, 0.2, 0.25), local_viewer=True, clamp=False)
    views = _perspective_views(n, width, height, (0.0, 0.3, 0.0), 8.0, 40.0, 45.0)
    free = (
        "material.ambient",
        "material.diffuse",
        "material.specular",
        "material.shininess",
        "lights.0.attenuation",
        "lights.0.spot_cutoff",
        "lights.0.spot_exponent",
    )
    return _scene(mesh, material, [light], model, views, "fragment", free)


def _torus_points(n, width, height) -> Scene:
    # A torus stood up at 30 degrees: its inner surfaces face each other (non-convex).
    tilt = trimesh.transformations.rotation_matrix(np.radians(60.0), [1.0, 0.0, 0.0])
    torus = trimesh.creation.torus(1.0, 0.42, major_sections=72, minor_sections=36, transform=tilt)
    mesh = _combine(_trimesh_part(torus))
    lights = [
        # Red, fixed falloff: its colours are the free ones.
        Light(
            position=(2.2, 1.2, 1.0, 1.0),
            ambient=(0.3, 0.15, 0.12),
            diffuse=(0.9, 0.35, 0.25),
            specular=(0.8, 0.5, 0.4),
            attenuation=(0.6, 0.3, 0.1),
        ),
        # Green, mostly linear falloff, fixed colours: its attenuation is free.
        Light(
            position=(-1.3, 0.9, 0.9, 1.0),
            diffuse=(0.25, 0.9, 0.35),
            specular=(0.5, 0.8, 0.5),
            attenuation=(0.3, 0.5, 0.1),
        ),
        # Blue, mostly quadratic falloff, fixed colours: its attenuation is free.
        Light(
            position=(0.3, -1.2, -1.3, 1.0),
            diffuse=(0.3, 0.4, 1.0),
            specular=(0.4, 0.5, 0.9),
            attenuation=(0.3, 0.25, 0.3),
        ),
    ]
    material = Material(
        ambient=(0.4, 0.4, 0.4),
        diffuse=(0.75, 0.75, 0.75),
        specular=(0.5, 0.5, 0.5),
        shininess=18.0,
    )
    model = LightModel(ambient=(0.08, 0.1, 0.12), local_viewer=True, clamp=False)
    views = _perspective_views(n, width, height, (0.0, 0.0, 0.0), 4.2, 25.0, 42.0)
    free = (
        "material.shininess",
        "lights.0.ambient",
        "lights.0.diffuse",
        "lights.0.specular",
        "lights.1.attenuation",
        "lights.2.attenuation",
        "light_model.ambient",
    )
    return _scene(mesh, material, lights, model, views, "fragment", free)


def _directional_emissive(n, width, height) -> Scene:
    capsule = trimesh.creation.capsule(height=1.6, radius=0.6, count=[48, 48])
    lying = trimesh.transformations.rotation_matrix(np.radians(90.0), [0.0, 0.0, 1.0])
    capsule.apply_transform(lying)
    mesh = _combine(_trimesh_part(capsule), _sphere((0.0, 1.05, 0.0), 0.45, 3))
    lights = [
        Light(position=(0.8, 1.5, 0.9, 0.0), diffuse=(0.85, 0.8, 0.7), specular=(0.9, 0.9, 0.8)),
        # A fixed, dim fill light from below keeps the far side off pure emission.
        Light(position=(-0.6, -1.0, -0.5, 0.0), diffuse=(0.15, 0.2, 0.3), specular=BLACK),
    ]
    material = Material(
        emission=(0.12, 0.05, 0.08),
        ambient=(0.3, 0.3, 0.3),
        diffuse=(0.55, 0.6, 0.7),
        specular=(0.7, 0.7, 0.7),
        shininess=40.0,
    )
    model = LightModel(ambient=(0.1, 0.1, 0.1), local_viewer=False, clamp=False)
    views = _perspective_views(n, width, height, (0.0, 0.25, 0.0), 3.6, 20.0, 40.0)
    free = ("material.emission", "material.shininess", "lights.0.diffuse", "lights.0.specular")
    return _scene(mesh, material, lights, model, views, "fragment", free)


def _extremes(n, width, height) -> Scene:
    mesh = _combine(_ground(4.0, 48), _sphere((0.0, 0.8, 0.0), 0.8))
    # Cutoff 85 degrees with exponent 0: a flat cone pointed almost horizontally, whose
    # edge is a line across the ground just behind the light.
    position = np.array([0.3, 1.4, 2.2])
    light = Light(
        position=(*position, 1.0),
        diffuse=(1.1, 1.05, 1.0),
        specular=(2.0, 2.0, 2.0),
        spot_direction=(0.0, -0.35, -1.0),
        spot_exponent=0.0,
        spot_cutoff=85.0,
        attenuation=(1.0, 0.05, 0.02),
    )
    material = Material(
        ambient=(0.2, 0.2, 0.2),
        diffuse=(0.45, 0.4, 0.35),
        specular=(0.8, 0.8, 0.8),
        shininess=128.0,
    )
    model = LightModel(ambient=(0.15, 0.15, 0.15), local_viewer=True, clamp=True)
    views = _perspective_views(n, width, height, (0.0, 0.3, 0.5), 7.0, 35.0, 50.0, start=0.0)
    free = ("material.diffuse", "material.specular", "material.shininess", "lights.0.spot_cutoff")
    return _scene(mesh, material, [light], model, views, "fragment", free)


def _orthographic(n, width, height) -> Scene:
    mesh = _combine(
        _ground(3.0, 24), _sphere((0.7, 0.6, 0.2), 0.6), _box((0.9, 0.9, 0.9), (-0.8, 0.45, -0.4))
    )
    light = Light(
        position=(1.5, 2.5, 1.5, 1.0),
        diffuse=(0.9, 0.85, 0.7),
        specular=(1.0, 1.0, 1.0),
        attenuation=(0.4, 0.3, 0.1),
    )
    material = Material(
        ambient=(0.3, 0.3, 0.3), diffuse=(0.6, 0.6, 0.65), specular=(0.5, 0.45, 0.4), shininess=32.0
    )
    model = LightModel(
        ambient=(0.1, 0.1, 0.1), local_viewer=True, clamp=False, orthographic_unattenuated=True
    )
    target, radius, aspect = np.array([0.0, 0.4, 0.0]), 6.0, width / height
    persp = perspective(40.0, aspect, 0.5, 30.0)
    half = 2.4
    ortho = orthographic(-half * aspect, half * aspect, -half, half, 0.5, 30.0)
    # Alternate orthographic and perspective cameras around the scene.
    views = tuple(
        View("images/0.exr", width, height, v, ortho if k % 2 == 0 else persp)
        for k, v in enumerate(orbit(n, target, radius, 35.0, 15.0))
    )
    free = ("material.specular", "material.shininess", "lights.0.diffuse", "lights.0.attenuation")
    return _scene(mesh, material, [light], model, views, "fragment", free)


def _degenerate(n, width, height) -> Scene:
    mesh = _combine(_ground(3.0, 24), _sphere((0.0, 0.7, 0.0), 0.7))
    light = Light(
        position=(1.2, 2.4, 1.6, 1.0),
        diffuse=(0.9, 0.8, 0.7),
        specular=(0.6, 0.6, 0.6),
        attenuation=(0.5, 0.25, 0.1),
    )
    # No ambient term anywhere and no emission: nothing unattenuated is seen.
    material = Material(
        ambient=BLACK, diffuse=(0.6, 0.6, 0.6), specular=(0.5, 0.5, 0.5), shininess=20.0
    )
    model = LightModel(ambient=BLACK, local_viewer=True, clamp=False)
    views = _perspective_views(n, width, height, (0.0, 0.3, 0.0), 6.0, 35.0, 45.0)
    free = ("material.shininess", "lights.0.diffuse", "lights.0.specular", "lights.0.attenuation")
    return _scene(mesh, material, [light], model, views, "fragment", free)


def _vertex_gl(n, width, height) -> Scene:
    mesh = _combine(_ground(3.0, 32), _sphere((0.0, 0.75, 0.0), 0.75, 4))
    lights = [
        Light(
            position=(1.0, 2.0, 1.4, 1.0),
            diffuse=(0.8, 0.75, 0.65),
            specular=(0.8, 0.8, 0.8),
            attenuation=(0.6, 0.25, 0.12),
        ),
        # A fixed, dim directional light: unattenuated, it pins the material colours.
        Light(position=(-1.0, 1.2, 0.6, 0.0), diffuse=(0.35, 0.35, 0.4), specular=(0.3, 0.3, 0.3)),
    ]
    material = Material(
        ambient=(0.3, 0.25, 0.2),
        diffuse=(0.55, 0.45, 0.35),
        specular=(0.45, 0.45, 0.45),
        shininess=12.0,
    )
    model = LightModel(ambient=(0.2, 0.2, 0.2), local_viewer=False, clamp=True)
    views = _perspective_views(n, width, height, (0.0, 0.3, 0.0), 6.5, 35.0, 45.0)
    free = (
        "material.ambient",
        "material.diffuse",
        "material.specular",
        "material.shininess",
        "lights.0.attenuation",
    )
    return _scene(mesh, material, lights, model, views, "vertex", free)


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "spot_sphere",
            "A sphere on a ground plane under one spotlight with light and global ambient "
            "(local viewer, HDR): material ambient, diffuse, specular and shininess, the "
            "attenuation k0, k1, k2 (distances 1.6 to 4), the cutoff (the cone's edge on the "
            "ground) and the exponent (the falloff inside it).",
            "light colours fixed; the light's ambient term (fixed colour, no n.L) fixes the "
            "attenuation scale and the unattenuated global ambient fixes material ambient.",
            _spot_sphere,
            views=6,
            size=(96, 96),
        ),
        Preset(
            "torus_points",
            "Three coloured point lights of different falloff around a tilted torus "
            "(non-convex): light 0's ambient, diffuse and specular colours, the attenuation "
            "of lights 1 and 2, global ambient and shininess.",
            "material colours fixed pin light 0's colours (its attenuation is fixed); the "
            "fixed colours of lights 1 and 2 pin their attenuation scale; global ambient is "
            "the only constant term left free.",
            _torus_points,
        ),
        Preset(
            "directional_emissive",
            "A directional key light and a fixed fill light on an emissive capsule and "
            "sphere, infinite viewer: emission, the key light's diffuse and specular colours, "
            "shininess.",
            "material colours fixed pin the light colours; directional lights are "
            "unattenuated; emission is the only free constant term (global ambient fixed).",
            _directional_emissive,
        ),
        Preset(
            "extremes",
            "Range ends: shininess 128, a flat cone (exponent 0, fixed) with cutoff 85 "
            "pointed almost horizontally, light colours above 1 and clamped (LDR) saturated "
            "highlights: material diffuse, specular and shininess, the cutoff.",
            "light colours and attenuation fixed; only material colours are free.",
            _extremes,
        ),
        Preset(
            "orthographic",
            "Alternating orthographic and perspective views of a sphere and a box on the "
            "ground under a point light, with the seed's rule that orthographic views are "
            "unattenuated: the light's diffuse colour and attenuation, material specular "
            "and shininess.",
            "orthographic views see the light unattenuated (seed rule), which pins its "
            "colour; perspective views then give the attenuation.  Under GL's rule this "
            "would be degenerate.  Material diffuse is fixed.",
            _orthographic,
        ),
        Preset(
            "degenerate",
            "Deliberately under-determined: a point light with no ambient or emission "
            "anywhere, its colours and attenuation free; only shininess is identifiable.  A "
            "fit must report the colours and k0, k1, k2 as not identifiable.",
            "none: (diffuse, specular, k) -> c (diffuse, specular, k) leaves every image "
            "unchanged.",
            _degenerate,
        ),
        Preset(
            "vertex_gl",
            "GL-faithful vertex shading (per-vertex colours, clamped, interpolated) of a "
            "sphere on a ground grid under a point light and a directional light: material "
            "ambient, diffuse, specular, shininess and the point light's attenuation.",
            "light colours fixed; the unattenuated directional light pins the material "
            "diffuse and specular, global ambient the material ambient, and these then pin "
            "the point light's attenuation scale.",
            _vertex_gl,
        ),
    )
}


def describe_presets() -> list[str]:
    """One line per preset: its name, then its description."""
    width = max(len(name) for name in PRESETS)
    return [f"{p.name:<{width}}  {p.description}" for p in PRESETS.values()]
