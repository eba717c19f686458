"""The G-buffer: what each pixel of a view sees of the mesh, computed once per view.

One ray per pixel centre, nearest hit only, clipped to the near and far planes as GL clips
fragments. Geometry is fixed during a fit, so this is plain NumPy and is never differentiated;
only the shading that consumes it runs inside the optimiser.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from invlight._camera import check_matrix, pixel_segments
from invlight._errors import InvlightError
from invlight._mesh import Mesh


@dataclass(frozen=True, eq=False)
class GBuffer:
    """The covered pixels of one view, stored compactly (K of the H*W pixels).

    ``pixel`` holds flat indices i*W + j, sorted ascending; every other array is aligned
    with it. ``barycentric`` are the weights of the face's three vertices for the 3-D hit
    point, so interpolating vertex attributes with them is perspective-correct.
    """

    width: int
    height: int
    pixel: np.ndarray  # (K,) int64
    triangle: np.ndarray  # (K,) int64 face ids
    barycentric: np.ndarray  # (K, 3) float64
    position_world: np.ndarray  # (K, 3)
    position_eye: np.ndarray  # (K, 3)
    normal_world: np.ndarray  # (K, 3) unit
    normal_eye: np.ndarray  # (K, 3) unit

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: True where a surface covers the pixel."""
        m = np.zeros(self.height * self.width, dtype=bool)
        m[self.pixel] = True
        return m.reshape(self.height, self.width)

    def scatter(self, values) -> np.ndarray:
        """Place per-covered-pixel ``values`` (K, ...) into an (H, W, ...) image, zero elsewhere."""
        values = np.asarray(values)
        if values.shape[:1] != self.pixel.shape:
            raise ValueError(
                f"scatter: expected {self.pixel.shape[0]} rows, got shape {values.shape}"
            )
        out = np.zeros((self.height * self.width, *values.shape[1:]), dtype=values.dtype)
        out[self.pixel] = values
        return out.reshape(self.height, self.width, *values.shape[1:])


def _intersector(mesh):
    """The ray caster of a trimesh.Trimesh: embree's, kept on the mesh (`mesh.ray`), so that
    every view of one mesh reuses its BVH."""
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    except ImportError:  # embreex missing: trimesh's own backend, far slower, same answers
        from trimesh.ray.ray_triangle import RayMeshIntersector
    ray = mesh.ray
    return ray if isinstance(ray, RayMeshIntersector) else RayMeshIntersector(mesh)


# Small-array helpers. On (K, 3) arrays, np.linalg.norm, fancy indexing and BLAS matmul
# against a 3x3 are each several times slower than these (BLAS threads thrash on 2 cores).
def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _norm(a: np.ndarray) -> np.ndarray:
    return np.sqrt(_dot(a, a))


def _take(a: np.ndarray, index: np.ndarray) -> np.ndarray:
    return np.take(a, index, axis=0)


def _times_transpose(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """x @ m.T for (K, 3) x and (3, 3) m."""
    return np.einsum("kc,dc->kd", x, m)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross is several times slower than this on (N, 3) arrays.
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _ray_triangle(origins, directions, v0, v1, v2):
    """Möller–Trumbore in float64 for rays already known to hit these triangles.

    Embree intersects in float32 (on a copy of the mesh that trimesh shifts and scales to a
    100-unit box), so its hits are good to ~1e-7 of the scene size; the face id it gives is
    what we keep, and the hit itself is recomputed here. Returns (valid, t, barycentric).
    """
    e1, e2 = v1 - v0, v2 - v0
    p = _cross(directions, e2)
    det = _dot(e1, p)
    # det == 0: the ray lies in the triangle's plane, a grazing hit float32 let through.
    valid = det != 0.0
    inv = 1.0 / np.where(valid, det, 1.0)
    s = origins - v0
    q = _cross(s, e1)
    u = _dot(s, p) * inv
    v = _dot(directions, q) * inv
    t = _dot(e2, q) * inv
    return valid, t, np.stack([1.0 - u - v, u, v], axis=1)


def _unit_rows(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = _norm(v)[:, None]
    ok = n > 0.0
    # Vertex normals can cancel (a crease whose normals oppose); the face normal stands in.
    return np.where(ok, v / np.where(ok, n, 1.0), fallback)


def _empty(width: int, height: int) -> GBuffer:
    i, f = np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    return GBuffer(width, height, i, i.copy(), f, f.copy(), f.copy(), f.copy(), f.copy())


def gbuffer(mesh, view, projection, width: int, height: int, vertex_normals=None) -> GBuffer:
    """Ray-cast one view of ``mesh`` (a Mesh or a trimesh.Trimesh): what each pixel centre
    sees, nearest hit only.

    ``view`` (world to eye) and ``projection`` (GL clip matrix) follow docs/scene-format.md. Hits in
    front of the near plane or beyond the far plane are dropped, as GL clips them. Normals
    are the mesh's vertex normals (or ``vertex_normals``, (V, 3)) interpolated and
    renormalised; eye-space normals use the inverse transpose of the view's 3x3, as GL does.
    """
    if isinstance(mesh, Mesh):
        mesh = mesh.trimesh
    elif type(mesh).__name__ != "Trimesh":  # (not importing trimesh to ask isinstance)
        raise InvlightError(f"mesh: expected a Mesh or trimesh.Trimesh, got {type(mesh).__name__}")
    view = check_matrix(view, "view")
    if not np.array_equal(view[3], [0.0, 0.0, 0.0, 1.0]):
        # GL lights in eye space assume an affine modelview; a projective one has no meaning.
        raise InvlightError("view: bottom row must be (0, 0, 0, 1)")
    if vertex_normals is None:
        normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    else:
        normals = np.asarray(vertex_normals, dtype=np.float64)
        if normals.shape != mesh.vertices.shape or not np.isfinite(normals).all():
            raise InvlightError(
                f"vertex_normals: expected {mesh.vertices.shape} finite values, "
                f"got shape {normals.shape}"
            )
    near, far = pixel_segments(view, projection, width, height)
    width, height = int(width), int(height)
    if len(mesh.faces) == 0:
        return _empty(width, height)

    # Rays start on the near plane, so surfaces GL would clip there never occlude.
    seg = far - near
    length = _norm(seg)
    directions = seg / length[:, None]
    # return_locations=False: the locations would be recomputed exactly below anyway.
    tri, ray = _intersector(mesh).intersects_id(
        near, directions, multiple_hits=False, return_locations=False
    )
    tri, ray = np.asarray(tri, dtype=np.int64), np.asarray(ray, dtype=np.int64)
    if len(ray) > 1 and not (np.diff(ray) > 0).all():
        order = np.argsort(ray, kind="stable")
        tri, ray = tri[order], ray[order]

    faces = _take(np.asarray(mesh.faces, dtype=np.int64), tri)
    corners = _take(np.asarray(mesh.vertices, dtype=np.float64), faces)  # (K, 3, 3)
    valid, t, bary = _ray_triangle(
        _take(near, ray), _take(directions, ray), corners[:, 0], corners[:, 1], corners[:, 2]
    )
    keep = valid & (t >= 0.0) & (t <= _take(length, ray))
    if not keep.all():
        tri, ray, faces, corners, bary = (a[keep] for a in (tri, ray, faces, corners, bary))

    # float32 hits on an edge can land a hair outside the face in float64: pull them onto it.
    outside = (bary < 0.0).any(axis=1)
    if outside.any():
        b = np.clip(bary[outside], 0.0, None)
        bary[outside] = b / b.sum(axis=1, keepdims=True)

    position_world = np.einsum("kv,kvc->kc", bary, corners)
    face_normals = _take(np.asarray(mesh.face_normals, dtype=np.float64), tri)
    normal_world = _unit_rows(np.einsum("kv,kvc->kc", bary, _take(normals, faces)), face_normals)
    linear = view[:3, :3]
    position_eye = _times_transpose(position_world, linear) + view[:3, 3]
    # n_eye = inv(L)^T n, GL's normal matrix; never zero, since L is invertible.
    normal_eye = _times_transpose(normal_world, np.linalg.inv(linear).T)
    normal_eye /= _norm(normal_eye)[:, None]

    arrays = (ray, tri, bary, position_world, position_eye, normal_world, normal_eye)
    for a in arrays:
        a.setflags(write=False)  # a G-buffer is computed once and shared; keep it immutable
    return GBuffer(width, height, *arrays)
