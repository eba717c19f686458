"""`Record`: immutable records that are JAX pytrees, as equinox's `Module` makes them, but
built on the standard library's dataclasses and `jax.tree_util` alone.

A fit whose compiled programs are kept (`fitters._programs`) traces nothing, so it need
not import equinox, whose import (~0.3 s here) is a tenth of such a fit.  equinox is still
what the tracing code uses (optimistix is built on it); these records only carry a fit's
arrays and settings.

A subclass is a frozen dataclass: its fields are the tree's children, except those made
with `field(static=True)`, which are part of the tree's structure (hashable, compared by
value: they key a compiled program).  `field(converter=f)` converts the value given to
the constructor; a method `__check_init__` runs after the conversions, to check them.
Rebuilding a tree (`jax.tree.map`, tracing) bypasses both: its leaves may be anything.
Equality and hashing follow equinox's: equal structure and equal leaves; the hash of the
leaves.
"""

from __future__ import annotations

import copy
import dataclasses
import functools

import jax
import numpy as np

__all__ = ["Record", "combine", "field", "filter_jit", "is_array", "partition", "replace"]


def field(*, static: bool = False, converter=None, **kwargs):
    """A dataclass field of a `Record`: `static` ones are part of the tree's structure,
    `converter` converts the constructor's value."""
    metadata = {"static": static, "converter": converter}
    return dataclasses.field(metadata=metadata, **kwargs)


class Record:
    """The base of invlight's and fitters' pytree records (see the module's docstring)."""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        dataclasses.dataclass(frozen=True, eq=False)(cls)
        fields = dataclasses.fields(cls)
        children = tuple(f.name for f in fields if not f.metadata.get("static"))
        static = tuple(f.name for f in fields if f.metadata.get("static"))
        cls._converters = tuple(
            (f.name, f.metadata["converter"]) for f in fields if f.metadata.get("converter")
        )

        def flatten_with_keys(x):
            keyed = [(jax.tree_util.GetAttrKey(n), getattr(x, n)) for n in children]
            return keyed, tuple(getattr(x, n) for n in static)

        def flatten(x):
            return [getattr(x, n) for n in children], tuple(getattr(x, n) for n in static)

        def unflatten(aux, leaves):
            out = object.__new__(cls)
            for name, value in zip(children, leaves):
                object.__setattr__(out, name, value)
            for name, value in zip(static, aux):
                object.__setattr__(out, name, value)
            return out

        jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)

    def __post_init__(self):
        for name, convert in self._converters:
            object.__setattr__(self, name, convert(getattr(self, name)))
        check = getattr(self, "__check_init__", None)
        if check is not None:
            check()

    def __eq__(self, other):
        if type(self) is not type(other):
            return NotImplemented
        a, tree_a = jax.tree.flatten(self)
        b, tree_b = jax.tree.flatten(other)
        return tree_a == tree_b and all(_equal(x, y) for x, y in zip(a, b))

    def __hash__(self):
        return hash(tuple(jax.tree.leaves(self)))


def _equal(x, y) -> bool:
    if is_array(x) or is_array(y):
        if isinstance(x, jax.core.Tracer) or isinstance(y, jax.core.Tracer):
            return x is y
        return np.shape(x) == np.shape(y) and bool(np.all(np.asarray(x) == np.asarray(y)))
    return bool(x == y)


def replace(record, **changes):
    """`record` with the fields `changes` replaced, as given (no conversion, no check:
    as a rebuilt tree, so the values may be tracers)."""
    out = copy.copy(record)
    for name, value in changes.items():
        object.__setattr__(out, name, value)
    return out


def is_array(x) -> bool:
    """Whether `x` is an array leaf (NumPy's or JAX's, tracers included)."""
    return isinstance(x, (np.ndarray, np.generic, jax.Array))


def partition(tree):
    """(`tree` with only its array leaves, `tree` with only the others): None elsewhere."""
    leaves, treedef = jax.tree.flatten(tree)
    arrays = [x if is_array(x) else None for x in leaves]
    rest = [None if is_array(x) else x for x in leaves]
    return treedef.unflatten(arrays), treedef.unflatten(rest)


def combine(arrays, rest):
    """The tree that `partition` split."""
    is_none = lambda x: x is None  # noqa: E731
    a, treedef = jax.tree.flatten(arrays, is_leaf=is_none)
    b = jax.tree.leaves(rest, is_leaf=is_none)
    return treedef.unflatten([x if x is not None else y for x, y in zip(a, b)])


def filter_jit(fn):
    """equinox's `filter_jit` of `fn` (non-array leaves static), equinox imported at the
    first call, which traces anyway."""

    @functools.cache
    def jitted():
        import equinox as eqx

        return eqx.filter_jit(fn)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        return jitted()(*args, **kwargs)

    return call
