"""The mesh as invlight keeps it: vertex and face arrays, and trimesh only where needed.

trimesh reads mesh files and casts rays (with embree); its import costs ~0.6 s with
scipy's, so a Scene holds plain arrays and builds a trimesh.Trimesh only on first use: a
fit whose mesh and G-buffers come from the cache (`invlight._cache`) never imports it.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ._errors import InvlightError

__all__ = ["Mesh"]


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
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)
