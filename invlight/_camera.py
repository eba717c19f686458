"""Cameras: view and projection matrices in GL's conventions, and the rays through pixels.

Conventions (docs/scene-format.md): matrices are 4x4, row-major in mathematical order (a point is a
column vector, ``clip = projection @ view @ [x, y, z, 1]``); ``view`` maps world to eye space,
where the camera sits at the origin looking down -z; ``projection`` is a GL clip matrix. Image
row 0 is the top row, and pixel (i, j) has its centre at NDC
``x = 2(j + 0.5)/W - 1``, ``y = 1 - 2(i + 0.5)/H``.
"""

from __future__ import annotations

import numpy as np

from invlight._errors import InvlightError

# A matrix whose 2-norm condition number exceeds this has lost all but ~4 of float64's 16
# digits when inverted; we call it singular. The test is relative, so it does not depend on
# the scene's units.
_MAX_CONDITION = 1e12


def check_matrix(m, name: str) -> np.ndarray:
    """Return ``m`` as a float64 (4, 4) array, or raise InvlightError naming ``name``."""
    try:
        a = np.array(m, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvlightError(f"{name}: not a 4x4 matrix of numbers ({exc})") from None
    if a.shape != (4, 4):
        raise InvlightError(f"{name}: expected a 4x4 matrix, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InvlightError(f"{name}: matrix has non-finite entries")
    if np.linalg.cond(a) > _MAX_CONDITION:
        raise InvlightError(f"{name}: matrix is singular (or too ill-conditioned to invert)")
    return a


# How far the 3x3 part of a view matrix may be from a rotation, relative to its size: float64
# round-off of matrices written with a few digits is far below; a scale or shear is far above.
_ROTATION_TOLERANCE = 1e-6


def check_rotation(view, name: str) -> np.ndarray:
    """Return ``view`` (4, 4) when its 3x3 part is a rotation, or raise InvlightError naming
    ``name`` and what the part is instead: a reflection (negative determinant, e.g. a
    negated or axis-flipped matrix), a scale, or a shear.

    A world-to-eye matrix of a camera is a rotation and a translation.  GL accepts others
    (its modelview may scale), but for a camera they are almost always a convention mistake,
    and lighting in a scaled or sheared eye space is not the scene's lighting.
    """
    a = np.asarray(view, dtype=np.float64)
    r = a[:3, :3]
    scale = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))  # rms row length
    gram = r @ r.T
    det = float(np.linalg.det(r))
    if det < 0:
        raise InvlightError(
            f"{name}: the 3x3 part has a negative determinant ({det:.3g}): a reflection, not a "
            "rotation. Were axes flipped (OpenCV-style y down, z forward: flip rows 1 and 2), "
            "or the matrix negated?"
        )
    off = gram - np.diag(np.diag(gram))
    lengths = np.sqrt(np.diag(gram))
    if np.abs(off).max() > _ROTATION_TOLERANCE * max(scale * scale, 1e-300):
        raise InvlightError(
            f"{name}: the rows of the 3x3 part are not orthogonal (largest dot product "
            f"{np.abs(off).max():.3g}): a shear, not a rotation"
        )
    if np.abs(lengths - 1.0).max() > _ROTATION_TOLERANCE:
        raise InvlightError(
            f"{name}: the rows of the 3x3 part have lengths {np.round(lengths, 6).tolist()}, "
            "not 1: a scale, not a rotation (a view matrix is a rotation and a translation)"
        )
    return a


def _vec3(v, name: str) -> np.ndarray:
    a = np.array(v, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise InvlightError(f"{name}: expected 3 finite numbers, got {v!r}")
    return a


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    n = np.linalg.norm(v)
    if not n > 0.0:
        raise InvlightError(f"{name}: vector has zero length")
    return v / n


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """World-to-eye matrix of a camera at ``eye`` looking at ``target``, as gluLookAt builds."""
    eye, target, up = _vec3(eye, "eye"), _vec3(target, "target"), _vec3(up, "up")
    f = _unit(target - eye, "target - eye")
    s = np.cross(f, _unit(up, "up"))
    if np.linalg.norm(s) < 1e-9:
        raise InvlightError("up: parallel to the viewing direction")
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fovy_degrees: float, aspect: float, near: float, far: float) -> np.ndarray:
    """GL clip matrix of a symmetric frustum, as gluPerspective builds."""
    if not 0.0 < fovy_degrees < 180.0:
        raise InvlightError(f"fovy_degrees: must be in (0, 180), got {fovy_degrees}")
    if not (np.isfinite(aspect) and aspect > 0.0):
        raise InvlightError(f"aspect: must be positive, got {aspect}")
    if not (0.0 < near < far < np.inf):
        raise InvlightError(f"near, far: need 0 < near < far < inf, got {near}, {far}")
    f = 1.0 / np.tan(np.radians(fovy_degrees) / 2.0)
    return np.array(
        [
            [f / aspect, 0.0, 0.0, 0.0],
            [0.0, f, 0.0, 0.0],
            [0.0, 0.0, (far + near) / (near - far), 2.0 * far * near / (near - far)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )


def orthographic(
    left: float, right: float, bottom: float, top: float, near: float, far: float
) -> np.ndarray:
    """GL clip matrix of a box, as glOrtho builds (near may be negative, as in GL)."""
    vals = np.array([left, right, bottom, top, near, far], dtype=np.float64)
    if not np.isfinite(vals).all():
        raise InvlightError("orthographic: bounds must be finite")
    for lo, hi, what in (
        (left, right, "left, right"),
        (bottom, top, "bottom, top"),
        (near, far, "near, far"),
    ):
        if lo == hi:
            raise InvlightError(f"{what}: must differ, both are {lo}")
    rl, tb, fn = right - left, top - bottom, far - near
    return np.array(
        [
            [2.0 / rl, 0.0, 0.0, -(right + left) / rl],
            [0.0, 2.0 / tb, 0.0, -(top + bottom) / tb],
            [0.0, 0.0, -2.0 / fn, -(far + near) / fn],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def orbit(
    n: int,
    target,
    radius: float,
    elevation_degrees: float = 20.0,
    start_degrees: float = 0.0,
    up=(0.0, 1.0, 0.0),
) -> list[np.ndarray]:
    """``n`` view matrices evenly spaced in azimuth around ``target``, all looking at it.

    Azimuth 0 puts the camera on the side of ``target`` that +z points to (for the default
    ``up``, the default GL camera's side) and increases toward +x; elevation lifts the camera
    toward ``up``.
    """
    if int(n) != n or n < 1:
        raise InvlightError(f"n: must be a positive integer, got {n}")
    if not (np.isfinite(radius) and radius > 0.0):
        raise InvlightError(f"radius: must be positive, got {radius}")
    if not -90.0 < elevation_degrees < 90.0:
        # At +-90 the camera looks along up, where look_at has no defined roll.
        raise InvlightError(f"elevation_degrees: must be in (-90, 90), got {elevation_degrees}")
    target, up_hat = _vec3(target, "target"), _unit(_vec3(up, "up"), "up")
    # Azimuth-0 direction: +z made perpendicular to up (+x if up is along z).
    ref = np.array([0.0, 0.0, 1.0]) if abs(up_hat[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    b = ref - (ref @ up_hat) * up_hat
    b /= np.linalg.norm(b)
    a = np.cross(up_hat, b)
    el = np.radians(elevation_degrees)
    views = []
    for k in range(int(n)):
        az = np.radians(start_degrees) + 2.0 * np.pi * k / n
        d = np.cos(el) * (np.cos(az) * b + np.sin(az) * a) + np.sin(el) * up_hat
        views.append(look_at(target + radius * d, target, up_hat))
    return views


def is_orthographic(projection) -> bool:
    """True when the clip matrix is affine (no perspective divide): bottom row (0, 0, 0, 1)."""
    p = np.asarray(projection, dtype=np.float64)
    return bool(np.allclose(p[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=1e-12))


def _pixel_axes(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """NDC x of each column (W,) and y of each row (H,) at the pixel centres."""
    for v, what in ((width, "width"), (height, "height")):
        if int(v) != v or v < 1:
            raise InvlightError(f"{what}: must be a positive integer, got {v}")
    width, height = int(width), int(height)
    x = 2.0 * (np.arange(width) + 0.5) / width - 1.0
    y = 1.0 - 2.0 * (np.arange(height) + 0.5) / height
    return x, y


def pixel_ndc(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """NDC (x, y) of every pixel centre, each (H*W,), in row-major pixel order (i*W + j)."""
    x, y = _pixel_axes(width, height)
    return np.tile(x, len(y)), np.repeat(y, len(x))


def pixel_segments(view, projection, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """World points where each pixel's line of sight crosses the near and far planes.

    Unprojecting NDC z = -1 and z = +1 through inv(projection @ view) treats perspective and
    orthographic cameras alike, and the segment between the two is exactly what GL's clip
    volume keeps along that pixel.
    """
    view = check_matrix(view, "view")
    projection = check_matrix(projection, "projection")
    inv = np.linalg.inv(check_matrix(projection @ view, "projection @ view"))
    x, y = _pixel_axes(width, height)
    # inv @ (x, y, z, 1) is affine in x and y, so build it by broadcasting a row term and a
    # column term: one (H, W, 4) array per plane instead of several (H*W, 4) temporaries.
    cols = x[:, None] * inv[:, 0]
    ends = []
    for z in (-1.0, 1.0):
        rows = y[:, None] * inv[:, 1] + (z * inv[:, 2] + inv[:, 3])
        h = (rows[:, None, :] + cols[None, :, :]).reshape(-1, 4)
        w = h[:, 3:]
        # w == 0 means a plane at infinity in world space: no GL frustum produces that.
        if not (w != 0.0).all():
            raise InvlightError("projection: near or far plane maps to infinity in world space")
        ends.append(h[:, :3] / w)
    return ends[0], ends[1]


def pixel_rays(view, projection, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """World-space rays through every pixel centre: origins on the near plane, unit directions.

    Both are (H*W, 3) in row-major pixel order (index i*W + j).
    """
    near, far = pixel_segments(view, projection, width, height)
    d = far - near
    return near, d / np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]
