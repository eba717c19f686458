"""The cache: JAX's persistent compilation cache, for invlight's programs, and beside it
what a repeat run would otherwise recompute the same (`cached_arrays`).

A fit compiles a handful of functions (its step, its Gram matrix, the residuals), which
takes seconds on a CPU; with the cache a repeat of the same shapes loads them instead.
It is a process-wide switch, so the programs turn it on (the `invlight` command and the
workers of a collection), never a library call.  Where: `$INVLIGHT_CACHE_DIR`, else the
user's cache folder (XDG: ~/.cache/invlight/xla).  `INVLIGHT_NO_CACHE=1` or the CLI's
`--no-cache` turn it off.  A cache that cannot be written is skipped with one warning; a
corrupt entry is recompiled (JAX reads it, fails, and compiles anew).

Beside JAX's entries, in folders of their own (`cache_folder`), the same switch keeps the
traced programs of fitters (`programs/`), the meshes as loaded (`meshes/`) and the
G-buffers of a scene's views (`gbuffers/`), each keyed by everything it is computed from,
invlight's own source included: a repeat fit reads them and never imports trimesh.
"""

from __future__ import annotations

import functools
import glob
import hashlib
import importlib.metadata
import os
import re
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

__all__ = [
    "CACHE_ENV",
    "NO_CACHE_ENV",
    "cache_folder",
    "cached_arrays",
    "compilation_cache_dir",
    "enable_compilation_cache",
    "source_digest",
]

CACHE_ENV = "INVLIGHT_CACHE_DIR"
NO_CACHE_ENV = "INVLIGHT_NO_CACHE"
MAX_BYTES = 2 << 30  # the oldest entries are evicted beyond this
MAX_ARRAY_BYTES = 1 << 30  # per folder of `cached_arrays`, likewise
_NAMES = "names.txt"  # an entry of `cached_arrays`: its arrays' names, one a line
_CORRUPT = re.compile(r"Error reading persistent compilation cache entry for '([^']+)'")


def compilation_cache_dir() -> Path | None:
    """Where the cache is, or None when it is turned off by the environment."""
    if os.environ.get(NO_CACHE_ENV, "").strip() not in ("", "0"):
        return None
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    import platformdirs

    return Path(platformdirs.user_cache_dir("invlight")) / "xla"


def enable_compilation_cache(path=None) -> str | None:
    """Turn JAX's persistent compilation cache on, in `path` (default
    `compilation_cache_dir()`).  Returns a warning to show when it could not be used
    (the fit then compiles as usual), else None."""
    path = compilation_cache_dir() if path is None else Path(path)
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path):
            pass
    except OSError as e:
        return f"compilation cache {str(path)!r} not used ({e.strerror or e}); compiling anew"
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    _one_warning_for_corrupt_entries(path)
    return None


def _one_warning_for_corrupt_entries(path: Path) -> None:
    """JAX warns once per unreadable cache entry, recompiles it and leaves the entry as
    it is: remove it (so that this run's compile is stored) and say so once."""
    show, said = warnings.showwarning, []

    def showwarning(message, category, filename, lineno, file=None, line=None):
        found = _CORRUPT.match(str(message))
        if found is None:
            return show(message, category, filename, lineno, file, line)
        for entry in path.glob(f"{glob.escape(found[1])}-*"):
            entry.unlink(missing_ok=True)
        if not said:
            said.append(True)
            print(
                f"warning: compilation cache {str(path)!r} had unreadable entries; "
                "removed and recompiled",
                file=sys.stderr,
            )

    warnings.showwarning = showwarning


def cache_folder(name: str) -> Path | None:
    """The cache's folder `name`, beside JAX's entries, while the cache is on (JAX's
    `jax_compilation_cache_dir` is set, as `enable_compilation_cache` does); else None."""
    import jax

    where = jax.config.jax_compilation_cache_dir
    if not where or not jax.config.jax_enable_compilation_cache:
        return None
    return Path(where) / name


@functools.cache
def source_digest(packages: tuple[str, ...], versions: tuple[str, ...] = ()) -> str:
    """A digest of the named packages' Python source and of the installed versions of
    `versions`: what a cached result computed by that code depends on."""
    digest = hashlib.sha256()
    for package in packages:
        root = Path(sys.modules[package].__file__).parent
        for f in sorted(root.rglob("*.py")):
            digest.update(f.relative_to(root).as_posix().encode())
            digest.update(f.read_bytes())
    for name in versions:
        digest.update(f"{name} {importlib.metadata.version(name)}".encode())
    return digest.hexdigest()


def cached_arrays(name: str, parts, compute) -> dict:
    """`compute()` (a dict of NumPy arrays), kept in the cache folder `name` under the key
    of `parts` (bytes or arrays: what it is computed from) and of the code that computes it
    (invlight's source, trimesh's version): read back when it is there, else computed and
    written (atomically; nothing when the cache is off or cannot be written).  An entry is
    a folder of `.npy` files, read back memory-mapped and read-only (an `.npz` archive
    would be read whole and checksummed: 0.1-0.2 s for a set's G-buffers).  An unreadable
    entry is removed and computed anew, with one warning.  The folder keeps its newest
    entries up to MAX_ARRAY_BYTES."""
    folder = cache_folder(name)
    path = None
    if folder is not None:
        key = hashlib.sha256(source_digest(("invlight",), ("trimesh",)).encode())
        for part in parts:  # (each with its size: no two lists of parts run together)
            part = (
                np.frombuffer(part, np.uint8)
                if isinstance(part, bytes)
                else np.ascontiguousarray(part)
            )
            key.update(f"{part.dtype} {part.shape}".encode())
            key.update(part)
        path = folder / key.hexdigest()
    if path is not None and path.is_dir():
        try:
            names = (path / _NAMES).read_text().split("\n")
            return {k: _mapped(path / f"{k}.npy") for k in names}
        except Exception as e:  # noqa: BLE001 - any unreadable entry is computed anew
            shutil.rmtree(path, ignore_errors=True)
            print(f"warning: {path}: unreadable ({e}); removed, computing anew", file=sys.stderr)
    arrays = compute()
    # (An entry larger than the folder may hold is not written: it would be evicted at once.)
    if path is not None and sum(np.asarray(a).nbytes for a in arrays.values()) <= MAX_ARRAY_BYTES:
        try:
            _write_entry(path, arrays)
            _evict(folder, MAX_ARRAY_BYTES)
        except OSError:
            pass
    return arrays


def _mapped(path: Path) -> np.ndarray:
    """The array in the `.npy` file `path`, memory-mapped read-only (a plain ndarray)."""
    return np.asarray(np.load(path, mmap_mode="r", allow_pickle=False))


def _write_entry(path: Path, arrays: dict) -> None:
    """`arrays` as the folder `path` of `<name>.npy` files and the list of their names,
    whole or not at all: written under a temporary name and renamed (a reader never sees
    part of an entry)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        for k, a in arrays.items():
            np.save(tmp / f"{k}.npy", np.asarray(a), allow_pickle=False)
        (tmp / _NAMES).write_text("\n".join(arrays))
        os.rename(tmp, path)  # (fails if another process wrote it meanwhile: theirs stays)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _evict(folder: Path, limit: int) -> None:
    """Remove the oldest entries of `folder` beyond `limit` bytes in all."""
    entries = [e for e in folder.iterdir() if e.is_dir() and not e.name.startswith(".")]
    entries.sort(key=lambda e: e.stat().st_mtime, reverse=True)
    total = 0
    for entry in entries:
        total += sum(f.stat().st_size for f in entry.iterdir())
        if total > limit:
            shutil.rmtree(entry, ignore_errors=True)
