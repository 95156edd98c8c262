"""Strict test configuration: float64 and no implicit rank promotion (tests only, never the library);
settled scene states cached in a fresh directory per session (hermetic); XLA's CPU backend at
optimisation level 0 with its classic fusion emitters unless ``XLA_FLAGS`` is set."""

import os
import subprocess
import sys
import tempfile

# Compiling is most of this suite's time. Without LLVM's optimisation passes XLA compiles faster
# (test_horizon.py and test_scoring.py on two workers: 64-70 s against 90-91 s, three alternating
# pairs on a 2-core machine) and the arithmetic stays IEEE (XLA's CPU backend uses no fast-math at
# any level). Level 0 is also the stricter setting for singular points: it evidently fuses no
# multiply-adds, so r * r - r * r is exactly 0 there, where at the default level it is a rounding
# error of either sign (that is how a NaN gradient that rounding hid was found). To run the tests
# as users' code compiles, set the variable yourself, e.g. ``XLA_FLAGS= pytest``. It must be set
# before the first computation initialises the backend, hence here, before jax's import.
#
# XLA's newer CPU fusion emitters compile slowly: with ``--xla_cpu_use_fusion_emitters=false`` the
# horizon plan (rope-matching-zig-path) compiles in 7.7-9.0 s instead of 16-20 s and the default
# run took 449 s of pytest instead of 580 s (one run each, minutes apart, 2 cores). The classic
# emitters are IEEE too. XLA aborts the process on a flag it does not know, so the flag is added
# only if a child process accepts it (a later jaxlib may drop it); xdist workers inherit the result.
_FAST_COMPILE = "--xla_backend_optimization_level=0"
_CLASSIC_EMITTERS = "--xla_cpu_use_fusion_emitters=false"


def _xla_accepts(flags: str) -> bool:
    probe = "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()"
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, timeout=120)
    return done.returncode == 0


if "XLA_FLAGS" not in os.environ:
    _flags = f"{_FAST_COMPILE} {_CLASSIC_EMITTERS}"
    os.environ["XLA_FLAGS"] = _flags if _xla_accepts(_flags) else _FAST_COMPILE

import jax  # noqa: E402 (after XLA_FLAGS, which the backend reads once)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

os.environ.setdefault("DIRIGID_CACHE", tempfile.mkdtemp(prefix="dirigid-test-cache-"))
