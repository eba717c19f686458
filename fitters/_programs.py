"""A fit's large compiled functions, traced once per structure and kept.

Tracing and lowering the Gauss-Newton products (`Residuals.gauss_newton`) costs ~0.6 s,
more than a fit's whole solve on small sets, and JAX's persistent compilation cache does
not save it: that cache stores compiled code, keyed by the lowered program, which has to
be traced first.  So when that cache is on (`jax_compilation_cache_dir`: the `invlight`
command turns it on, see invlight's `_cache`), the lowered program itself is kept beside
it, in `programs/`, as a `jax.export` artifact; a later process with the same structure
loads it (a few ms) and the compiled code comes from JAX's cache.

What a trace depends on makes the key (`Program.key`): invlight's and fitters' source,
the versions of jax, jaxlib and equinox, the backend; the residual's records (the scene's
material, lights and light model: what is not free is baked into the program), its free
parameters and loss; and the structure, shapes and dtypes of the arrays.  The same key
means the same program.  An unreadable entry is removed and traced anew (one warning); a
folder that cannot be written is only not used.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import sys
from collections import OrderedDict
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

import invlight
from invlight import write_atomically

__all__ = ["Program", "program"]

KEEP = 256  # programs kept in the folder; the oldest are removed beyond this
_SOURCES = ("invlight", "fitters")


class Program:
    """`fn(residuals, *args)` compiled per structure: `residuals` a `Residuals` (static:
    described by `Residuals.key`), `args` pytrees whose arrays are the program's inputs.
    Calls with the structure of an earlier call run its compiled program."""

    def __init__(self, fn):
        self.fn = fn
        self.name = fn.__name__
        self._compiled: OrderedDict = OrderedDict()  # key -> compiled, the 64 newest
        functools.update_wrapper(self, fn)

    def __call__(self, residuals, *args):
        leaves, compiled = self.compiled(residuals, *args)
        return compiled(*leaves)

    def compiled(self, residuals, *args):
        """(the arrays of `args`, the program that takes them), built on first use."""
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree.flatten(dynamic)
        key = self.key(residuals, static, treedef, leaves)
        found = self._compiled.get(key)
        if found is None:
            exported = self._exported(key, residuals, static, treedef, leaves)
            found = jax.jit(exported.call).lower(*leaves).compile()
            self._compiled[key] = found
            while len(self._compiled) > 64:
                self._compiled.popitem(last=False)
        else:
            self._compiled.move_to_end(key)
        return leaves, found

    def key(self, residuals, static, treedef, leaves) -> str:
        s_leaves, s_treedef = jax.tree.flatten(static, is_leaf=lambda x: x is None)
        parts = (
            self.name,
            _environment(),
            f"x64 {jax.config.jax_enable_x64}",
            residuals.key(),
            str(treedef),
            str(s_treedef),
            repr([x for x in s_leaves if x is not None]),
            repr([(np.shape(x), str(x.dtype)) for x in leaves]),
        )
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:40]

    def _exported(self, key, residuals, static, treedef, leaves):
        folder = _folder()
        path = None if folder is None else folder / f"{self.name}-{key}.jaxexport"
        if path is not None and path.exists():
            try:
                return jax.export.deserialize(bytearray(path.read_bytes()))
            except Exception as e:  # noqa: BLE001 - any unreadable entry is traced anew
                path.unlink(missing_ok=True)
                print(f"warning: {path}: unreadable ({e}); removed, tracing anew", file=sys.stderr)

        def flat(*xs):
            return self.fn(residuals, *eqx.combine(jax.tree.unflatten(treedef, xs), static))

        shapes = [jax.ShapeDtypeStruct(np.shape(x), x.dtype) for x in leaves]
        exported = jax.export.export(jax.jit(flat))(*shapes)
        if path is not None:
            _keep(path, exported.serialize())
        return exported


def program(fn) -> Program:
    """The decorator: `fn` as a `Program`."""
    return Program(fn)


def _folder() -> Path | None:
    """The programs' folder, beside JAX's compilation cache; None when that is off."""
    where = jax.config.jax_compilation_cache_dir
    if not where or not jax.config.jax_enable_compilation_cache:
        return None
    return Path(where) / "programs"


def _keep(path: Path, data: bytes) -> None:
    """Write `data` to `path`; drop the oldest programs beyond KEEP.  A folder that cannot
    be written is only not used (JAX's cache reports it)."""
    try:
        write_atomically(path, lambda tmp: tmp.write_bytes(data))
        entries = sorted(path.parent.glob("*.jaxexport"), key=lambda p: p.stat().st_mtime)
        for old in entries[:-KEEP]:
            old.unlink(missing_ok=True)
    except (invlight.InvlightError, OSError):
        pass


@functools.cache
def _environment() -> str:
    """What every program depends on beyond its arguments: the source code of invlight
    and fitters, the versions of what traces it, the backend, the x64 switch."""
    digest = hashlib.sha256()
    for package in _SOURCES:
        root = Path(sys.modules[package].__file__).parent
        for f in sorted(root.rglob("*.py")):
            digest.update(f.relative_to(root).as_posix().encode())
            digest.update(f.read_bytes())
    versions = [importlib.metadata.version(p) for p in ("jax", "jaxlib", "equinox")]
    return f"{digest.hexdigest()} {versions} {jax.default_backend()}"
