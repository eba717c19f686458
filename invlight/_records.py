"""Material, Light and LightModel: the parameters of the OpenGL 2.1 lighting equation.

Field names and defaults are GL's (and scene.json's).  Values may be Python numbers,
NumPy or JAX arrays, or tracers.  Concrete values are checked against GL's ranges when
a record is built; traced values are checked only for shape.  Concrete NumPy values are
kept as NumPy so that `shade` can see, at trace time, which terms a scene does not use.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from .pytree import Record, field

__all__ = ["MAX_MAGNITUDE", "NO_SPOT", "RANGES", "Material", "Light", "LightModel", "is_concrete"]

_GREY02 = (0.2, 0.2, 0.2)

# The largest magnitude of any value in a record (a coordinate, a colour, a coefficient),
# and of a positional light's xyz/w.  Values are squared on the way through the model and
# the fitter (distances, the fitters' transforms, residuals), and both run in float32 too:
# 1e15 squared is 1e30, which still leaves float32's range (3.4e38) room for sums over
# millions of pixels.  A larger number in a scene is a typo or a unit mix-up.
MAX_MAGNITUDE = 1e15

# GL's ranges of the bounded scalar fields (the spot cutoff may also be exactly 180: no
# spotlight).  Colours and attenuation coefficients are >= 0; positions and directions are
# unbounded.  The one table: the records check against it and the fitters' transforms
# map onto it.
RANGES = {
    "shininess": (0.0, 128.0),
    "spot_exponent": (0.0, 128.0),
    "spot_cutoff": (0.0, 90.0),
    "position": (-math.inf, math.inf),
    "spot_direction": (-math.inf, math.inf),
}
NO_SPOT = 180.0


def is_concrete(x) -> bool:
    """True when `x` has a value now (not a tracer inside jit/grad/vmap)."""
    return not isinstance(x, jax.core.Tracer)


def _array(x):
    # Lists and numbers become float64 NumPy arrays; arrays and tracers pass through
    # untouched so that dtype and concreteness are the caller's.
    if isinstance(x, (np.ndarray, jax.Array)):
        return x
    return np.asarray(x, dtype=np.float64)


def _check(record: str, name: str, x, shape: tuple[int, ...], lo=0.0, hi=math.inf) -> None:
    where = f"{record}.{name}"
    if tuple(np.shape(x)) != shape:
        raise ValueError(f"`{where}` must have shape {shape}; got {tuple(np.shape(x))}")
    if not is_concrete(x):
        return
    v = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"`{where}` must be finite; got {v.tolist()}")
    if hi == math.inf and np.any(np.abs(v) > MAX_MAGNITUDE):
        raise ValueError(
            f"`{where}` must lie within +-{MAX_MAGNITUDE:g} (larger values overflow float32 "
            f"once squared); got {v.tolist()}"
        )
    if np.any(v < lo) or np.any(v > hi):
        allowed = f"be >= {lo:g}" if hi == math.inf else f"lie in [{lo:g}, {hi:g}]"
        raise ValueError(f"`{where}` must {allowed}; got {v.tolist()}")


def _colour(record: str, name: str, x) -> None:
    _check(record, name, x, (3,))


class Material(Record):
    """Front-face material (glMaterial): RGB colours and the specular exponent s_rm."""

    emission: jax.Array = field(default=(0.0, 0.0, 0.0), converter=_array)
    ambient: jax.Array = field(default=_GREY02, converter=_array)
    diffuse: jax.Array = field(default=(0.8, 0.8, 0.8), converter=_array)
    specular: jax.Array = field(default=(0.0, 0.0, 0.0), converter=_array)
    shininess: jax.Array = field(default=0.0, converter=_array)

    def __check_init__(self):
        for name in ("emission", "ambient", "diffuse", "specular"):
            _colour("Material", name, getattr(self, name))
        _check("Material", "shininess", self.shininess, (), *RANGES["shininess"])


class Light(Record):
    """One light source (glLight).  Defaults are GL's LIGHT0: a white directional light.

    `position` is homogeneous: w = 0 is a directional light shining along -xyz (towards
    +xyz from the surface); otherwise the light sits at xyz/w.  `spot_cutoff` is the cone's
    half-angle in degrees, in [0, 90] or exactly 180 (no spotlight).  `attenuation` is
    (k0, k1, k2) of 1 / (k0 + k1 d + k2 d^2).
    """

    position: jax.Array = field(default=(0.0, 0.0, 1.0, 0.0), converter=_array)
    ambient: jax.Array = field(default=(0.0, 0.0, 0.0), converter=_array)
    diffuse: jax.Array = field(default=(1.0, 1.0, 1.0), converter=_array)
    specular: jax.Array = field(default=(1.0, 1.0, 1.0), converter=_array)
    spot_direction: jax.Array = field(default=(0.0, 0.0, -1.0), converter=_array)
    spot_exponent: jax.Array = field(default=0.0, converter=_array)
    spot_cutoff: jax.Array = field(default=180.0, converter=_array)
    attenuation: jax.Array = field(default=(1.0, 0.0, 0.0), converter=_array)

    def __check_init__(self):
        _check("Light", "position", self.position, (4,), -math.inf)
        for name in ("ambient", "diffuse", "specular"):
            _colour("Light", name, getattr(self, name))
        _check("Light", "spot_direction", self.spot_direction, (3,), -math.inf)
        _check("Light", "spot_exponent", self.spot_exponent, (), *RANGES["spot_exponent"])
        _check("Light", "spot_cutoff", self.spot_cutoff, (), 0.0, NO_SPOT)
        _check("Light", "attenuation", self.attenuation, (3,))
        if is_concrete(self.spot_cutoff):
            c = float(np.asarray(self.spot_cutoff))
            if RANGES["spot_cutoff"][1] < c < NO_SPOT:
                raise ValueError(f"`Light.spot_cutoff` must lie in [0, 90] or be 180; got {c}")
        if is_concrete(self.attenuation):
            k = np.asarray(self.attenuation, dtype=np.float64)
            if not np.any(k > 0):
                raise ValueError(
                    f"`Light.attenuation` (k0, k1, k2) must not be all zero; got {k.tolist()}"
                )
            if np.max(k) < 1 / MAX_MAGNITUDE:
                # att = 1 / (k0 + k1 d + k2 d^2) would make the light more than 1e15 times
                # brighter than its colours: the image's squares overflow float32.
                raise ValueError(
                    f"`Light.attenuation` (k0, k1, k2) must not all be below "
                    f"{1 / MAX_MAGNITUDE:g}; got {k.tolist()}"
                )
        if is_concrete(self.position):
            p = np.asarray(self.position, dtype=np.float64)
            if p[3] != 0 and np.any(np.abs(p[:3]) > MAX_MAGNITUDE * abs(p[3])):
                raise ValueError(
                    f"`Light.position` (x, y, z, w) must have x/w, y/w and z/w within "
                    f"+-{MAX_MAGNITUDE:g} (the light's place); got {p.tolist()}"
                )
        if is_concrete(self.spot_direction) and not np.any(np.asarray(self.spot_direction)):
            raise ValueError("`Light.spot_direction` must be non-zero; got [0, 0, 0]")


class LightModel(Record):
    """Scene-wide lighting state (glLightModel) and how the final colour is produced.

    `local_viewer`: the half vector uses the true direction to the eye (GL_LIGHT_MODEL_
    LOCAL_VIEWER) instead of (0, 0, 1).  `clamp`: clamp the colour to [0, 1] as GL does;
    turn it off for HDR work.  `orthographic_unattenuated`: the seed text's rule that a
    light is unattenuated (att = 1) in a view with an orthographic projection.  GL's rule,
    the default, ties att = 1 to the light alone: only lights with w = 0 are unattenuated,
    whatever the projection.
    """

    ambient: jax.Array = field(default=_GREY02, converter=_array)
    local_viewer: bool = field(default=False, static=True)
    clamp: bool = field(default=True, static=True)
    orthographic_unattenuated: bool = field(default=False, static=True)

    def __check_init__(self):
        _colour("LightModel", "ambient", self.ambient)
        for name in ("local_viewer", "clamp", "orthographic_unattenuated"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(
                    f"`LightModel.{name}` must be true or false; got {getattr(self, name)!r}"
                )
