"""Reference harness: Mesa's real fixed-function OpenGL pipeline, through OSMesa.

Tests compare invlight against what GL itself computes, so nothing here may use
invlight. Two entry points:

- `shade_points`: the lit colour of each vertex, read back through GL's feedback
  mode, i.e. exactly what the per-vertex lighting stage produced (after GL's
  vertex colour clamp), with no rasterisation in between.
- `render` / `render_timed`: an ordinary fixed-function render of a triangle mesh
  into a float framebuffer, for image-level comparisons and as a timing peer.

Parameter records are duck-typed (any object with the attributes below), so the
harness works with invlight's records and with plain `SimpleNamespace`s alike:

- material: emission(3), ambient(3), diffuse(3), specular(3), shininess
- light: position(4), ambient(3), diffuse(3), specular(3), spot_direction(3),
  spot_exponent, spot_cutoff (degrees), attenuation(3) = (k0, k1, k2)
- light_model: ambient(3), local_viewer; `clamp` is ignored (GL always clamps
  vertex colours)

GL works in float32: inputs are rounded to float32 before GL sees them, and the
results are returned as float32. A model compared against this harness should be
fed the same float32-rounded inputs.

PyOpenGL is imported lazily, so importing this module never fails; call
`available()` and skip when it says no.
"""

from __future__ import annotations

import ctypes
import os
import time

import numpy as np

# Must happen before the first `import OpenGL` anywhere in the process: PyOpenGL
# binds its platform (GLX, EGL, OSMesa) once, at import time.
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

MIN_LIGHTS = 8  # GL guarantees at least 8 lights; invlight's tests assume that many.

# Feedback with GL_3D_COLOR in RGBA mode: GL_POINT_TOKEN, x, y, z, r, g, b, a.
_FEEDBACK_STRIDE = 8
# Points per draw call in `shade_points`: big enough that per-call overhead is
# negligible, small enough that the feedback buffer stays a few MiB.
_POINTS_PER_DRAW = 1 << 16
# `shade_points` never rasterises (feedback mode), so its framebuffer is a stub;
# the viewport size only scales the window coordinates used for the order check.
_STUB_SIZE = 16

# One context for the whole process, created on first use. `error` caches the
# reason a context could not be created, so `available()` stays cheap.
_cache: dict = {}


class _GL:
    """The PyOpenGL modules and the one OSMesa context, bundled after a successful set-up."""

    def __init__(self):
        import OpenGL.platform
        from OpenGL import GL, osmesa
        from OpenGL.raw.GL.VERSION import GL_1_0, GL_1_1

        platform = type(OpenGL.platform.PLATFORM).__name__
        if "osmesa" not in platform.lower():
            raise RuntimeError(
                f"PyOpenGL is bound to {platform}, not OSMesa: something imported OpenGL "
                "before PYOPENGL_PLATFORM=osmesa was set"
            )
        self.GL = GL
        self.osmesa = osmesa
        self.raw0 = GL_1_0  # raw glFeedbackBuffer / glRenderMode / glReadPixels
        self.raw1 = GL_1_1  # raw pointer calls: no PyOpenGL array conversion per call
        self.ctx = osmesa.OSMesaCreateContextExt(osmesa.OSMESA_RGBA, 24, 0, 0, None)
        if not self.ctx:
            raise RuntimeError("OSMesaCreateContextExt returned NULL")
        # OSMesa keeps a raw pointer to the colour buffer after MakeCurrent, so the
        # array bound last must outlive the binding: hold it here until replaced.
        self.bound = None
        self.make_current(np.zeros((_STUB_SIZE, _STUB_SIZE, 4), np.float32))
        self.renderer = GL.glGetString(GL.GL_RENDERER).decode()
        self.version = GL.glGetString(GL.GL_VERSION).decode()
        self.max_lights = int(GL.glGetIntegerv(GL.GL_MAX_LIGHTS))
        if self.max_lights < MIN_LIGHTS:
            raise RuntimeError(f"GL_MAX_LIGHTS is {self.max_lights}, need >= {MIN_LIGHTS}")

    def make_current(self, buffer: np.ndarray) -> None:
        h, w = buffer.shape[:2]
        if not self.osmesa.OSMesaMakeCurrent(self.ctx, buffer, self.GL.GL_FLOAT, w, h):
            raise RuntimeError(f"OSMesaMakeCurrent failed for a {w}x{h} float buffer")
        self.bound = buffer

    def check(self, where: str) -> None:
        # The raw entry points skip PyOpenGL's automatic glGetError check.
        err = self.GL.glGetError()
        if err != self.GL.GL_NO_ERROR:
            raise RuntimeError(f"GL error 0x{err:04x} after {where}")


def _gl() -> _GL:
    if "gl" not in _cache:
        if "error" in _cache:
            raise RuntimeError(_cache["error"])
        try:
            _cache["gl"] = _GL()
        except Exception as exc:  # any failure means "no reference GL here", with a reason
            _cache["error"] = f"OSMesa/PyOpenGL unavailable: {type(exc).__name__}: {exc}"
            raise RuntimeError(_cache["error"]) from exc
    return _cache["gl"]


def available() -> tuple[bool, str]:
    """Whether an OSMesa context can be created; otherwise the reason (for pytest.skip)."""
    try:
        _gl()
    except RuntimeError as exc:
        return False, str(exc)
    return True, ""


def info() -> dict:
    """GL_RENDERER, GL_VERSION and GL_MAX_LIGHTS of the context in use."""
    gl = _gl()
    return {"renderer": gl.renderer, "version": gl.version, "max_lights": gl.max_lights}


def _vec(value, n: int, name: str) -> list[float]:
    v = np.asarray(value, float).reshape(-1)
    if v.shape != (n,):
        raise ValueError(f"{name} must have {n} components, got shape {np.shape(value)}")
    return [float(x) for x in v]


def _rgba(value, name: str) -> list[float]:
    return _vec(value, 3, name) + [1.0]


def _points(a, name: str) -> np.ndarray:
    a = np.ascontiguousarray(a, np.float32)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {a.shape}")
    return a


def _set_state(gl: _GL, material, lights, light_model) -> None:
    """Material, light model and lights; light vectors go through the current modelview."""
    GL = gl.GL
    lights = list(lights)
    if len(lights) > gl.max_lights:
        raise ValueError(f"{len(lights)} lights, but GL_MAX_LIGHTS is {gl.max_lights}")

    GL.glEnable(GL.GL_LIGHTING)
    GL.glDisable(GL.GL_COLOR_MATERIAL)
    GL.glShadeModel(GL.GL_SMOOTH)
    GL.glLightModeli(GL.GL_LIGHT_MODEL_TWO_SIDE, GL.GL_FALSE)
    GL.glLightModeli(GL.GL_LIGHT_MODEL_COLOR_CONTROL, GL.GL_SINGLE_COLOR)
    GL.glLightModelfv(GL.GL_LIGHT_MODEL_AMBIENT, _rgba(light_model.ambient, "light_model.ambient"))
    GL.glLightModeli(GL.GL_LIGHT_MODEL_LOCAL_VIEWER, int(bool(light_model.local_viewer)))

    face = GL.GL_FRONT_AND_BACK
    GL.glMaterialfv(face, GL.GL_EMISSION, _rgba(material.emission, "material.emission"))
    GL.glMaterialfv(face, GL.GL_AMBIENT, _rgba(material.ambient, "material.ambient"))
    GL.glMaterialfv(face, GL.GL_DIFFUSE, _rgba(material.diffuse, "material.diffuse"))
    GL.glMaterialfv(face, GL.GL_SPECULAR, _rgba(material.specular, "material.specular"))
    GL.glMaterialf(face, GL.GL_SHININESS, float(np.asarray(material.shininess, float)))

    # Every parameter of every used light is set on every call: the context is
    # shared across calls, so nothing may be inherited from a previous one.
    for i in range(gl.max_lights):
        gl_light = GL.GL_LIGHT0 + i
        if i >= len(lights):
            GL.glDisable(gl_light)
            continue
        light = lights[i]
        name = f"lights[{i}]"
        GL.glEnable(gl_light)
        GL.glLightfv(gl_light, GL.GL_POSITION, _vec(light.position, 4, f"{name}.position"))
        GL.glLightfv(gl_light, GL.GL_AMBIENT, _rgba(light.ambient, f"{name}.ambient"))
        GL.glLightfv(gl_light, GL.GL_DIFFUSE, _rgba(light.diffuse, f"{name}.diffuse"))
        GL.glLightfv(gl_light, GL.GL_SPECULAR, _rgba(light.specular, f"{name}.specular"))
        GL.glLightfv(
            gl_light, GL.GL_SPOT_DIRECTION, _vec(light.spot_direction, 3, f"{name}.spot_direction")
        )
        GL.glLightf(gl_light, GL.GL_SPOT_EXPONENT, float(np.asarray(light.spot_exponent, float)))
        GL.glLightf(gl_light, GL.GL_SPOT_CUTOFF, float(np.asarray(light.spot_cutoff, float)))
        k0, k1, k2 = _vec(light.attenuation, 3, f"{name}.attenuation")
        GL.glLightf(gl_light, GL.GL_CONSTANT_ATTENUATION, k0)
        GL.glLightf(gl_light, GL.GL_LINEAR_ATTENUATION, k1)
        GL.glLightf(gl_light, GL.GL_QUADRATIC_ATTENUATION, k2)


def shade_points(positions, normals, material, lights, light_model) -> np.ndarray:
    """Per-vertex lit colour as GL computes it, (N, 3) float32, in input order.

    positions and normals are (N, 3) eye-space points and unit normals; lights
    are in eye space too (the modelview is the identity). Points must lie strictly
    inside the clip volume, |x|, |y|, |z| < 1, because the projection is the
    identity and a clipped point would produce no feedback. Normals are used as
    given (GL_NORMALIZE is off), so pass unit normals.
    """
    gl = _gl()
    GL, raw0, raw1 = gl.GL, gl.raw0, gl.raw1
    pos = _points(positions, "positions")
    nrm = _points(normals, "normals")
    if pos.shape != nrm.shape:
        raise ValueError(f"positions {pos.shape} and normals {nrm.shape} differ in shape")
    n = pos.shape[0]
    if n and not np.all(np.abs(pos) < 1):
        raise ValueError("positions must lie strictly inside the clip volume |x|,|y|,|z| < 1")
    if n == 0:
        return np.zeros((0, 3), np.float32)

    gl.make_current(np.zeros((_STUB_SIZE, _STUB_SIZE, 4), np.float32))
    GL.glViewport(0, 0, _STUB_SIZE, _STUB_SIZE)
    GL.glDepthRange(0.0, 1.0)
    GL.glMatrixMode(GL.GL_PROJECTION)
    GL.glLoadIdentity()
    GL.glMatrixMode(GL.GL_MODELVIEW)
    GL.glLoadIdentity()
    GL.glDisable(GL.GL_NORMALIZE)
    GL.glDisable(GL.GL_RESCALE_NORMAL)
    _set_state(gl, material, lights, light_model)

    GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
    GL.glEnableClientState(GL.GL_NORMAL_ARRAY)
    out = np.empty((n, 3), np.float32)
    capacity = _FEEDBACK_STRIDE * min(n, _POINTS_PER_DRAW)
    feedback = (ctypes.c_float * capacity)()
    in_feedback = False
    try:
        for start in range(0, n, _POINTS_PER_DRAW):
            stop = min(start + _POINTS_PER_DRAW, n)
            p, q = pos[start:stop], nrm[start:stop]
            # glFeedbackBuffer may only be called in GL_RENDER mode, before each
            # switch to GL_FEEDBACK.
            raw0.glFeedbackBuffer(capacity, GL.GL_3D_COLOR, feedback)
            raw0.glRenderMode(GL.GL_FEEDBACK)
            in_feedback = True
            raw1.glVertexPointer(3, GL.GL_FLOAT, 0, _ptr(p))
            raw1.glNormalPointer(GL.GL_FLOAT, 0, _ptr(q))
            raw1.glDrawArrays(GL.GL_POINTS, 0, stop - start)
            count = raw0.glRenderMode(GL.GL_RENDER)
            in_feedback = False
            gl.check("feedback draw")
            out[start:stop] = _parse_feedback(feedback, count, p, GL.GL_POINT_TOKEN)
    finally:
        # A context left in feedback mode would make every later call fail.
        if in_feedback:
            raw0.glRenderMode(GL.GL_RENDER)
        GL.glDisableClientState(GL.GL_VERTEX_ARRAY)
        GL.glDisableClientState(GL.GL_NORMAL_ARRAY)
    return out


def _parse_feedback(feedback, count: int, positions: np.ndarray, token: int) -> np.ndarray:
    """Colours from GL_3D_COLOR point records, checked to be one per input point, in order."""
    n = positions.shape[0]
    if count < 0:
        raise RuntimeError("feedback buffer overflowed")
    if count != _FEEDBACK_STRIDE * n:
        got = count / _FEEDBACK_STRIDE
        raise RuntimeError(f"feedback returned {got:g} point records for {n} points (clipped?)")
    rec = np.frombuffer(feedback, np.float32, count).reshape(n, _FEEDBACK_STRIDE)
    if not np.all(rec[:, 0] == float(token)):
        raise RuntimeError("feedback holds records other than GL_POINT_TOKEN")
    # The window coordinates identify each record's point: they must be the
    # viewport transform of the inputs, in input order.
    expected = np.empty((n, 3), np.float64)
    expected[:, :2] = (positions[:, :2].astype(np.float64) + 1.0) * (_STUB_SIZE / 2)
    expected[:, 2] = (positions[:, 2].astype(np.float64) + 1.0) / 2
    if not np.allclose(rec[:, 1:4], expected, rtol=0, atol=1e-4):
        raise RuntimeError("feedback records do not match the input points in order")
    return rec[:, 4:7].copy()


def _ptr(a: np.ndarray) -> ctypes.c_void_p:
    # Raw PyOpenGL entry points reject a bare int address; a c_void_p passes through.
    return ctypes.c_void_p(a.ctypes.data)


def _matrix(m, name: str) -> np.ndarray:
    m = np.asarray(m, float)
    if m.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got {m.shape}")
    # Row-major (mathematical) in, column-major for glLoadMatrixf out.
    return np.ascontiguousarray(m.T, np.float32)


def render_timed(
    vertices,
    normals,
    faces,
    view,
    projection,
    width: int,
    height: int,
    material,
    lights,
    light_model,
    repeats: int = 3,
) -> tuple[np.ndarray, float]:
    """`render`, plus Mesa's render time in seconds: the best of `repeats` timed draws.

    llvmpipe JIT-compiles shaders for each new state combination on first use, so
    one untimed draw comes first. A timed draw is clear + draw + glFinish +
    glReadPixels of the whole float framebuffer; state set-up is excluded.
    repeats=0 draws once, untimed, and returns NaN seconds.
    """
    repeats = int(repeats)
    if repeats < 0:
        raise ValueError(f"repeats must be >= 0, got {repeats}")
    gl = _gl()
    GL, raw0, raw1 = gl.GL, gl.raw0, gl.raw1
    width, height = int(width), int(height)
    if width < 1 or height < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    verts = _points(vertices, "vertices")
    nrms = _points(normals, "normals")
    if verts.shape != nrms.shape:
        raise ValueError(f"vertices {verts.shape} and normals {nrms.shape} differ in shape")
    tris = np.ascontiguousarray(faces, np.uint32)
    if tris.ndim != 2 or tris.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {tris.shape}")
    if tris.size and int(tris.max()) >= verts.shape[0]:
        raise ValueError("faces index past the last vertex")

    gl.make_current(np.zeros((height, width, 4), np.float32))
    GL.glViewport(0, 0, width, height)
    GL.glDepthRange(0.0, 1.0)
    GL.glClearColor(0.0, 0.0, 0.0, 0.0)
    GL.glClearDepth(1.0)
    GL.glEnable(GL.GL_DEPTH_TEST)
    GL.glDepthFunc(GL.GL_LESS)
    GL.glDisable(GL.GL_CULL_FACE)
    GL.glDisable(GL.GL_RESCALE_NORMAL)
    GL.glEnable(GL.GL_NORMALIZE)
    GL.glDisable(GL.GL_DITHER)  # a no-op for float buffers, but never let it in
    GL.glMatrixMode(GL.GL_PROJECTION)
    GL.glLoadMatrixf(_matrix(projection, "projection"))
    GL.glMatrixMode(GL.GL_MODELVIEW)
    GL.glLoadMatrixf(_matrix(view, "view"))
    # After the view is loaded: glLightfv moves world-space light positions and
    # spot directions to eye space with the current modelview, as GL scenes do.
    _set_state(gl, material, lights, light_model)

    pixels = np.empty((height, width, 4), np.float32)
    times = []
    GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
    GL.glEnableClientState(GL.GL_NORMAL_ARRAY)
    try:
        raw1.glVertexPointer(3, GL.GL_FLOAT, 0, _ptr(verts))
        raw1.glNormalPointer(GL.GL_FLOAT, 0, _ptr(nrms))
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        # Draw 0 is untimed when repeats > 0 (it carries the JIT compilation).
        for i in range(1 + repeats):
            t0 = time.perf_counter()
            GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
            raw1.glDrawElements(GL.GL_TRIANGLES, tris.size, GL.GL_UNSIGNED_INT, _ptr(tris))
            GL.glFinish()
            raw0.glReadPixels(0, 0, width, height, GL.GL_RGBA, GL.GL_FLOAT, _ptr(pixels))
            if i:
                times.append(time.perf_counter() - t0)
        gl.check("render")
    finally:
        GL.glDisableClientState(GL.GL_VERTEX_ARRAY)
        GL.glDisableClientState(GL.GL_NORMAL_ARRAY)
    # glReadPixels returns the bottom row first; image row 0 is the top.
    return np.ascontiguousarray(pixels[::-1, :, :3]), min(times, default=float("nan"))


def render(
    vertices, normals, faces, view, projection, width, height, material, lights, light_model
) -> np.ndarray:
    """Fixed-function render of a triangle mesh, (H, W, 3) float32, row 0 at the top.

    vertices and normals are (V, 3) world-space arrays, faces (F, 3) vertex
    indices; view (world to eye) and projection are row-major 4x4 matrices; lights
    are in world space. Per-vertex lighting with GL_NORMALIZE, smooth shading,
    depth test, no culling, one-sided lighting; background is 0.
    """
    image, _ = render_timed(
        vertices,
        normals,
        faces,
        view,
        projection,
        width,
        height,
        material,
        lights,
        light_model,
        repeats=0,
    )
    return image
