"""How invlight imports what it runs on: JAX, and in the `invlight` command, jaxlib's
LAPACK and trimesh with less than they bring.

**JAX** is imported without its read of every installed package's metadata (the first
thing `import invlight` does).  As it imports, `jax.numpy` looks for a ROCm plugin among
the installed distributions by reading each one's metadata (its METADATA file) for the
project's name: with the ~150 packages of this project's environment, 0.15-0.2 s of a
1.0-1.1 s import of JAX, paid by every process (a repeat `invlight fit` takes 3-4 s in
all).  A distribution's folder is named for its normalized project name already
(`jax_rocm7_plugin-0.7.0.dist-info`), so while JAX imports, in the importing thread only,
`importlib.metadata.distributions()` yields just the distributions whose folder name could
be a ROCm plugin's, and those whose name it does not know: JAX reads their metadata and
finds its plugin as before.  Every other thread, and every call after the import, sees
every distribution.

**The `invlight` command's process** runs invlight's code only, and calls `lean_imports`
first: then `initialize_lapack` loads scipy.linalg's two Cython modules that jaxlib takes
its LAPACK from without the scipy.linalg package itself, and `invlight._mesh`'s
`import_trimesh` imports trimesh without its unused soft dependencies.  (A library must
not do either to its user's process.)
"""

from __future__ import annotations

import contextlib
import functools
import importlib.machinery
import importlib.metadata
import importlib.util
import os
import sys
import threading

__all__ = ["initialize_lapack", "lean", "lean_imports"]

_ROCM = "jax_rocm"  # (the normalized names of JAX's ROCm plugins: jax-rocm*-plugin)


def _may_be_rocm(dist) -> bool:
    name = getattr(dist, "_normalized_name", None)  # (from the folder's name; no read)
    return not isinstance(name, str) or name.startswith(_ROCM)


@contextlib.contextmanager
def _only_rocm_candidates():
    everything = importlib.metadata.distributions
    thread = threading.get_ident()

    @functools.wraps(everything)
    def distributions(**kwargs):
        found = everything(**kwargs)
        if threading.get_ident() != thread:
            return found
        return (d for d in found if _may_be_rocm(d))

    importlib.metadata.distributions = distributions
    try:
        yield
    finally:
        importlib.metadata.distributions = everything


if "jax" not in sys.modules:
    with _only_rocm_candidates():
        import jax  # noqa: F401

_lean = False


def lean_imports() -> None:
    """From now on in this process, import what invlight needs without what it never
    calls (the module's docstring): for the `invlight` command, whose process runs
    invlight's code only."""
    global _lean
    _lean = True


def lean() -> bool:
    """Whether `lean_imports` was called."""
    return _lean


def initialize_lapack() -> None:
    """What JAX's first lowering of a LAPACK call does (jaxlib's CPU LAPACK, from scipy's),
    without the lowering; a kept executable that calls LAPACK needs it before it runs.
    jaxlib imports scipy.linalg's `cython_blas` and `cython_lapack` for their function
    pointers: importing them imports the scipy.linalg package first, 0.4-0.7 s here (its
    array-API layer imports numpy.f2py and numpy.testing), where the two modules alone
    load in 0.03 s.  After `lean_imports`, with scipy.linalg not imported yet, they are
    loaded alone (a later import of scipy.linalg works, but its package has no attributes
    for them: `from scipy.linalg import cython_blas` does)."""
    try:
        from jaxlib import lapack

        if _lean and "scipy.linalg" not in sys.modules:
            _load_alone("scipy.linalg.cython_blas", "scipy.linalg.cython_lapack")
        lapack._lapack.initialize()
    except (ImportError, AttributeError):  # (jaxlib without it: a lowering does it)
        import jax
        import numpy as np

        jax.jit(jax.numpy.linalg.cholesky).lower(np.eye(1))


def _load_alone(*names) -> None:
    """Load extension modules into sys.modules without importing their package (their
    module initialisation imports nothing of it), found by the import system's own path
    finder in the package's folder; a name that is not found is left to the caller's
    import."""
    for name in names:
        if name in sys.modules:
            continue
        package, _, _ = name.rpartition(".")
        top = importlib.util.find_spec(package.partition(".")[0])  # (imports nothing)
        if top is None or not top.submodule_search_locations:
            continue
        folder = os.path.join(top.submodule_search_locations[0], *package.split(".")[1:])
        spec = importlib.machinery.PathFinder.find_spec(name, [folder])
        if spec is None:
            continue
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules[name]
            raise
