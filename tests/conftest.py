"""Test-session settings: one XLA compilation cache for the whole session, so programs with the
same HLO built by different tests (new jit objects, other test files, the subprocess tests)
compile once; CI's budget goes to running tests, not to recompiling MJX steps."""

from __future__ import annotations

import os
import tempfile

# Before jax is imported (pytest imports this file before any test module): subprocesses started
# by tests inherit the environment variables, this process reads them at jax's import.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="mjx_hj_test_xla_cache_"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import mjx_hj  # noqa: E402,F401  (XLA and GL defaults before jax loads)
import jax  # noqa: E402

assert jax.config.jax_compilation_cache_dir == os.environ["JAX_COMPILATION_CACHE_DIR"]


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE:
        import shutil

        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
