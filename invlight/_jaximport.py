"""JAX imported without its read of every installed package's metadata (the first thing
`import invlight` does).

As it imports, `jax.numpy` looks for a ROCm plugin among the installed distributions by
reading each one's metadata (its METADATA file) for the project's name: with the ~150
packages of this project's environment, 0.15-0.2 s of a 1.0-1.1 s import of JAX, paid by
every process (a repeat `invlight fit` takes 3-4 s in all).  A distribution's folder is
named for its normalized project name already (`jax_rocm7_plugin-0.7.0.dist-info`), so
while JAX imports, in the importing thread only, `importlib.metadata.distributions()`
yields just the distributions whose folder name could be a ROCm plugin's, and those whose
name it does not know: JAX reads their metadata and finds its plugin as before.  Every
other thread, and every call after the import, sees every distribution.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.metadata
import sys
import threading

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
