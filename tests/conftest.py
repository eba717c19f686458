"""Test configuration: float64 on, strict promotion, as the JAX libraries we imitate do."""

import os
import signal
import tempfile

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
# The CLI's compilation cache (in subprocesses too): a folder of the test run's own.
os.environ.setdefault("INVLIGHT_CACHE_DIR", tempfile.mkdtemp(prefix="invlight-test-xla-"))
# The Ctrl-C tests send SIGINT to `invlight` processes.  A shell ignores SIGINT in what it
# starts in the background, and an ignored signal stays ignored across exec: a test run
# started so would hand its subprocesses a SIGINT they cannot receive.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")


def _compilation_cache_at(where):
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None if where is None else str(where))
    try:
        yield where
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


@pytest.fixture
def cache_on(tmp_path):
    """The cache on, in a folder of the test's own (as `enable_compilation_cache` turns it
    on: JAX's compilation cache, with invlight's and fitters' folders beside it)."""
    yield from _compilation_cache_at(tmp_path / "cache")


@pytest.fixture
def cache_off():
    """The cache off for the test, whatever an earlier test turned on."""
    yield from _compilation_cache_at(None)
