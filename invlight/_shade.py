"""The OpenGL 2.1 lighting equation (section 2.14.1), evaluated per point in eye space.

    c = e_cm + a_cm*a_cs + sum_i att_i spot_i ( a_cm*a_cli + max(n.VP_i, 0) d_cm*d_cli
                                               + f_i max(n.h_i, 0)^s_rm s_cm*s_cli )

Terms whose inputs are concretely absent (zero colours, cutoff 180, a directional light,
attenuation (1, 0, 0), exponent 0) are not traced at all: a scene pays only for what it
uses.  Traced inputs always take the general path.

Every value and derivative is finite over GL's whole parameter range, ends included:
divisions, square roots, logs and powers are guarded with the double-`where` pattern, so
guarded branches never produce NaN and no epsilon shifts any value.

Layout.  Inside, everything is structure-of-arrays: a vector field is a tuple (x, y, z) of
(N,) arrays (or of scalars, for a light's constant direction), a colour field a tuple
(r, g, b) of (N,) arrays.  XLA:CPU vectorises along the minor axis, so a minor axis of
3 would run ~4x slower, and rows stacked inside the graph cost far more; so the geometry of
each light is computed once per point as a few (N,) factors (att*spot, its diffuse and
specular shares), and each channel is a sum of those factors times per-light colour
scalars.  Large inputs are shaded a block of points at a time (`_blocked`), so that the
intermediates XLA writes out stay in cache, in blocks large enough from 2^18 points on
for XLA:CPU to share each among its threads.  `shade_soa` is that kernel; `shade`
wraps it in GL's (N, 3) contract.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from ._records import Light, LightModel, Material, is_concrete

__all__ = [
    "basis_channel",
    "basis_colours",
    "light_geometry",
    "shade",
    "shade_basis_soa",
    "shade_soa",
]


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


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _normalize(v):
    """(v / |v|, |v|) of v = (x, y, z); the zero vector maps to ((0, 0, 0), 0).

    The vector is first scaled by the power of two that brings its largest component m
    into [1, 2) (`_exponent_scales`: exact, and no division), so that |v|^2 neither under-
    nor overflows; vectors whose largest component is below the smallest normal float
    have no usable direction and count as zero.  The derivative is GL's geometry, not the
    scaling's: d(v/|v|) = (dv - u (u . dv)) / |v| and d|v| = u . dv (u = v/|v|), finite
    and of their true size, ~1/|v|.  With no division in the scaling (and none traced for
    the derivative), XLA:CPU keeps one value per vector, 1/|v/2^e|, where it kept 1/m and
    the scaled components (60 -> 35 fusions in `shade_soa`'s headline scene).
    """
    return _unit_and_length(*v)


def _exponent_scales(m):
    """(2^-e, 2^e) for m in [2^e, 2^(e+1)), from m's exponent bits (m >= 0).  e is clamped
    below the largest exponent, so that 2^-e stays a normal float (m >= 2^(emax-1) then
    scales into [1, 4)); for zero and subnormal m the pair is meaningless (`_normalize`
    counts such vectors as zero)."""
    info = jnp.finfo(m.dtype)
    bits = jnp.dtype(f"int{info.bits}")
    shift, bias = bits.type(info.nmant), bits.type(info.maxexp - 1)
    e = jax.lax.shift_right_logical(jax.lax.bitcast_convert_type(m, bits), shift)
    e = jnp.minimum(e, 2 * bias - 1)
    power = lambda k: jax.lax.bitcast_convert_type(jax.lax.shift_left(k, shift), m.dtype)  # noqa: E731
    return power(2 * bias - e), power(e)


def _unit_parts(x, y, z):
    """(v / |v|, |v|, 1 / |v/2^e|, 2^-e) of `_normalize` (2^e: `_exponent_scales`), the
    first three 0 for a zero vector.  1/|v| itself is not formed: it is subnormal for
    |v| > 1/tiny, which XLA:CPU flushes to zero."""
    dtype = jnp.result_type(x, y, z)
    x, y, z = (jnp.asarray(c, dtype) for c in (x, y, z))
    m = jnp.maximum(jnp.maximum(jnp.abs(x), jnp.abs(y)), jnp.abs(z))
    nonzero = m > jnp.finfo(dtype).tiny
    down, up = _exponent_scales(m)
    u = (x * down, y * down, z * down)
    # |u| >= 1 where nonzero (its largest component is in [1, 4)): the root is safe there.
    # sqrt(1 / x), not 1 / sqrt(x): XLA rewrites the latter to rsqrt, which XLA:CPU does
    # not vectorise (~5x slower).
    length2 = jnp.where(nonzero, _dot(u, u), 1)
    inv_length = jnp.where(nonzero, jnp.sqrt(1 / length2), 0)
    length = jnp.where(nonzero, up * (length2 * inv_length), 0)
    return tuple(c * inv_length for c in u), length, inv_length, down


@jax.custom_jvp
def _unit_and_length(x, y, z):
    unit, length, _, _ = _unit_parts(x, y, z)
    return unit, length


@_unit_and_length.defjvp
def _unit_and_length_jvp(primals, tangents):
    unit, length, inv_length, down = _unit_parts(*primals)
    along = _dot(unit, tangents)
    # ((dv - u (u . dv)) / |v/2^e|) 2^-e: no intermediate smaller than the result.
    d_unit = tuple(((t - u * along) * inv_length) * down for t, u in zip(tangents, unit))
    return (unit, length), (d_unit, along)


def _const(x, dtype):
    """x in the working precision: NumPy while concrete (so that constant arithmetic on
    the records is done now, not traced), else a JAX array."""
    return np.asarray(x, dtype) if is_concrete(x) else jnp.asarray(x, dtype)


def _direction(v, dtype):
    """The unit vector of a light's (x, y, z): in NumPy (float64) when it is concrete."""
    if all(is_concrete(x) for x in v):
        u = np.asarray(v, np.float64)
        return tuple(np.asarray(x, dtype) for x in _normalize_np(u))
    return _normalize(v)[0]


def _normalize_np(u):
    m = np.max(np.abs(u))
    if not m > np.finfo(np.float64).tiny:
        return np.zeros(3)
    u = u / m
    return u / np.sqrt(np.dot(u, u))


def _zero_tangent(t) -> bool:
    return isinstance(t, SymbolicZero)


@jax.custom_jvp
def _pow(x, s):
    """x^s for x >= 0 and s >= 0, with 0^0 = 1 (the spec's natural reading)."""
    positive = x > 0
    safe = jnp.where(positive, x, 1)
    at_zero = jnp.where(s == 0, 1, 0).astype(x.dtype)
    return jnp.where(positive, jnp.exp(s * jnp.log(safe)), at_zero)


def _pow_jvp(primals, tangents):
    # One log and one exp serve the value and both derivatives: d/dx = s x^s / x and
    # d/ds = x^s log x.  d/dx is unbounded as x -> 0 for s < 1; it is clipped to the
    # largest finite number instead of overflowing.  At x = 0 the one-sided limits disagree
    # and the derivative is taken as 0.
    x, s = primals
    dx, ds = tangents
    positive = x > 0
    safe = jnp.where(positive, x, 1)
    log_x = jnp.log(safe)
    p = jnp.exp(s * log_x)
    y = jnp.where(positive, p, jnp.where(s == 0, 1, 0).astype(x.dtype))
    out = None
    if not _zero_tangent(dx):
        big = jnp.finfo(x.dtype).max
        dy_dx = jnp.where(positive, jnp.minimum(s * jnp.minimum(p / safe, big), big), 0)
        out = dy_dx * dx
    if not _zero_tangent(ds):
        term = jnp.where(positive, p * log_x, 0) * ds
        out = term if out is None else out + term
    if out is None:
        out = jnp.zeros_like(y)
    return y, jnp.broadcast_to(out, y.shape).astype(y.dtype)


_pow.defjvp(_pow_jvp, symbolic_zeros=True)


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
    (Not called for a cutoff that is concretely 180: `_scaled`.)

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

    return _choose(cutoff == 180, lambda: jnp.ones((), dtype), cone)


def _times(a, b):
    """a * b where None stands for 1."""
    if a is None:
        return b
    return a if b is None else a * b


_TERMS = ("ambient", "diffuse", "specular")


def _present(material: Material, light: Light) -> list[str]:
    """The light's terms that are not concretely zero, in `_TERMS`' order."""
    return [
        t for t in _TERMS if not (_is_zero(getattr(material, t)) or _is_zero(getattr(light, t)))
    ]


def _scaled(light: Light, model: LightModel, orthographic) -> tuple[bool, bool]:
    """(attenuated, spotted): whether the light's attenuation, and its spot factor, may
    differ from 1 (are not concretely 1).  A light that is neither scales nothing: its
    ambient term is a constant."""
    seed_rule = _seed_rule(model, orthographic)
    attenuated = not (seed_rule is True or _equals(light.attenuation, (1.0, 0.0, 0.0)))
    return attenuated, not _equals(light.spot_cutoff, 180)


def _seed_rule(model: LightModel, orthographic):
    """Where the seed's rule (unattenuated in orthographic views) applies: False, True or
    per point (`orthographic` may be per point)."""
    return orthographic if model.orthographic_unattenuated else False


def basis_colours(material, lights, light_model=LightModel(), *, orthographic=False, dtype):
    """(constant (3,), colours (T, 3)) of `shade_basis_soa`'s split, from the records alone
    (no point is shaded): `constant` the emission and the ambient terms no factor scales,
    `colours` the products of a material and a light colour that the T factors scale."""
    constant, colours = _colours(material, lights, light_model, orthographic, dtype)
    return (
        jnp.broadcast_to(jnp.asarray(constant, dtype), (3,)),
        jnp.reshape(jnp.asarray(colours, dtype), (-1, 3)),
    )


def _colours(material, lights, light_model, orthographic, dtype):
    """`basis_colours` as (constant, [colour (3,), ...]), NumPy where the records are
    concrete (constant arithmetic done now, not traced)."""

    def c(x):
        return _const(x, dtype)

    constant = np.zeros(3, dtype)
    if not _is_zero(material.emission):
        constant = constant + c(material.emission)
    if not (_is_zero(material.ambient) or _is_zero(light_model.ambient)):
        constant = constant + c(material.ambient) * c(light_model.ambient)
    colours = []
    for light in lights:
        unscaled = not any(_scaled(light, light_model, orthographic))
        for t in _present(material, light):
            colour = c(getattr(material, t)) * c(getattr(light, t))
            if t == "ambient" and unscaled:
                constant = constant + colour
            else:
                colours.append(colour)
    return constant, colours


def _light(P, n, E, material, light, model: LightModel, orthographic, dtype, smoothing):
    """One light's per-point factors (N,), one per colour it adds to `basis_colours`: its
    present terms (`_present`) but an ambient one that nothing scales."""
    if not _lit(material, light, model, orthographic):
        return []
    geometry = _geometry(P, n, E, material, light, model, orthographic, dtype)
    return _factors(geometry, material, light, model, orthographic, dtype, smoothing)


def _lit(material, light, model: LightModel, orthographic) -> bool:
    """Whether the light adds any factor (`_light`)."""
    terms = _present(material, light)
    return bool(terms) and (terms != ["ambient"] or any(_scaled(light, model, orthographic)))


def _geometry(P, n, E, material, light, model: LightModel, orthographic, dtype) -> dict:
    """The per-point quantities of the light's geometry that its factors use (`_factors`),
    traced: "d" (the distance to a positional light), "cos_spot" (-VP . s), "n_dot_vp"
    and "n_dot_h" (max(n . h, 0)), the last three where its terms need them.  They depend
    on the points, the eye and the light's position and spot direction only
    (`light_geometry` computes them once for a fit whose lights do not move)."""
    terms = _present(material, light)
    spotted = _scaled(light, model, orthographic)[1]
    reflects = "diffuse" in terms or "specular" in terms
    highlight = "specular" in terms and not _is_zero(material.shininess)

    def c(x):
        return _const(x, dtype)

    position = c(light.position)
    xyz, w = (position[0], position[1], position[2]), position[3]

    def positional():
        safe_w = jnp.where(w == 0, 1, w)
        inv_w = 1 / safe_w
        return _normalize(tuple(xyz[i] * inv_w - P[i] for i in range(3)))

    def directional():
        # The same VP everywhere; d is unused (att = 1).  Under a traced `w == 0` the
        # scalars broadcast against the positional branch's (N,) arrays.
        return _direction(xyz, dtype), np.zeros((), dtype)

    VP, d = _choose(light.position[3] == 0, directional, positional)
    out = {"d": d}
    if spotted:
        # The spotlight applies to directional lights too (the spec's VP is their
        # direction; Mesa, the reference, does the same).
        out["cos_spot"] = -_dot(VP, _direction(tuple(c(light.spot_direction)), dtype))
    if reflects:
        out["n_dot_vp"] = _dot(n, VP)
    if highlight:
        h, _ = _normalize(tuple(VP[i] + E[i] for i in range(3)))
        out["n_dot_h"] = jnp.maximum(_dot(n, h), 0)
    return out


def _factors(g: dict, material, light, model: LightModel, orthographic, dtype, smoothing):
    """`_light`'s factors from the light's geometry `g` (`_geometry`, or `light_geometry`'s
    arrays)."""
    terms = _present(material, light)
    attenuated, spotted = _scaled(light, model, orthographic)

    def c(x):
        return _const(x, dtype)

    is_directional = light.position[3] == 0
    scale = None
    if attenuated:
        one = jnp.ones((), dtype)
        d = g.get("d", np.zeros((), dtype))
        scale = _choose(is_directional, lambda: one, lambda: _attenuation(c(light.attenuation), d))
        seed_rule = _seed_rule(model, orthographic)
        if seed_rule is not False:
            scale = jnp.where(seed_rule, 1, scale)
    if spotted:
        scale = _times(scale, _spot(lambda: g["cos_spot"], light, dtype, smoothing))

    factors = [scale] if "ambient" in terms and scale is not None else []
    if "diffuse" in terms:
        factors.append(_times(scale, jnp.maximum(g["n_dot_vp"], 0)))
    if "specular" in terms:
        lit = g["n_dot_vp"] > 0
        if _is_zero(material.shininess):
            highlight = jnp.where(lit, 1, 0).astype(dtype)
        else:
            highlight = jnp.where(lit, _pow(g["n_dot_h"], c(material.shininess)), 0)
        factors.append(_times(scale, highlight))
    return factors


def light_geometry(P, n, eye, light, model: LightModel) -> dict:
    """Every quantity of `_geometry` ("d" for a positional light only) of a light
    whose position and spot direction are concrete, at the points P, normals n and eye
    vectors `eye` (tuples of (N,) arrays, or None: GL's), in NumPy, float64: what
    `_geometry` computes, once.  A fit's lights do not move, so its products take their
    geometry as inputs rather than computing it at every evaluation (`shade_basis_soa`'s
    `geometry`); every field, whatever the material: a colour a fit frees may be zero at
    its start."""
    f64 = lambda v: np.asarray(v, np.float64)  # noqa: E731
    # Component by component, as the shading computes it (no (3, N) stacks: 3.4x faster),
    # and in its order of operations: the same values to the last bit as (3, N) sums.
    P, n = [f64(x) for x in P], [f64(x) for x in n]
    if eye is not None:
        E = [f64(x) for x in eye]
    elif model.local_viewer:
        E = _unit_np([-x for x in P])[0]
    else:
        E = [0.0, 0.0, 1.0]
    position = f64(light.position)
    if position[3] == 0:
        VP, d = list(_normalize_np(position[:3])), None
    else:
        inv_w = 1 / position[3]
        VP, d = _unit_np([position[i] * inv_w - P[i] for i in range(3)])
    s = _normalize_np(f64(light.spot_direction))
    H = _unit_np([VP[i] + E[i] for i in range(3)])[0]
    out = {} if d is None else {"d": d}
    out["cos_spot"] = -_dot(VP, s)
    out["n_dot_vp"] = _dot(n, VP)
    out["n_dot_h"] = np.maximum(_dot(n, H), 0)
    size = P[0].shape[0]
    return {k: np.ascontiguousarray(np.broadcast_to(v, (size,))) for k, v in out.items()}


def _unit_np(v):
    """(v / |v|, |v|) of vectors v (three (N,) arrays or scalars) in NumPy: `_normalize`
    (the zero vector and those below the smallest normal float map to 0)."""
    length = np.sqrt(_dot(v, v))
    largest = np.maximum(np.maximum(np.abs(v[0]), np.abs(v[1])), np.abs(v[2]))
    nonzero = largest > np.finfo(np.float64).tiny
    safe = np.where(nonzero, length, 1)
    return [np.where(nonzero, x / safe, 0) for x in v], np.where(nonzero, length, 0)


BLOCK = 2048  # points per block of the blocked evaluation (see `shade_soa`)
# `shade_soa`'s points per block from PARALLEL_POINTS points on: XLA:CPU splits a fusion
# of that many elements across its threads, one of BLOCK runs on one (10^6 points,
# float32, one spotlight, 2 cores: 1.14-1.34x the throughput, in one run; README has
# this machine's figures, which vary ~2x through a day).  Below it
# large blocks lose (too few of them, and the overlapping last one costs more), and so
# they do for `shade_basis_soa` under a fit's tangents (5 % slower at 380k points).
PARALLEL_BLOCK = 65536
PARALLEL_POINTS = 4 * PARALLEL_BLOCK


def _blocked(fn, arrays, size: int, block: int = BLOCK):
    """fn(*arrays) for arrays with a leading axis of `size` times a whole number of entries
    per point, a block of `block` points at a time when there are more: a loop that slices
    the inputs and writes the outputs (a tuple of arrays, points first) in place, so that
    the intermediates stay in cache (XLA:CPU writes to memory every intermediate that
    several others use: over 10^6 points that costs more than the arithmetic).  The last
    block overlaps the one before."""
    if size <= block:
        return fn(*arrays)
    blocks = -(-size // block)

    def cut(x, start):
        w = len(x) // size
        return jax.lax.dynamic_slice_in_dim(x, start * w, block * w)

    def body(i, out):
        start = jnp.minimum(i * block, size - block)
        values = fn(*(cut(x, start) for x in arrays))
        return tuple(
            jax.lax.dynamic_update_slice_in_dim(o, v, start * (len(v) // block), 0)
            for o, v in zip(out, values)
        )

    shapes = jax.eval_shape(lambda *xs: fn(*(cut(x, 0) for x in xs)), *arrays)
    out = tuple(jnp.zeros((size * (s.shape[0] // block), *s.shape[1:]), s.dtype) for s in shapes)
    return jax.lax.fori_loop(0, blocks, body, out)


def _soa_inputs(P, n, eye, orthographic, dtype):
    """(dtype, the (N,) input arrays, whether `orthographic` is per point, N) of the
    structure-of-arrays kernels; `_unpack` takes a block of those arrays apart again."""
    if dtype is None:
        dtype = jnp.result_type(*P)
        if not jnp.issubdtype(dtype, jnp.floating):
            dtype = jnp.result_type(float)
    vectors = [P, n] + ([] if eye is None else [eye])
    shape = jnp.broadcast_shapes(*(jnp.shape(x) for v in vectors for x in v))
    if len(shape) != 1:
        raise ValueError(f"`shade_soa` takes (N,) components; got shape {shape}")
    arrays = [jnp.broadcast_to(jnp.asarray(x, dtype), shape) for v in vectors for x in v]
    per_point = not isinstance(orthographic, (bool, np.bool_))
    if per_point:
        arrays.append(jnp.broadcast_to(jnp.asarray(orthographic), shape))
    return dtype, arrays, per_point, shape[0]


def _unpack(xs, eye, orthographic, per_point):
    """(P, n, E or None, orthographic) of a block of `_soa_inputs`' arrays."""
    return xs[0:3], xs[3:6], None if eye is None else xs[6:9], xs[-1] if per_point else orthographic


def shade_soa(
    P,
    n,
    material: Material,
    lights: Sequence[Light],
    light_model: LightModel = LightModel(),
    *,
    orthographic=False,
    spot_smoothing=None,
    eye=None,
    dtype=None,
):
    """`shade` in structure-of-arrays form: the colour's channels (r, g, b), each (N,).

    `P`, `n` and `eye` (or None) are tuples (x, y, z) of (N,) arrays; `orthographic` a
    bool or (N,) bools.  The working precision is `dtype`, by default that of `P`'s
    components.  Everything else is as for `shade`.  More than `BLOCK` points are shaded
    a block at a time (`_blocked`).
    """
    return _shade_blocked(
        P, n, material, lights, light_model, orthographic, spot_smoothing, eye, dtype, False
    )


def _shade_blocked(
    P, n, material, lights, light_model, orthographic, spot_smoothing, eye, dtype, rows: bool
):
    """`shade_soa`'s channels, or with `rows` the (N, 3) colours of `shade`, interleaved a
    block at a time: in cache, where over whole arrays the (N, 3) copy of three (N,) ones
    ran ~5 ns an element (10^6 points, float32: 36.7 -> 21.0 ms, ~10 % over the channels
    alone)."""
    dtype, arrays, per_point, size = _soa_inputs(P, n, eye, orthographic, dtype)

    def block(*xs):
        P, n, E, ortho = _unpack(xs, eye, orthographic, per_point)
        channels = _shade_points(
            P, n, E, ortho, material, lights, light_model, dtype, spot_smoothing, xs[0].shape
        )
        return (_interleave(channels),) if rows else channels

    out = _blocked(block, arrays, size, PARALLEL_BLOCK if size >= PARALLEL_POINTS else BLOCK)
    return out[0] if rows else out


def shade_basis_soa(
    P,
    n,
    material: Material,
    lights: Sequence[Light],
    light_model: LightModel = LightModel(),
    *,
    orthographic=False,
    spot_smoothing=None,
    eye=None,
    dtype=None,
    channels: bool = False,
    geometry=None,
):
    """The colour `shade_soa` gives, split into what the colours multiply:
    (constant (3,), colours (T, 3), factors: T arrays (N,)) with each channel k

        c_k = constant_k + sum_t factors[t] colours[t, k]    (then clamped, if GL clamps:
                                                              `basis_channel`)

    `colours` are products of a material and a light colour, `constant` the emission and
    the ambient terms no factor scales; neither depends on the points, and the colours
    enter nowhere else: the basis images of the colours' Jacobian, from one pass.
    `channels`: also the colour itself, as `shade_soa` gives it (r, g, b), from the same
    pass: (constant, colours, factors, channels).  `geometry`: per light, its geometry at
    the points (a dict of (N,) arrays: `light_geometry`), or None where it is computed
    here.  Arguments as for `shade_soa`."""
    dtype, arrays, per_point, size = _soa_inputs(P, n, eye, orthographic, dtype)
    geometry = [None] * len(lights) if geometry is None else list(geometry)
    given = [(j, sorted(g)) for j, g in enumerate(geometry) if g is not None]
    inputs = len(arrays)
    arrays = arrays + [jnp.asarray(geometry[j][k], dtype) for j, keys in given for k in keys]

    constant, colours = basis_colours(
        material, lights, light_model, orthographic=orthographic, dtype=dtype
    )

    def block(*xs):
        P, n, E, ortho = _unpack(xs[:inputs], eye, orthographic, per_point)
        parts, rest = list(geometry), iter(xs[inputs:])
        for j, keys in given:
            parts[j] = {k: next(rest) for k in keys}
        constant, scaled = _terms(
            P, n, E, ortho, material, lights, light_model, dtype, spot_smoothing, parts
        )
        factors = tuple(jnp.broadcast_to(f, xs[0].shape) for f, _ in scaled)
        if not channels:
            return factors
        return factors + _channels(constant, scaled, light_model, xs[0].shape)

    T = colours.shape[0]
    if not (T or channels):
        out = ()
    elif lights and all(g is not None for g in geometry):
        # Every light's geometry given: a point's work is a few products and powers, with
        # no intermediate worth keeping in cache, so no blocks (and no loop for a caller's
        # derivatives to trace twice).
        out = tuple(block(*arrays))
    else:
        out = tuple(_blocked(block, arrays, size))
    return (constant, colours, out[:T], out[T:]) if channels else (constant, colours, out)


def _shade_points(
    P, n, E, orthographic, material, lights, light_model, dtype, spot_smoothing, shape
):
    """The channels (r, g, b), each of `shape`, of the points P, normals n and eye vectors
    E (or None: GL's), all tuples of arrays."""
    constant, scaled = _terms(
        P, n, E, orthographic, material, lights, light_model, dtype, spot_smoothing
    )
    if _cheap(lights, light_model, E) or not any(jnp.ndim(f) for f, _ in scaled):
        return _channels(constant, scaled, light_model, shape)
    return _looped_channels(constant, scaled, light_model, shape, dtype)


def _looped_channels(constant, scaled, light_model: LightModel, shape, dtype):
    """`_channels`, one channel per iteration of a loop.  XLA:CPU copies a chain of cheap
    operations that several fusions use into each of them: the three channels side by
    side computed the lighting's cheap terms (the attenuation, the spot's cone, n . VP)
    once in each channel's fusion; a loop's body reads the factors, computed once (10^6
    points, one spotlight, local viewer: float32 62 -> 42 ms, float64 183 -> 144 ms, the
    values bitwise equal).  Not for `shade_basis_soa`'s channels: the fit's products
    linearise them, and JAX traces a loop's derivative twice (0.1 s more lowering, the
    products no faster)."""
    factors = [jnp.broadcast_to(f, shape) for f, _ in scaled]
    table = jnp.stack([jnp.asarray(col, dtype) for _, col in scaled], axis=1)  # (3, T)
    constant = jnp.asarray(constant, dtype)

    def channel(k, out):
        colours = [table[k, t] for t in range(len(factors))]
        value = basis_channel(constant[k], colours, factors, light_model)
        return jax.lax.dynamic_update_index_in_dim(out, value, k, 0)

    out = jax.lax.fori_loop(0, 3, channel, jnp.zeros((3, *shape), dtype))
    return out[0], out[1], out[2]


def _channels(constant, scaled, light_model: LightModel, shape):
    """The channels (r, g, b), each of `shape`, of `_terms`' (constant, scaled)."""
    colours, factors = [col for _, col in scaled], [f for f, _ in scaled]
    return tuple(
        jnp.broadcast_to(
            basis_channel(constant[k], [col[k] for col in colours], factors, light_model), shape
        )
        for k in range(3)
    )


def basis_channel(constant, colours, factors, light_model: LightModel):
    """One channel from `shade_basis_soa`'s split: constant + sum_t factors[t] colours[t]
    (in that order), clamped to [0, 1] when `light_model.clamp` (GL's rule; its derivative
    is 0 outside, 1/2 on the edge).  `constant` and each colour are that channel's
    scalars, each factor (N,) (or a scalar)."""
    value = constant
    for f, colour in zip(factors, colours):
        value = value + f * colour
    if light_model.clamp:
        value = jnp.minimum(jnp.maximum(value, 0), 1)
    return value


def _shade_rows(P, n, E, orthographic, material, lights, light_model, dtype, spot_smoothing):
    """`_shade_points` as one (N, 3) array, built by broadcasting each per-point factor
    against its colour row (no rows stacked: for scenes whose per-point work is cheap, XLA
    fuses all of it into one pass that writes the (N, 3) result)."""
    constant, scaled = _terms(
        P, n, E, orthographic, material, lights, light_model, dtype, spot_smoothing
    )
    value = jnp.reshape(constant, (1, 3))
    for factor, colour in scaled:
        value = value + jnp.reshape(factor, (-1, 1)) * jnp.reshape(colour, (1, 3))
    if light_model.clamp:
        value = jnp.minimum(jnp.maximum(value, 0), 1)
    return jnp.broadcast_to(value, (jnp.shape(P[0])[0], 3))


def _terms(
    P, n, E, orthographic, material, lights, light_model, dtype, spot_smoothing, geometry=None
):
    """(constant (3,), [(factor, colour (3,)), ...]): the colour is constant + the sum of
    factor * colour, each factor per point; a light's `geometry` given (not None) is not
    computed from the points."""
    constant, colours = _colours(material, lights, light_model, orthographic, dtype)
    if E is None:
        if light_model.local_viewer:
            E = _normalize(tuple(-x for x in P))[0]
        else:
            E = (jnp.zeros((), dtype), jnp.zeros((), dtype), jnp.ones((), dtype))
    factors = []
    for light, g in zip(lights, geometry or [None] * len(lights), strict=True):
        if g is None:
            factors += _light(
                P, n, E, material, light, light_model, orthographic, dtype, spot_smoothing
            )
        elif _lit(material, light, light_model, orthographic):
            model, smoothing = light_model, spot_smoothing
            factors += _factors(g, material, light, model, orthographic, dtype, smoothing)
    return constant, list(zip(factors, colours, strict=True))


def _cheap(lights, light_model, eye) -> bool:
    """Whether no per-point intermediate needs a root, log or exp that several others use:
    every light concretely directional and the eye direction constant.  Then XLA fuses the
    whole equation into one pass, and blocking would only add copies."""
    return (
        eye is None
        and not light_model.local_viewer
        and all(
            is_concrete(li.position) and float(np.asarray(li.position)[3]) == 0 for li in lights
        )
    )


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
    if not isinstance(orthographic, (bool, np.bool_)):
        orthographic = jnp.reshape(jnp.asarray(orthographic), (-1,))
    columns = lambda a: (a[:, 0], a[:, 1], a[:, 2])  # noqa: E731
    E = None if eye is None else columns(jnp.asarray(eye).astype(dtype))
    if _cheap(lights, light_model, eye):
        return _shade_rows(
            columns(P),
            columns(n),
            E,
            orthographic,
            material,
            lights,
            light_model,
            dtype,
            spot_smoothing,
        )
    return _shade_blocked(
        columns(P), columns(n), material, lights, light_model, orthographic, spot_smoothing, E,
        dtype, True,
    )  # fmt: skip


def _interleave(channels):
    """(N, 3) from three (N,) channels.  The barrier keeps XLA from fusing the lighting
    into the interleaving copy, where it would run once per output element, unvectorised."""
    return jnp.stack(jax.lax.optimization_barrier(tuple(channels))).T
