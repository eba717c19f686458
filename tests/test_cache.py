"""The cache beside JAX's compiled programs (`invlight._cache`): meshes as loaded and
G-buffers, kept by everything they are computed from, so that a repeat fit reads them
and never imports trimesh or scipy's image and spatial modules."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

import data_synth
import invlight
from invlight import InvlightError, Mesh


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("set")
    data_synth.make("spot_sphere", views=2, size=(32, 32), shading="vertex").write(out)
    return out


def _same_gbuffers(a, b):
    for x, y in zip(a, b, strict=True):
        for name in ("pixel", "triangle", "barycentric", "position_eye", "normal_world"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))


def test_a_mesh_holds_read_only_arrays():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    mesh = Mesh.of(sphere)
    np.testing.assert_array_equal(mesh.vertices, sphere.vertices)
    assert mesh.faces.dtype == np.int64 and Mesh.of(mesh) is mesh
    with pytest.raises(ValueError):
        mesh.vertices[0, 0] = 1.0
    assert mesh.trimesh is mesh.trimesh  # built once, with its ray caster
    np.testing.assert_array_equal(mesh.trimesh.faces, sphere.faces)
    with pytest.raises(InvlightError, match="faces must be"):
        Mesh(sphere.vertices, sphere.faces[:, :2])


def _entries(folder):
    """A `cached_arrays` folder's entries (one folder of .npy files each)."""
    return [e for e in folder.iterdir() if e.is_dir() and not e.name.startswith(".")]


def test_a_repeat_load_reads_the_cache(cache_on, folder):
    first = invlight.load_scene(folder / "scene.json")
    (entry,) = _entries(cache_on / "meshes")
    gbufs = invlight.gbuffers(first)
    assert len(_entries(cache_on / "gbuffers")) == 1
    again = invlight.load_scene(folder / "scene.json")
    np.testing.assert_array_equal(again.mesh.vertices, first.mesh.vertices)
    np.testing.assert_array_equal(again.vertex_normals, first.vertex_normals)
    _same_gbuffers(invlight.gbuffers(again), gbufs)
    assert len(_entries(cache_on / "gbuffers")) == 1
    # Another camera is another entry, not the stale one.
    view = again.views[0]
    moved = again.replace(views=(dataclasses.replace(view, width=30),))
    assert invlight.gbuffers(moved)[0].width == 30
    assert len(_entries(cache_on / "gbuffers")) == 2


def test_an_edited_mesh_file_is_read_anew(cache_on, tmp_path, folder):
    scene = invlight.load_scene(folder / "scene.json")
    here = tmp_path / "edited"
    moved = scene.replace(mesh=Mesh(scene.mesh.vertices * 1.5, scene.mesh.faces), root=here)
    invlight.save_scene(moved, here / "scene.json")
    loaded = invlight.load_scene(here / "scene.json")
    np.testing.assert_allclose(loaded.mesh.vertices, scene.mesh.vertices * 1.5)
    assert len(_entries(cache_on / "meshes")) == 2


def test_an_unreadable_entry_is_computed_anew(cache_on, folder, capfd):
    scene = invlight.load_scene(folder / "scene.json")
    gbufs = invlight.gbuffers(scene)
    (mesh,) = _entries(cache_on / "meshes")
    for array in mesh.glob("*.npy"):
        array.write_bytes(b"not an npy")
    (views,) = _entries(cache_on / "gbuffers")
    next(views.glob("*.npy")).unlink()  # an entry with an array missing
    again = invlight.load_scene(folder / "scene.json")
    _same_gbuffers(invlight.gbuffers(again), gbufs)
    err = capfd.readouterr().err
    assert err.count("warning:") == 2 and err.count("removed, computing anew") == 2
    invlight.gbuffers(again)
    assert "unreadable" not in capfd.readouterr().err  # rewritten


def test_an_entry_larger_than_the_folder_is_not_written(cache_on, folder, monkeypatch):
    monkeypatch.setattr(invlight._cache, "MAX_ARRAY_BYTES", 1000)
    scene = invlight.load_scene(folder / "scene.json")  # (its mesh: over 1000 bytes)
    invlight.gbuffers(scene)
    assert not list(cache_on.glob("*/*/names.txt"))


def test_without_the_cache_nothing_is_kept(folder, cache_off):
    invlight.gbuffers(invlight.load_scene(folder / "scene.json"))
    assert invlight.cache_folder("gbuffers") is None


def test_a_repeat_fit_imports_no_mesh_image_solver_or_tracing_library(tmp_path, folder):
    """Its mesh and G-buffers come from the cache, its metrics are NumPy, its programs
    are kept (its records are `invlight.pytree` records): no trimesh, scipy's image
    modules, optimistix, lineax, equinox or the scipy.linalg package."""
    env = {**os.environ, "INVLIGHT_CACHE_DIR": str(tmp_path / "cache")}
    fit = [sys.executable, "-X", "importtime", "-m", "invlight.cli", "fit", str(folder)]
    first = subprocess.run(
        fit + ["--out", str(tmp_path / "a.json")], env=env, capture_output=True, text=True
    )
    assert first.returncode == 0, first.stderr[-2000:]
    # The first run reads the mesh, casts the rays and traces the solver's step.
    for module in (" trimesh", " optimistix", " lineax", " equinox"):
        assert module in first.stderr
    again = subprocess.run(
        fit + ["--out", str(tmp_path / "b.json")], env=env, capture_output=True, text=True
    )
    assert again.returncode == 0, again.stderr[-2000:]
    imported = {
        line.rsplit("|", 1)[-1].strip() for line in again.stderr.splitlines() if "|" in line
    }
    libraries = ("trimesh", "scipy.spatial", "scipy.ndimage", "skimage", "optimistix", "lineax")
    # (jaxlib's LAPACK, which the kept step calls, from scipy.linalg's two Cython modules
    # alone: `invlight.initialize_lapack`)
    for module in libraries + ("equinox", "scipy.linalg", "numpy.f2py"):
        assert module not in imported
    a, b = (json.loads((tmp_path / f).read_text())["parameters"] for f in ("a.json", "b.json"))
    assert [p["value"] for p in a] == [p["value"] for p in b]
