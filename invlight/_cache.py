"""JAX's persistent compilation cache, for invlight's programs.

A fit compiles a handful of functions (its step, its Gram matrix, the residuals), which
takes seconds on a CPU; with the cache a repeat of the same shapes loads them instead.
It is a process-wide switch, so the programs turn it on (the `invlight` command and the
workers of a collection), never a library call.  Where: `$INVLIGHT_CACHE_DIR`, else the
user's cache folder (XDG: ~/.cache/invlight/xla).  `INVLIGHT_NO_CACHE=1` or the CLI's
`--no-cache` turn it off.  A cache that cannot be written is skipped with one warning; a
corrupt entry is recompiled (JAX reads it, fails, and compiles anew).
"""

from __future__ import annotations

import glob
import os
import re
import sys
import tempfile
import warnings
from pathlib import Path

__all__ = ["CACHE_ENV", "NO_CACHE_ENV", "compilation_cache_dir", "enable_compilation_cache"]

CACHE_ENV = "INVLIGHT_CACHE_DIR"
NO_CACHE_ENV = "INVLIGHT_NO_CACHE"
MAX_BYTES = 2 << 30  # the oldest entries are evicted beyond this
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
