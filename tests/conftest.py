"""Strict test configuration: float64 and no silent rank promotion."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# The command line's persistent compilation cache is on by default; tests that call it in
# this process must not switch it on for every later test (tests/test_cli.py turns it on in
# subprocesses, under a cache directory of their own).
import os  # noqa: E402

os.environ.setdefault("JAXSPH_COMPILE_CACHE", "0")
