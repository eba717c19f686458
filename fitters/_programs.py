"""A fit's large compiled functions, traced once per structure and kept.

Tracing and lowering the Gauss-Newton products (`Residuals.gauss_newton`) costs ~0.6 s,
more than a fit's whole solve on small sets, and JAX's persistent compilation cache does
not save it: that cache stores compiled code, keyed by the lowered program, which has to
be traced first.  So when that cache is on (`jax_compilation_cache_dir`: the `invlight`
command turns it on, see invlight's `_cache`), the lowered program itself is kept beside
it, in `programs/`, as a `jax.export` artifact, and with it the executable of its fresh
compile (`<name>-<key>-<machine>.xla`); a later process with the same structure loads
the program (a few ms) and runs the executable without lowering anything (or, where none
was kept, compiles it from JAX's cache).

What a trace depends on makes the key (`Program.key`): invlight's and fitters' source,
the versions of jax, jaxlib and equinox, the backend; the residual's records (the scene's
material, lights and light model: what is not free is baked into the program, but for
the colours that are neither free nor zero, which are its first inputs, and the free
values, whose starts are not in the key: `Residuals.key`), its free parameters and loss;
and the structure, shapes and dtypes of the arrays.  The same key means the same
program.  An unreadable entry is removed and traced anew (one warning); a
folder that cannot be written is only not used.

Compiling (or reading a kept executable) runs on a worker thread (XLA releases the GIL):
`Program.prepare` traces now and returns, so that a first fit compiles its products and
its solver's step side by side.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import platform
import sys
import threading
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np
from jax.experimental import serialize_executable

from invlight import (
    InvlightError,
    cache_folder,
    initialize_lapack,
    source_digest,
    write_atomically,
)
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
    arrays.  Calls with the structure of an earlier call run its compiled program.

    `small`: a program of small arrays, compiled with `_SMALL`'s options (its compile, not
    its runs, is what costs).  `remember`: how many of the latest results to keep, each
    returned again for a call with the same program and the same inputs (device arrays:
    the same objects; NumPy arrays and scalars: equal values, dtypes and shapes).  A fit
    evaluates its products twice at several points (the start's colours and the first
    step; the last step and the analysis): the program is a pure function, so the kept
    result is the one it would compute."""

    def __init__(self, fn, remember: int = 0, small: bool = False):
        self.fn = fn
        self.name = fn.__name__
        self.remember = remember
        self.small = small
        self._compiled: OrderedDict = OrderedDict()  # key -> _Entry, the 64 newest
        self._recent: OrderedDict = OrderedDict()  # call structure -> (residuals, entry), 8
        self._results: list = []  # (compiled, leaves, result), the `remember` newest last
        self._lock = threading.Lock()  # (fits in threads of one process share the memos)
        functools.update_wrapper(self, fn)

    def __call__(self, residuals, *args):
        leaves, compiled = self.compiled(residuals, *args)
        if not self.remember:
            return compiled(*leaves)
        with self._lock:
            found = next(
                (r for c, x, r in self._results if c is compiled and _same(x, leaves)), None
            )
        if found is not None:
            return found
        result = compiled(*leaves)
        with self._lock:
            self._results = [*self._results, (compiled, leaves, result)][-self.remember :]
        return result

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
        loaded) now; its kept executable read, or the program lowered now and compiled, on
        a worker thread."""
        leaves, entry = self._entry(residuals, args)
        if entry.future is None:
            kept = entry.kept
            if kept is not None and kept.exists():
                x64 = jax.config.jax_enable_x64
                job = functools.partial(_load, kept, entry.exported, leaves, x64, self.small)
            else:
                # Lowered here: JAX's settings (x64) are the calling thread's.
                lowered = jax.jit(entry.exported.call).lower(*leaves)
                job = functools.partial(_compile, lowered, kept, self.small)
            with self._lock:
                if entry.future is None:
                    entry.future = _COMPILER.submit(job)
        return leaves, entry.future

    def output_shapes(self, residuals, *args):
        """The shapes and dtypes of what the program returns for `args` (a pytree of
        `jax.ShapeDtypeStruct`), from its traced or loaded program: nothing is compiled or
        run."""
        exported = self._entry(residuals, args)[1].exported
        return jax.tree.unflatten(exported.out_tree, exported.out_avals)

    def _entry(self, residuals, args):
        """(the arrays of `args`, their program's `_Entry`).  The program of an earlier
        call is found by its residual object (kept alive with the entry, so that its id
        stays its own), the arguments' structure, their non-array leaves and the arrays'
        shapes and dtypes: no hashing of descriptions per call.  A residual's fixed
        colours are inputs too, first (`Residuals.fixed_colours`)."""
        colours = getattr(residuals, "colour_values", None)
        args = (colours() if colours else (), *args)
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
                folder = cache_folder("programs")
                path = None if folder is None else folder / f"{self.name}-{key}.jaxexport"
                entry = _Entry(self._exported(path, residuals, static, d_treedef, leaves), path)
            found = (residuals, entry)
            with self._lock:
                _put(self._compiled, key, entry)
                _put(self._recent, fast, found, size=8)  # (each holds its residual, a scene)
        return leaves, found[1]

    def _forget(self, future: Future) -> None:
        """Drop a program whose compile failed, so that a later call tries again."""
        with self._lock:
            for key in [k for k, e in self._compiled.items() if e.future is future]:
                del self._compiled[key]
            for key in [k for k, (_, e) in self._recent.items() if e.future is future]:
                del self._recent[key]

    def key(self, residuals, static, treedef, leaves) -> str:
        s_leaves, s_treedef = jax.tree.flatten(static, is_leaf=lambda x: x is None)
        parts = (
            self.name,
            f"small {self.small}",  # (its executable's compile options)
            _environment(),
            f"x64 {jax.config.jax_enable_x64}",
            residuals.key(),
            str(treedef),
            str(s_treedef),
            repr([x for x in s_leaves if x is not None]),
            repr([(np.shape(x), str(x.dtype)) for x in leaves]),
        )
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:40]

    def _exported(self, path, residuals, static, treedef, leaves):
        if path is not None and path.exists():
            try:
                return jax.export.deserialize(bytearray(path.read_bytes()))
            except Exception as e:  # noqa: BLE001 - any unreadable entry is traced anew
                path.unlink(missing_ok=True)
                print(f"warning: {path}: unreadable ({e}); removed, tracing anew", file=sys.stderr)

        def flat(*xs):
            colours, *args = combine(jax.tree.unflatten(treedef, xs), static)
            return self.fn(residuals.with_colours(colours) if colours else residuals, *args)

        shapes = [jax.ShapeDtypeStruct(np.shape(x), x.dtype) for x in leaves]
        exported = jax.export.export(jax.jit(flat))(*shapes)
        if path is not None:
            _keep(path, exported.serialize())
        return exported


@dataclasses.dataclass
class _Entry:
    """A program of one key: exported, and its compiled code once `prepare` asks for it."""

    exported: jax.export.Exported
    path: Path | None  # the exported program's file; None: the cache is off
    future: Future | None = None  # of its compiled code

    @property
    def kept(self) -> Path | None:
        """Where its executable is kept, for this machine."""
        if self.path is None:
            return None
        return self.path.with_name(f"{self.path.stem}-{_machine()}.xla")


@functools.cache
def warm_up() -> Future:
    """Start, on a worker thread, what the first lowering of a program, or the first run of
    a kept executable, waits for: on the CPU, jaxlib's LAPACK (the step's Cholesky), which
    JAX initialises from scipy.linalg when it first lowers a linear-algebra operation
    (`invlight.initialize_lapack`); a kept executable is not lowered, and without it would
    call a null function.  `fit` calls this when it has built its problems, just before it
    prepares its programs: the import then runs while the programs are traced or loaded
    and the start evaluates (XLA releases the GIL), not against the reading of the inputs,
    which it slowed (0.2 s of a repeat fit here, none of a first)."""
    if jax.default_backend() != "cpu":
        done: Future = Future()
        done.set_result(None)
        return done
    return _COMPILER.submit(initialize_lapack)


# The executables of programs are kept beside them (`<name>-<key>-<machine>.xla`): a repeat
# loads one without lowering its program or hashing it for JAX's cache (0.1-0.2 s each
# here).  Only a fresh compile is kept: one that JAX read from its own cache serializes
# without its code (jaxlib 0.10: "Function ... not found" when run).
_JAX_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_hits = threading.local()


def _count_hit(event: str, **_) -> None:
    if event == _JAX_CACHE_HIT:
        _hits.count = getattr(_hits, "count", 0) + 1


jax.monitoring.register_event_listener(_count_hit)


# XLA:CPU's options for a program of small arrays (`program(small=True)`: the solver's
# step), whose compile costs far more than its runs: without the fusion emitters and
# LLVM's optimisations the step (14 unknowns) compiles in 0.25-0.36 s against 0.73-0.94
# s and runs as fast (0.7-0.8 ms).  A first fit compiles it beside its products.
_SMALL = {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 0}


def _compile(lowered, kept: Path | None, small: bool = False):
    """`lowered` compiled (with `_SMALL`'s options on the CPU when `small`), and its
    executable kept at `kept` (not when None, nor when JAX's cache gave it)."""
    before = getattr(_hits, "count", 0)
    if small and jax.default_backend() == "cpu":
        try:
            compiled = lowered.compile(compiler_options=_SMALL)
        except jax.errors.JaxRuntimeError:  # (an XLA without these options: "No such ...")
            compiled = lowered.compile()
    else:
        compiled = lowered.compile()
    if kept is not None and getattr(_hits, "count", 0) == before:
        try:
            _keep(kept, serialize_executable.serialize(compiled)[0])
        except Exception:  # noqa: BLE001 - a backend that cannot serialize: only not kept
            pass
    return compiled


def _load(kept: Path, exported, leaves, x64: bool, small: bool = False):
    """The executable kept at `kept` of `exported`'s program for `leaves` (checked at its
    first call: `_Kept`); an unreadable one is removed and the program lowered (with x64
    as the caller had it) and compiled anew (one warning)."""
    anew = functools.partial(_compile_anew, exported, x64=x64, kept=kept, small=small)
    try:
        compiled = serialize_executable.deserialize_and_load(
            kept.read_bytes(), jax.tree.structure((tuple(leaves), {})), exported.out_tree
        )
        return _Kept(compiled, kept, anew)
    except Exception as e:  # noqa: BLE001 - any unreadable entry is compiled anew
        _unreadable(kept, e)
    return anew(leaves)


def _compile_anew(exported, leaves, x64: bool, kept: Path, small: bool = False):
    """`exported`'s program for `leaves`, lowered with x64 as its caller had it (this may
    be another thread) and compiled: what replaces a kept executable that is unusable."""
    with jax.enable_x64(x64):
        return _compile(jax.jit(exported.call).lower(*leaves), kept, small)


def _unreadable(kept: Path, e: Exception) -> None:
    kept.unlink(missing_ok=True)
    print(f"warning: {kept}: unreadable ({e}); removed, compiling anew", file=sys.stderr)


class _Kept:
    """A kept executable as read back: its first call runs to the end, and one that fails
    there is removed and its program compiled anew (one warning), so that a bad file costs
    a compile, never a fit.  `anew(leaves)` compiles the program anew (`_compile_anew`)."""

    def __init__(self, compiled, kept: Path, anew):
        self.compiled, self.kept, self.anew = compiled, kept, anew
        self.checked = False

    def __call__(self, *leaves):
        if self.checked:
            return self.compiled(*leaves)
        warm_up().result()  # (LAPACK first: the executable may call it)
        try:
            out = jax.block_until_ready(self.compiled(*leaves))
        except jax.errors.JaxRuntimeError as e:
            _unreadable(self.kept, e)
            self.compiled = self.anew(leaves)
            out = self.compiled(*leaves)
        self.checked = True
        return out


def _put(cache: OrderedDict, key, value, size: int = 64) -> None:
    cache[key] = value
    cache.move_to_end(key)
    while len(cache) > size:
        cache.popitem(last=False)


def program(fn=None, *, remember: int = 0, small: bool = False):
    """The decorator: `fn` as a `Program` (`@program`, or `@program(remember=k)`; `small`:
    compiled for a quick compile, `_SMALL`)."""
    if fn is None:
        return functools.partial(Program, remember=remember, small=small)
    return Program(fn, remember, small)


def _same(a: list, b: list) -> bool:
    """Whether two calls' input arrays are the same: device arrays the same objects, host
    arrays (NumPy's, which callers build anew per call) equal in dtype, shape and value."""
    return len(a) == len(b) and all(
        x is y
        or (
            isinstance(x, np.ndarray)
            and isinstance(y, np.ndarray)
            and x.dtype == y.dtype
            and x.shape == y.shape
            and np.array_equal(x, y)
        )
        for x, y in zip(a, b)
    )


def _keep(path: Path, data: bytes) -> None:
    """Write `data` to `path`; drop the oldest programs beyond KEEP.  A folder that cannot
    be written is only not used (JAX's cache reports it)."""
    try:
        write_atomically(path, lambda tmp: tmp.write_bytes(data))
        entries = sorted(path.parent.glob(f"*{path.suffix}"), key=lambda p: p.stat().st_mtime)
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


@functools.cache
def _machine() -> str:
    """What a compiled executable depends on beyond its program: the device, and the
    processor's features (XLA:CPU compiles for the host's instruction set: a cache folder
    shared by two machines must not hand one the other's code)."""
    device = jax.devices()[0]
    parts = [platform.machine(), device.platform, device.device_kind]
    try:
        with open("/proc/cpuinfo") as f:  # (Linux; elsewhere the device names it)
            parts += sorted({line for line in f if line.startswith(("flags", "Features"))})
    except OSError:
        pass
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]
