"""Rendering: analytic images, vertex/fragment consistency, and real OpenGL (Mesa)."""

from types import SimpleNamespace

import mesa_gl
import numpy as np
import pytest
import scipy.ndimage
import trimesh

from invlight import Light, LightModel, Material
from invlight._camera import look_at, orthographic, perspective
from invlight._render import gbuffers, prepare, render

BLACK = (0.0, 0.0, 0.0)


def make_scene(mesh, views, material, lights, light_model=LightModel(), shading="fragment"):
    """A minimal stand-in for a loaded Scene: what rendering reads."""
    return SimpleNamespace(
        mesh=mesh,
        vertex_normals=np.asarray(mesh.vertex_normals),
        material=material,
        lights=tuple(lights),
        light_model=light_model,
        shading=shading,
        views=tuple(
            SimpleNamespace(view=v, projection=p, width=w, height=h) for v, p, w, h in views
        ),
    )


def sphere_views(n=3, size=64):
    eyes = [(0.0, 0.0, 3.0), (2.5, 1.0, 1.0), (-1.0, 2.0, -2.0)][:n]
    return [(look_at(e, (0, 0, 0)), perspective(40.0, 1.0, 0.5, 10.0), size, size) for e in eyes]


def test_sphere_under_a_directional_light_matches_analytic_shading():
    # Diffuse + ambient on a unit sphere: colour = a_cm a_cs + max(n.L, 0) d_cm d_cl with
    # n the exact sphere normal where the pixel's ray meets the exact sphere.
    mesh = trimesh.creation.icosphere(subdivisions=6)
    L = np.array([1.0, 2.0, 2.0]) / 3.0
    material = Material(ambient=(0.2, 0.3, 0.4), diffuse=(0.6, 0.5, 0.4))
    model = LightModel(ambient=(0.5, 0.5, 0.5))
    views = sphere_views(3, 96)
    scene = make_scene(mesh, views, material, [Light(position=(*L, 0.0), specular=BLACK)], model)
    images = render(scene, dtype=np.float64)
    for (view, proj, w, h), image, gb in zip(views, images, gbuffers(scene)):
        # Exact ray-sphere hits through the same pixel centres.
        from invlight._camera import pixel_rays

        o, d = pixel_rays(view, proj, w, h)
        b = np.einsum("ij,ij->i", o, d)
        disc = b * b - (np.einsum("ij,ij->i", o, o) - 1)
        hit = disc > 0.05  # away from the silhouette, where the mesh and sphere differ
        t = -b - np.sqrt(np.where(hit, disc, 0))
        n = o + t[:, None] * d
        expected = 0.1 * np.array([2, 3, 4.0]) / 2 + np.maximum(n @ L, 0)[:, None] * [0.6, 0.5, 0.4]
        mask = gb.mask.reshape(-1)
        sel = hit & mask
        got = image.reshape(-1, 3)[sel]
        # An icosphere of 82k faces is round to ~1e-4 in its normals.
        np.testing.assert_allclose(got, expected[sel], atol=2e-3)
        assert np.all(image.reshape(-1, 3)[~mask] == 0)
        assert sel.sum() > 0.5 * hit.sum()


def test_vertex_mode_converges_to_fragment_mode_as_the_mesh_is_refined():
    light = Light(
        position=(1.0, 1.5, 2.0, 1.0),
        attenuation=(1.0, 0.1, 0.02),
        spot_direction=(-1.0, -1.5, -2.0),
        spot_cutoff=40.0,
        spot_exponent=4.0,
    )
    material = Material(specular=(0.5, 0.5, 0.5), shininess=20.0)
    errors = []
    for level in (2, 3, 4, 5):
        mesh = trimesh.creation.icosphere(subdivisions=level)
        scene = make_scene(mesh, sphere_views(1, 64), material, [light])
        gb = gbuffers(scene)
        frag = render(scene, mode="fragment", dtype=np.float64, gbufs=gb)[0]
        vert = render(scene, mode="vertex", dtype=np.float64, gbufs=gb)[0]
        errors.append(np.abs(frag - vert)[gb[0].mask].mean())
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < errors[0] / 8, errors  # error falls ~4x per subdivision


def test_each_view_moves_the_lights_to_its_eye_space():
    # A world-fixed light: the same surface point is equally lit from every view.
    mesh = trimesh.creation.icosphere(subdivisions=4)
    light = Light(position=(0.0, 3.0, 0.0, 1.0), specular=BLACK)
    scene = make_scene(
        mesh, sphere_views(3, 64), Material(ambient=BLACK), [light], LightModel(ambient=BLACK)
    )
    gbs = gbuffers(scene)
    frames = prepare(scene, "fragment", np.float64, gbs)
    images = render(scene, dtype=np.float64, gbufs=gbs, frames=frames)
    for gb, image in zip(gbs, images):
        P = gb.position_world
        n = gb.normal_world
        v = np.array([0.0, 3.0, 0.0]) - P
        expected = np.maximum(np.sum(n * v, 1) / np.linalg.norm(v, axis=1), 0) * 0.8
        np.testing.assert_allclose(image.reshape(-1, 3)[gb.pixel][:, 0], expected, atol=1e-9)


# --- against real OpenGL -----------------------------------------------------------------

needs_mesa = pytest.mark.skipif(not mesa_gl.available()[0], reason=mesa_gl.available()[1])

MESA_CASES = {
    "spot and point, local viewer": (
        [
            Light(
                position=(1.5, 2.0, 2.5, 1.0),
                spot_direction=(-1.5, -2.0, -2.5),
                spot_cutoff=25.0,
                spot_exponent=6.0,
                attenuation=(0.6, 0.15, 0.05),
                diffuse=(1.0, 0.9, 0.7),
            ),
            Light(
                position=(-2.0, 0.5, 1.0, 1.0),
                diffuse=(0.2, 0.3, 0.8),
                specular=(0.4, 0.4, 0.9),
                attenuation=(1.0, 0.0, 0.1),
                ambient=(0.05, 0, 0),
            ),
        ],
        LightModel(ambient=(0.1, 0.1, 0.1), local_viewer=True),
    ),
    "three lights, infinite viewer": (
        [
            Light(position=(0.0, 1.0, 1.0, 0.0), diffuse=(0.5, 0.5, 0.5)),
            Light(
                position=(2.0, -1.0, 2.0, 1.0), diffuse=(0.8, 0.2, 0.2), attenuation=(0.5, 0.2, 0.0)
            ),
            Light(
                position=(0.0, 3.0, 0.0, 1.0),
                spot_direction=(0.0, -1.0, 0.0),
                spot_cutoff=60.0,
                spot_exponent=0.0,
                diffuse=(0.2, 0.8, 0.2),
            ),
        ],
        LightModel(),
    ),
}


@needs_mesa
@pytest.mark.parametrize("case", sorted(MESA_CASES))
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_vertex_mode_matches_mesa(case, projection):
    lights, model = MESA_CASES[case]
    mesh = trimesh.creation.icosphere(subdivisions=3)
    torus = trimesh.creation.torus(1.3, 0.3, major_sections=48, minor_sections=16)
    mesh = trimesh.util.concatenate([mesh, torus])
    proj = (
        perspective(45.0, 4 / 3, 0.5, 12.0)
        if projection == "perspective"
        else orthographic(-2.4, 2.4, -1.8, 1.8, 0.5, 12.0)
    )
    views = [(look_at(e, (0, 0, 0)), proj, 160, 120) for e in [(0.0, 1.0, 4.0), (3.0, 2.0, -2.0)]]
    material = Material(
        emission=(0.02, 0.0, 0.03),
        ambient=(0.3, 0.3, 0.3),
        diffuse=(0.7, 0.6, 0.5),
        specular=(0.6, 0.6, 0.6),
        shininess=24.0,
    )
    scene = make_scene(mesh, views, material, lights, model, shading="vertex")
    gbs = gbuffers(scene)
    ours = render(scene, gbufs=gbs)
    for (view, p, w, h), image, gb in zip(views, ours, gbs):
        gl = mesa_gl.render(
            mesh.vertices, scene.vertex_normals, mesh.faces, view, p, w, h, material, lights, model
        )
        interior = scipy.ndimage.binary_erosion(gb.mask, iterations=2)
        assert interior.sum() > 2000
        diff = np.abs(image - gl)[interior]
        assert np.percentile(diff, 99) <= 4e-3 and diff.mean() <= 1e-3, (
            np.percentile(diff, 99),
            diff.mean(),
        )
        # 8-bit output: within one step on >= 99% of interior pixels.
        steps = np.abs(np.round(image * 255) - np.round(gl * 255))[interior]
        assert np.mean(np.all(steps <= 1, axis=1)) >= 0.99
