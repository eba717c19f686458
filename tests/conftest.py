"""Test configuration: float64 on, strict promotion, as the JAX libraries we imitate do."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")
