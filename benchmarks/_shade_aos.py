"""The (N, 3) array-of-structures kernel `invlight.shade` used before the structure-of-arrays
rewrite (commit 7ceba26), kept verbatim for `shade_throughput.py` to compare against."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from invlight._records import Light, LightModel, Material, is_concrete

__all__ = ["shade"]


def _is_zero(x) -> bool:
    """Concretely all zero: the term it scales can be left out of the traced function."""
    return is_concrete(x) and not np.any(np.asarray(x))


def _equals(x, value) -> bool:
    return is_concrete(x) and bool(np.all(np.asarray(x) == value))


def _choose(cond, if_true: Callable, if_false: Callable):
    """`where(cond, ...)` that traces only one branch when `cond` is known now."""
    if is_concrete(cond):
        return if_true() if bool(cond) else if_false()
    return jax.tree.map(lambda a, b: jnp.where(cond, a, b), if_true(), if_false())


def _normalize(v):
    """(v / |v|, |v|) along the last axis; the zero vector maps to (0, 0).

    The vector is first divided by its largest component, so that no intermediate (|v|^2
    or the |v|^-3 in its derivative) under- or overflows: derivatives stay of their true
    size, ~1/|v|.  Vectors whose largest component is below the smallest normal float have no
    usable direction and count as zero.
    """
    # |v| and v/|v| are exact for any positive scale m, so m carries no derivative.
    a = jnp.abs(v)
    m = jax.lax.stop_gradient(jnp.maximum(jnp.maximum(a[..., 0:1], a[..., 1:2]), a[..., 2:3]))
    nonzero = m > jnp.finfo(v.dtype).tiny
    u = v / jnp.where(nonzero, m, 1)
    length = jnp.sqrt(jnp.where(nonzero, _dot(u, u), 1))
    return jnp.where(nonzero, u / length, 0), jnp.where(nonzero, m * length, 0)


def _dot(a, b):
    # Written out: XLA:CPU sends a size-3 `jnp.sum` to a slow reduction kernel that
    # also splits the fusion; three adds fuse with their neighbours.
    p = a * b
    return p[..., 0:1] + p[..., 1:2] + p[..., 2:3]


@jax.custom_jvp
def _pow(x, s):
    """x^s for x >= 0 and s >= 0, with 0^0 = 1 (the spec's natural reading)."""
    positive = x > 0
    safe = jnp.where(positive, x, 1)
    at_zero = jnp.where(s == 0, 1, 0).astype(x.dtype)
    return jnp.where(positive, jnp.exp(s * jnp.log(safe)), at_zero)


@_pow.defjvp
def _pow_jvp(primals, tangents):
    # d/dx = s x^(s-1) is unbounded as x -> 0 for s < 1; it is clipped to the largest
    # finite number instead of overflowing.  At x = 0 the one-sided limits disagree and
    # the derivative is taken as 0.
    x, s = primals
    dx, ds = tangents
    y = _pow(x, s)
    positive = x > 0
    log_x = jnp.log(jnp.where(positive, x, 1))
    big = jnp.finfo(x.dtype).max
    dy_dx = jnp.where(positive, jnp.minimum(s * jnp.minimum(jnp.exp((s - 1) * log_x), big), big), 0)
    dy_ds = jnp.where(positive, y * log_x, 0)
    return y, dy_dx * dx + dy_ds * ds


def _attenuation(k, d):
    """1 / (k0 + k1 d + k2 d^2), leaving out coefficients that are concretely zero.

    With k0 = 0 and the light exactly on the point the factor is unbounded; the light
    then contributes nothing there (its direction is undefined too).
    """
    terms = [k[0], k[1] * d, k[2] * d * d]
    den = sum(t for t, kk in zip(terms, (k[0], k[1], k[2])) if not _is_zero(kk))
    positive = den > 0
    return jnp.where(positive, 1 / jnp.where(positive, den, 1), 0)


def _spot(cos_angle: Callable, light: Light, dtype, smoothing=None):
    """(-VP . s)^r inside the cone, 0 outside, 1 for cutoff 180; `cos_angle()` is -VP . s.

    The boundary counts as inside (the spec's >=; Mesa uses >, which differs only on
    the measure-zero boundary itself, e.g. the exact axis of a cone with cutoff 0).
    `smoothing` (degrees, for fitters) replaces the step at the cone's edge by a sigmoid
    about that wide in angle; 0 or None is GL's exact step.
    """
    cutoff = light.spot_cutoff

    def cone():
        cos_a = cos_angle()
        c = jnp.deg2rad(jnp.asarray(cutoff, dtype))
        cos_cutoff = jnp.cos(c)
        edge = (cos_a >= cos_cutoff).astype(dtype)
        if smoothing is not None:
            # An angle step of sigma moves cos by about sin(c) sigma + cos(c) sigma^2 / 2.
            sigma = jnp.deg2rad(jnp.asarray(smoothing, dtype))
            width = jnp.sin(c) * sigma + jnp.cos(c) * sigma * sigma / 2
            soft = jax.nn.sigmoid((cos_a - cos_cutoff) / jnp.where(width > 0, width, 1))
            edge = jnp.where(width > 0, soft, edge)
        if _is_zero(light.spot_exponent):
            return edge
        exponent = jnp.asarray(light.spot_exponent, dtype)
        return edge * _pow(jnp.maximum(cos_a, 0), exponent)

    return _choose(cutoff == 180, lambda: jnp.ones((1, 1), dtype), cone)


def _light(P, n, E, material, light, model: LightModel, orthographic, dtype, smoothing):
    """att_i spot_i ( ambient + diffuse + specular ) for one light, shape (N, 3)."""

    def c(x):
        return jnp.asarray(x, dtype)

    def rgb(x):  # a colour as a (1, 3) row, broadcast explicitly against (N, 3)
        return c(x)[None, :]

    position = c(light.position)
    xyz, w = position[:3], position[3]

    def positional():
        safe_w = jnp.where(w == 0, 1, w)
        return _normalize((xyz / safe_w)[None, :] - P)

    def directional():
        # The same VP everywhere, broadcast so that both branches of a traced `w == 0`
        # agree in shape; d is unused (att = 1).
        return jnp.broadcast_to(_normalize(xyz)[0][None, :], P.shape), jnp.zeros_like(P[:, :1])

    is_directional = light.position[3] == 0
    VP, d = _choose(is_directional, directional, positional)

    scale = jnp.ones((1, 1), dtype)
    # The seed's rule: unattenuated in orthographic views (`orthographic` may be per point).
    seed_rule = orthographic if model.orthographic_unattenuated else False
    if not (seed_rule is True or _equals(light.attenuation, (1.0, 0.0, 0.0))):
        scale = _choose(
            is_directional, lambda: scale, lambda: _attenuation(c(light.attenuation), d)
        )
        if seed_rule is not False:
            scale = jnp.where(seed_rule, 1, scale)
    # The spotlight applies to directional lights too (the spec's VP is their direction;
    # Mesa, the reference, does the same).
    spot_axis = lambda: _normalize(c(light.spot_direction))[0][None, :]  # noqa: E731
    scale = scale * _spot(lambda: -_dot(VP, spot_axis()), light, dtype, smoothing)

    out = jnp.zeros_like(P)
    if not (_is_zero(material.ambient) or _is_zero(light.ambient)):
        out = out + rgb(material.ambient) * rgb(light.ambient)
    n_dot_vp = _dot(n, VP)
    if not (_is_zero(material.diffuse) or _is_zero(light.diffuse)):
        out = out + jnp.maximum(n_dot_vp, 0) * (rgb(material.diffuse) * rgb(light.diffuse))
    if not (_is_zero(material.specular) or _is_zero(light.specular)):
        h, _ = _normalize(VP + E)
        n_dot_h = jnp.maximum(_dot(n, h), 0)
        if _is_zero(material.shininess):
            highlight = jnp.ones_like(n_dot_h)
        else:
            highlight = _pow(n_dot_h, c(material.shininess))
        f = n_dot_vp > 0
        out = out + jnp.where(f, highlight, 0) * (rgb(material.specular) * rgb(light.specular))
    return scale * out


def shade(
    positions,
    normals,
    material: Material,
    lights: Sequence[Light],
    light_model: LightModel = LightModel(),
    *,
    orthographic=False,
    spot_smoothing=None,
    eye=None,
):
    """The colour GL's lighting equation gives each point, shape (N, 3).

    `positions` and `normals` are (N, 3) eye-space points and their normals (used as
    given: pass unit normals).  `lights` holds any number of `Light`s whose positions and
    spot directions are already in eye space.  The dtype of `positions` is the working
    precision.  `orthographic` says the view's projection is orthographic (a bool, or
    (N, 1) bools per point); it matters only with `LightModel(orthographic_unattenuated=
    True)`.  Clamped to [0, 1] when `light_model.clamp`.

    For fitters and renderers: `spot_smoothing` (degrees) softens spot cone edges (see
    `_spot`; the default is GL's exact cone), and `eye` (N, 3) gives the unit vectors to
    the eye, so that points, normals and lights may be in any frame that a rotation and
    translation take to eye space (the equation is invariant under them).  By default E is
    GL's: -P/|P| with a local viewer, (0, 0, 1) otherwise.
    """
    P = jnp.asarray(positions)
    if not jnp.issubdtype(P.dtype, jnp.floating):
        P = P.astype(jnp.result_type(float))
    dtype = P.dtype
    n = jnp.asarray(normals).astype(dtype)
    if P.ndim != 2 or P.shape[-1] != 3:
        raise ValueError(f"`positions` must have shape (n, 3); got {P.shape}")
    if n.shape != P.shape:
        raise ValueError(f"`normals` must have the shape of `positions` {P.shape}; got {n.shape}")

    colour = jnp.zeros_like(P)
    if not _is_zero(material.emission):
        colour = colour + jnp.asarray(material.emission, dtype)[None, :]
    if not (_is_zero(material.ambient) or _is_zero(light_model.ambient)):
        scene_ambient = jnp.asarray(material.ambient, dtype) * jnp.asarray(
            light_model.ambient, dtype
        )
        colour = colour + scene_ambient[None, :]
    if eye is not None:
        E = jnp.asarray(eye).astype(dtype)
    elif light_model.local_viewer:
        E = _normalize(-P)[0]
    else:
        E = jnp.asarray([[0.0, 0.0, 1.0]], dtype)
    for light in lights:
        colour = colour + _light(
            P, n, E, material, light, light_model, orthographic, dtype, spot_smoothing
        )
    if light_model.clamp:
        colour = jnp.clip(colour, 0, 1)
    return colour
