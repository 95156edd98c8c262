"""Strict test configuration: float64 and no implicit rank promotion (tests only, never the library);
settled scene states cached in a fresh directory per session (hermetic); XLA's CPU backend at
optimisation level 0 unless ``XLA_FLAGS`` is set."""

import os
import tempfile

# Compiling is most of this suite's time. Without LLVM's optimisation passes XLA compiles faster
# (test_horizon.py and test_scoring.py on two workers: 64-70 s against 90-91 s, three alternating
# pairs on a 2-core machine) and the arithmetic stays IEEE (XLA's CPU backend uses no fast-math at
# any level). Level 0 is also the stricter setting for singular points: it evidently fuses no
# multiply-adds, so r * r - r * r is exactly 0 there, where at the default level it is a rounding
# error of either sign (that is how a NaN gradient that rounding hid was found). To run the tests
# as users' code compiles, set the variable yourself, e.g. ``XLA_FLAGS= pytest``. It must be set
# before the first computation initialises the backend, hence here, before jax's import.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

os.environ.setdefault("DIRIGID_CACHE", tempfile.mkdtemp(prefix="dirigid-test-cache-"))
