"""Test configuration: float64 on, strict promotion, as the JAX libraries we imitate do."""

import os
import tempfile

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
# The CLI's compilation cache (in subprocesses too): a folder of the test run's own.
os.environ.setdefault("INVLIGHT_CACHE_DIR", tempfile.mkdtemp(prefix="invlight-test-xla-"))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")
