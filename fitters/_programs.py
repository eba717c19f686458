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

Compiling runs on a worker thread (XLA releases the GIL): `Program.prepare` traces now and
returns, so that a first fit compiles its products and its solver's step side by side.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import sys
import threading
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np

from invlight import InvlightError, cache_folder, source_digest, write_atomically
from invlight.pytree import combine, is_array, partition

__all__ = ["Program", "program", "warm_up"]

KEEP = 256  # programs kept in the folder; the oldest are removed beyond this
_SOURCES = ("invlight", "fitters")
# Compiles side by side: XLA:CPU compiles a program on one core.
_COMPILER = ThreadPoolExecutor(max_workers=2, thread_name_prefix="invlight-compile")


class Program:
    """`fn(residuals, *args)` compiled per structure: `residuals` static, described by its
    `key()` (a `Residuals`, or a solver: `LeastSquares`), `args` pytrees whose arrays are
    the program's inputs; it returns a pytree of plain containers (tuples, lists) of
    arrays.  Calls with the structure of an earlier call run its compiled program."""

    def __init__(self, fn):
        self.fn = fn
        self.name = fn.__name__
        # key -> (the exported program, the Future of its compiled code), the 64 newest
        self._compiled: OrderedDict = OrderedDict()
        self._recent: OrderedDict = OrderedDict()  # call structure -> (residuals, entry), 8
        self._lock = threading.Lock()  # (fits in threads of one process share the memos)
        functools.update_wrapper(self, fn)

    def __call__(self, residuals, *args):
        leaves, compiled = self.compiled(residuals, *args)
        return compiled(*leaves)

    def compiled(self, residuals, *args):
        """(the arrays of `args`, the program that takes them), built on first use.
        Arrays may be NumPy's (the program puts them on the device)."""
        leaves, future = self.prepare(residuals, *args)
        try:
            return leaves, future.result()
        except Exception:  # (not an interrupt: the compile goes on, and is kept)
            self._forget(future)
            raise

    def prepare(self, residuals, *args) -> tuple[list, Future]:
        """(the arrays of `args`, the program that takes them as a Future): traced (or
        loaded) and lowered now, compiled on a worker thread."""
        leaves, entry = self._entry(residuals, args)
        if entry[1] is None:
            # Lowered here: JAX's settings (x64) are the calling thread's.
            lowered = jax.jit(entry[0].call).lower(*leaves)
            with self._lock:
                if entry[1] is None:
                    entry[1] = _COMPILER.submit(lowered.compile)
        return leaves, entry[1]

    def output_shapes(self, residuals, *args):
        """The shapes and dtypes of what the program returns for `args` (a pytree of
        `jax.ShapeDtypeStruct`), from its traced or loaded program: nothing is compiled or
        run."""
        _, (exported, _) = self._entry(residuals, args)
        return jax.tree.unflatten(exported.out_tree, exported.out_avals)

    def _entry(self, residuals, args):
        """(the arrays of `args`, [the exported program, the Future of its compiled code,
        None until `prepare`]).
        The program of an earlier call is found by its residual object (kept alive with
        the entry, so that its id stays its own), the arguments' structure, their
        non-array leaves and the arrays' shapes and dtypes: no hashing of descriptions per
        call."""
        flat, treedef = jax.tree.flatten(args)
        arrays = [is_array(x) for x in flat]
        leaves = [x for x, a in zip(flat, arrays) if a]
        fast = (
            id(residuals),
            treedef,
            tuple(arrays),
            tuple(x for x, a in zip(flat, arrays) if not a),
            tuple((x.shape, np.dtype(x.dtype)) for x in leaves),
            jax.config.jax_enable_x64,
        )
        with self._lock:
            found = self._recent.get(fast)
        if found is None:
            dynamic, static = partition(args)
            d_treedef = jax.tree.structure(dynamic)
            key = self.key(residuals, static, d_treedef, leaves)
            with self._lock:
                entry = self._compiled.get(key)
            if entry is None:
                entry = [self._exported(key, residuals, static, d_treedef, leaves), None]
            found = (residuals, entry)
            with self._lock:
                _put(self._compiled, key, entry)
                _put(self._recent, fast, found, size=8)  # (each holds its residual, a scene)
        return leaves, found[1]

    def _forget(self, future: Future) -> None:
        """Drop a program whose compile failed, so that a later call tries again."""
        with self._lock:
            for key in [k for k, (_, f) in self._compiled.items() if f is future]:
                del self._compiled[key]
            for key in [k for k, (_, (_, f)) in self._recent.items() if f is future]:
                del self._recent[key]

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
        folder = cache_folder("programs")
        path = None if folder is None else folder / f"{self.name}-{key}.jaxexport"
        if path is not None and path.exists():
            try:
                return jax.export.deserialize(bytearray(path.read_bytes()))
            except Exception as e:  # noqa: BLE001 - any unreadable entry is traced anew
                path.unlink(missing_ok=True)
                print(f"warning: {path}: unreadable ({e}); removed, tracing anew", file=sys.stderr)

        def flat(*xs):
            return self.fn(residuals, *combine(jax.tree.unflatten(treedef, xs), static))

        shapes = [jax.ShapeDtypeStruct(np.shape(x), x.dtype) for x in leaves]
        exported = jax.export.export(jax.jit(flat))(*shapes)
        if path is not None:
            _keep(path, exported.serialize())
        return exported


@functools.cache
def warm_up() -> None:
    """Start, on a worker thread, what the first lowering of a program waits for: on the
    CPU, jaxlib initialises its LAPACK (for any `jax.export` program) from scipy.linalg,
    an import of 0.2-0.3 s that the caller's reading of its inputs can hide (`fit` calls
    this first; the `invlight` command before it reads the scene)."""
    if jax.default_backend() == "cpu":
        _COMPILER.submit(importlib.import_module, "scipy.linalg")


def _put(cache: OrderedDict, key, value, size: int = 64) -> None:
    cache[key] = value
    cache.move_to_end(key)
    while len(cache) > size:
        cache.popitem(last=False)


def program(fn):
    """The decorator: `fn` as a `Program`."""
    return Program(fn)


def _keep(path: Path, data: bytes) -> None:
    """Write `data` to `path`; drop the oldest programs beyond KEEP.  A folder that cannot
    be written is only not used (JAX's cache reports it)."""
    try:
        write_atomically(path, lambda tmp: tmp.write_bytes(data))
        entries = sorted(path.parent.glob("*.jaxexport"), key=lambda p: p.stat().st_mtime)
        for old in entries[:-KEEP]:
            old.unlink(missing_ok=True)
    except (InvlightError, OSError):
        pass


@functools.cache
def _environment() -> str:
    """What every program depends on beyond its arguments: the source code of invlight
    and fitters, the versions of what traces it, the backend, the x64 switch."""
    versions = ("jax", "jaxlib", "equinox")
    return f"{source_digest(_SOURCES, versions)} {jax.default_backend()}"
