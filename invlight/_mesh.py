"""The mesh as invlight keeps it: vertex and face arrays, and trimesh only where needed.

trimesh reads mesh files and casts rays (with embree); its import costs 1.0-1.6 s here,
so a Scene holds plain arrays and builds a trimesh.Trimesh only on first use: a fit whose
mesh and G-buffers come from the cache (`invlight._cache`) never imports it.  The
`invlight` command imports it without the soft dependencies invlight never calls
(`import_trimesh`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib.abc
import sys
import threading

import numpy as np

from ._errors import InvlightError
from ._imports import lean

__all__ = ["Mesh", "import_trimesh"]

# What trimesh's import loads and invlight's uses of trimesh (reading meshes, their
# normals, embree's ray casts) never call: its soft dependencies (each module imports them
# in a try and defers the ImportError to the functions that need them: convex hulls, k-d
# trees, graphs, voxels, curve fitting), scipy.sparse's graph and linear-algebra modules
# (trimesh.graph's, in the same try; they bring the scipy.linalg package), and
# charset_normalizer (an optional import of numpy.f2py, which scipy's array-API layer
# imports): ~0.7-1.0 s of a 1.0-1.6 s import.  scipy.sparse stays: trimesh computes vertex
# normals with it.
TRIMESH_UNUSED = (
    "charset_normalizer",
    "networkx",
    "scipy.cluster",
    "scipy.constants",
    "scipy.fft",
    "scipy.interpolate",
    "scipy.ndimage",
    "scipy.optimize",
    "scipy.sparse.csgraph",
    "scipy.sparse.linalg",
    "scipy.spatial",
    "scipy.special",
    "scipy.stats",
)


def import_trimesh():
    """The trimesh module; imported without `TRIMESH_UNUSED` after
    `invlight._imports.lean_imports` (when nothing has imported it yet; a library must
    not: the user's own trimesh calls may need them).  They import normally afterwards;
    only trimesh's functions that need them fail, with their ImportError."""
    if lean() and "trimesh" not in sys.modules:
        with _hidden(TRIMESH_UNUSED):
            import trimesh
    else:
        import trimesh
    return trimesh


class _Hide(importlib.abc.MetaPathFinder):
    """An import finder that makes `names` (and their submodules) fail to import, in the
    thread that installed it only."""

    def __init__(self, names):
        self.names, self.thread = tuple(names), threading.get_ident()

    def find_spec(self, name, path=None, target=None):
        hidden = any(name == n or name.startswith(n + ".") for n in self.names)
        if hidden and threading.get_ident() == self.thread:
            raise ModuleNotFoundError(f"{name} is hidden while trimesh imports", name=name)
        return None


@contextlib.contextmanager
def _hidden(names):
    finder = _Hide(names)
    sys.meta_path.insert(0, finder)
    try:
        yield
    finally:
        sys.meta_path.remove(finder)


@dataclasses.dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh: (V, 3) float64 `vertices`, (F, 3) int64 `faces` (read-only)."""

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self):
        vertices = np.array(self.vertices, dtype=np.float64)
        faces = np.array(self.faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise InvlightError(f"mesh: vertices must be (V, 3); got shape {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise InvlightError(f"mesh: faces must be (F, 3) triangles; got shape {faces.shape}")
        for name, a in (("vertices", vertices), ("faces", faces)):
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @classmethod
    def of(cls, mesh) -> Mesh:
        """`mesh` as a Mesh: itself, or the arrays of anything with `vertices` and `faces`
        (a trimesh.Trimesh)."""
        return mesh if isinstance(mesh, cls) else cls(mesh.vertices, mesh.faces)

    @functools.cached_property
    def trimesh(self):
        """The same mesh as a trimesh.Trimesh (built once: its ray caster is kept with it)."""
        return import_trimesh().Trimesh(self.vertices, self.faces, process=False)
