"""Strict test configuration: float64 and no implicit rank promotion (tests only, never the library);
settled scene states cached in a fresh directory per session (hermetic)."""

import os
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

os.environ.setdefault("DIRIGID_CACHE", tempfile.mkdtemp(prefix="dirigid-test-cache-"))
