"""Free parameters: one flat vector of unconstrained numbers <-> the scene's records.

Each free scalar is named as in FIT.json (`lights.0.attenuation[1]`, `material.shininess`)
and fitted through a smooth transform of GL's range, lmfit-style, so the solver never sees
a bound and the ends of each range are reached at finite values:

- one-sided (colours, attenuation >= 0):  v = lo + (sqrt(u^2 + 1) - 1)
- two-sided (shininess, exponent in [0, 128]; cutoff in [0, 90]):  v = lo + (hi - lo)(1 + sin u)/2
- unbounded (positions, directions):  v = u
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from invlight import InvlightError
from invlight._scene import FREE_FIELDS, check_free

__all__ = ["Parameter", "expand", "records", "to_unconstrained", "to_value"]

_BOUNDS = {
    "shininess": (0.0, 128.0),
    "spot_exponent": (0.0, 128.0),
    "spot_cutoff": (0.0, 90.0),
    "position": (-math.inf, math.inf),
    "spot_direction": (-math.inf, math.inf),
}


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One free scalar: where it lives in the scene and its range."""

    group: str  # "material.diffuse", "lights.0.attenuation", "light_model.ambient"
    index: int | None  # component of a vector field; None for a scalar field
    lo: float
    hi: float

    @property
    def name(self) -> str:
        return self.group if self.index is None else f"{self.group}[{self.index}]"

    @property
    def field(self) -> str:
        return self.group.rsplit(".", 1)[1]

    @property
    def light(self) -> int | None:
        parts = self.group.split(".")
        return int(parts[1]) if parts[0] == "lights" else None


def _record(scene, group: str):
    parts = group.split(".")
    if parts[0] == "material":
        return scene.material
    if parts[0] == "light_model":
        return scene.light_model
    return scene.lights[int(parts[1])]


def group_value(scene, group: str) -> np.ndarray:
    return np.asarray(getattr(_record(scene, group), group.rsplit(".", 1)[1]), np.float64)


def expand(scene, groups) -> list[Parameter]:
    """The free scalars of `groups` (names from scene.json's `free`), in order."""
    groups = check_free(groups, len(scene.lights))
    out = []
    for group in groups:
        field = group.rsplit(".", 1)[1]
        lo, hi = _BOUNDS.get(field, (0.0, math.inf))
        value = group_value(scene, group)
        if field == "spot_cutoff" and float(value) == 180.0:
            raise InvlightError(
                f"free: {group} is 180 (not a spotlight); give a starting cutoff in [0, 90] "
                "to fit it"
            )
        indices = [None] if value.ndim == 0 else range(value.size)
        out += [Parameter(group, i, lo, hi) for i in indices]
    return out


COLOUR_FIELDS = ("ambient", "diffuse", "specular", "emission")


def to_value(u, p: Parameter):
    """The parameter's value at unconstrained u (NumPy in, NumPy out; JAX in, JAX out)."""
    xp = jnp if isinstance(u, jax.Array) else np
    if p.lo == -math.inf:
        return u
    if p.hi == math.inf:
        return p.lo + (xp.sqrt(u * u + 1) - 1)
    return p.lo + (p.hi - p.lo) * (1 + xp.sin(u)) / 2


def dvalue_du(u: float, p: Parameter) -> float:
    """d to_value / du at u."""
    if p.lo == -math.inf:
        return 1.0
    if p.hi == math.inf:
        return u / math.sqrt(u * u + 1)
    return (p.hi - p.lo) * math.cos(u) / 2


def to_unconstrained(v: float, p: Parameter) -> float:
    """The u whose value is v.  A value on a bound is moved 1e-3 of the way in: there the
    transform is flat and a solver could not leave it."""
    if p.lo == -math.inf:
        return float(v)
    if p.hi == math.inf:
        s = max(float(v) - p.lo, 1e-3)
        return math.sqrt((s + 1) ** 2 - 1)
    t = (float(v) - p.lo) / (p.hi - p.lo)
    t = min(max(t, 1e-3), 1 - 1e-3)
    return math.asin(2 * t - 1)


def records(scene, params: list[Parameter], values):
    """(material, lights, light_model) with the free scalars set to `values` (an array or
    a sequence of scalars, traced or not); every other value stays the scene's own,
    concrete, so shading still specialises."""
    material, lights, model = scene.material, list(scene.lights), scene.light_model
    dtype = values.dtype if hasattr(values, "dtype") else jnp.result_type(*values)
    by_group: dict[str, list[tuple[int | None, object]]] = {}
    for k, p in enumerate(params):
        by_group.setdefault(p.group, []).append((p.index, values[k]))
    for group, entries in by_group.items():
        base = jnp.asarray(group_value(scene, group), dtype)
        if entries[0][0] is None:
            new = entries[0][1]
        else:
            new = base.at[jnp.array([i for i, _ in entries])].set(
                jnp.stack([v for _, v in entries])
            )
        kind, field = group.split(".")[0], group.rsplit(".", 1)[1]
        if kind == "material":
            material = eqx.tree_at(lambda r: getattr(r, field), material, new)
        elif kind == "light_model":
            model = eqx.tree_at(lambda r: getattr(r, field), model, new)
        else:
            i = int(group.split(".")[1])
            lights[i] = eqx.tree_at(lambda r: getattr(r, field), lights[i], new)
    return material, lights, model


def jacobian_blocks(params) -> tuple[tuple[int, ...], ...]:
    """The parameters' indices split into colours, which enter the shading only at its
    last products, and the rest (shininess, attenuation, the spot): differentiated
    separately, a colour's tangent never passes through the lighting terms."""
    colour = tuple(k for k, p in enumerate(params) if p.field in COLOUR_FIELDS)
    rest = tuple(k for k in range(len(params)) if k not in colour)
    return tuple(b for b in (colour, rest) if b)


def all_groups(scene) -> list[str]:
    """Every group `--free auto` considers: all colours, and what the lights use."""
    groups = [f"material.{f}" for f in FREE_FIELDS["material"]] + ["light_model.ambient"]
    for i, light in enumerate(scene.lights):
        groups += [f"lights.{i}.{f}" for f in ("ambient", "diffuse", "specular")]
        positional = float(np.asarray(light.position)[3]) != 0
        if positional:
            groups.append(f"lights.{i}.attenuation")
        if float(np.asarray(light.spot_cutoff)) != 180:
            groups += [f"lights.{i}.spot_cutoff", f"lights.{i}.spot_exponent"]
    return groups
