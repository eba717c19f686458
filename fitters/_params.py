"""Free parameters: one flat vector of unconstrained numbers <-> the scene's records.

Each free scalar is a `Parameter`, named as in FIT.json (`lights.0.attenuation[1]`,
`material.shininess`), which owns everything about itself: where it lives in the scene
(`get`, `with_value`), GL's range, and the smooth transform of that range it is fitted
through, lmfit-style, so the solver never sees a bound and the ends of each range are
reached at finite values:

- one-sided (colours, attenuation >= 0):  v = lo + (sqrt(u^2 + 1) - 1)
- two-sided (shininess, exponent in [0, 128]; cutoff in [0, 90]):  v = lo + (hi - lo)(1 + sin u)/2
- unbounded (positions, directions):  v = u
"""

from __future__ import annotations

import dataclasses
import math
import re

import jax
import jax.numpy as jnp
import numpy as np

from invlight import FREE_FIELDS, NO_SPOT, RANGES, InvlightError, check_free
from invlight.pytree import replace

__all__ = [
    "COLOUR_FIELDS",
    "Parameter",
    "all_groups",
    "free_parameters",
    "jacobian_blocks",
    "records",
    "with_values",
]

COLOUR_FIELDS = ("ambient", "diffuse", "specular", "emission")
# A parameter's name: its group ("material.diffuse", "lights.0.attenuation",
# "light_model.ambient"), then a component index for a vector field.
_NAME = re.compile(
    r"(?P<group>(?P<kind>material|light_model|lights)(\.(?P<light>\d+))?"
    r"\.(?P<field>[a-z_]+))(\[(?P<index>\d+)\])?"
)


def parse_name(name: str) -> tuple[str, int | None, str, int | None]:
    """(record kind, light index or None, field, component or None) of a parameter or
    group name: the one place a name is taken apart."""
    m = _NAME.fullmatch(name)
    if m is None:
        raise InvlightError(f"parameter name {name!r}: expected e.g. lights.0.attenuation[1]")
    light, index = m["light"], m["index"]
    return (
        m["kind"],
        None if light is None else int(light),
        m["field"],
        (None if index is None else int(index)),
    )


def _record(scene, kind: str, light: int | None):
    if kind == "material":
        return scene.material
    if kind == "light_model":
        return scene.light_model
    return scene.lights[light]


def group_value(scene, group: str) -> np.ndarray:
    """The value of a group (a field of a record) in `scene`, float64."""
    kind, light, field, _ = parse_name(group)
    return np.asarray(getattr(_record(scene, kind, light), field), np.float64)


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One free scalar: where it lives in the scene, GL's range and its transform."""

    group: str  # "material.diffuse", "lights.0.attenuation", "light_model.ambient"
    index: int | None  # component of a vector field; None for a scalar field
    lo: float
    hi: float

    @classmethod
    def named(cls, name: str) -> Parameter:
        """The parameter called `name` (e.g. "lights.0.attenuation[1]")."""
        kind, light, field, index = parse_name(name)
        group = name if index is None else name[: name.index("[")]
        return cls(group, index, *RANGES.get(field, (0.0, math.inf)))

    @property
    def name(self) -> str:
        return self.group if self.index is None else f"{self.group}[{self.index}]"

    @property
    def field(self) -> str:
        return parse_name(self.group)[2]

    @property
    def light(self) -> int | None:
        return parse_name(self.group)[1]

    # --- in the scene ---

    def get(self, scene) -> float:
        """Its value in `scene`."""
        v = group_value(scene, self.group)
        return float(v if self.index is None else v[self.index])

    def with_value(self, scene, v: float):
        """`scene` with this parameter set to v."""
        return with_values(scene, [self], [v])

    # --- the transform ---

    def to_value(self, u):
        """The value at unconstrained u (NumPy in, NumPy out; JAX in, JAX out)."""
        xp = jnp if isinstance(u, jax.Array) else np
        if self.lo == -math.inf:
            return u
        if self.hi == math.inf:
            return self.lo + (xp.sqrt(u * u + 1) - 1)
        return self.lo + (self.hi - self.lo) * (1 + xp.sin(u)) / 2

    def dvalue_du(self, u: float) -> float:
        """d to_value / du at u."""
        if self.lo == -math.inf:
            return 1.0
        if self.hi == math.inf:
            return u / math.sqrt(u * u + 1)
        return (self.hi - self.lo) * math.cos(u) / 2

    def at_bound(self, u: float) -> int | None:
        """-1 or +1 when u is on the lower or upper bound of the range (within 1e-3 of the
        flat point of the transform, where dv/du vanishes), else None."""
        if self.lo == -math.inf:
            return None
        if self.hi == math.inf:
            return -1 if abs(u) < 1e-3 else None
        if abs(math.cos(u)) < 1e-3:
            return -1 if math.sin(u) < 0 else 1
        return None

    def to_unconstrained(self, v: float, nudge: bool = True) -> float:
        """The u whose value is v.  With `nudge` (for starts), a value on a bound is moved
        1e-3 of the way in: there the transform is flat and a solver could not leave it."""
        if self.lo == -math.inf:
            return float(v)
        if self.hi == math.inf:
            s = float(v) - self.lo
            s = max(s, 1e-3) if nudge else max(s, 0.0)
            return math.sqrt((s + 1) ** 2 - 1)
        t = (float(v) - self.lo) / (self.hi - self.lo)
        t = min(max(t, 1e-3), 1 - 1e-3) if nudge else min(max(t, 0.0), 1.0)
        return math.asin(2 * t - 1)


def free_parameters(scene, groups=None, hold=()) -> list[Parameter]:
    """The free scalars of `groups` (names as in scene.json's `free`; default the scene's
    own), in order, without the single scalars named in `hold`."""
    groups = check_free(scene.free if groups is None else groups, len(scene.lights))
    out = []
    for group in groups:
        value = group_value(scene, group)
        if parse_name(group)[2] == "spot_cutoff" and float(value) == NO_SPOT:
            raise InvlightError(
                f"free: {group} is 180 (not a spotlight); give a starting cutoff in [0, 90] "
                "to fit it"
            )
        names = [group] if value.ndim == 0 else [f"{group}[{i}]" for i in range(value.size)]
        out += [Parameter.named(n) for n in names if n not in set(hold)]
    return out


def records(scene, params: list[Parameter], values):
    """(material, lights, light_model) with the free scalars set to `values` (an array or
    a sequence of scalars, traced or not; a NumPy array: NumPy records); every other value
    stays the scene's own, concrete, so shading still specialises."""
    material, lights, model = scene.material, list(scene.lights), scene.light_model
    xp = np if isinstance(values, np.ndarray) else jnp
    dtype = values.dtype if hasattr(values, "dtype") else jnp.result_type(*values)
    by_group: dict[str, list[tuple[int | None, object]]] = {}
    for k, p in enumerate(params):
        by_group.setdefault(p.group, []).append((p.index, values[k]))
    for group, entries in by_group.items():
        base = group_value(scene, group)
        if entries[0][0] is None:
            new = entries[0][1]
        else:  # the free components, and the scene's values of the others (constants)
            free = dict(entries)
            new = xp.stack([xp.asarray(free.get(i, base[i]), dtype) for i in range(base.size)])
        kind, light, field, _ = parse_name(group)
        if kind == "material":
            material = replace(material, **{field: new})
        elif kind == "light_model":
            model = replace(model, **{field: new})
        else:
            lights[light] = replace(lights[light], **{field: new})
    return material, lights, model


def with_values(scene, params, values):
    """`scene` with the given parameters set, concretely (NumPy float64)."""
    material, lights, light_model = records(scene, list(params), np.asarray(values, np.float64))
    to_np = lambda t: jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), t)  # noqa: E731
    return scene.replace(
        material=to_np(material),
        lights=tuple(to_np(li) for li in lights),
        light_model=to_np(light_model),
    )


def jacobian_blocks(params) -> tuple[tuple[tuple[int, ...], tuple[int | None, ...]], ...]:
    """The parameters' indices split into the colours, which enter the shading only at
    its last products, and the rest (shininess, attenuation, the spot): differentiated
    separately, a colour's tangent never passes through the lighting terms.  With each
    block, the one colour channel each of its parameters reaches (None: all three)."""
    colour = tuple(k for k, p in enumerate(params) if p.field in COLOUR_FIELDS)
    rest = tuple(k for k in range(len(params)) if k not in colour)
    blocks = ((colour, tuple(params[k].index for k in colour)), (rest, (None,) * len(rest)))
    return tuple(b for b in blocks if b[0])


def all_groups(scene) -> list[str]:
    """Every group `--free auto` considers: all colours, and what the lights use."""
    groups = [f"material.{f}" for f in FREE_FIELDS["material"]] + ["light_model.ambient"]
    for i, light in enumerate(scene.lights):
        groups += [f"lights.{i}.{f}" for f in ("ambient", "diffuse", "specular")]
        positional = float(np.asarray(light.position)[3]) != 0
        if positional:
            groups.append(f"lights.{i}.attenuation")
        if float(np.asarray(light.spot_cutoff)) != NO_SPOT:
            groups += [f"lights.{i}.spot_cutoff", f"lights.{i}.spot_exponent"]
    return groups
