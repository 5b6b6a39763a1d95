"""Test-session settings: XLA and GL defaults before jax loads.

No persistent XLA compilation cache: in CI (session 6) jax segfaulted while serialising a
compiled latent-build executable into it (``compilation_cache.put_executable_and_time``), which
killed the whole test run. Tests share compiled functions through module-level fixtures instead.

Compiled code is released after each test module (``jax.clear_caches``): in session 16 a local
CI run segfaulted inside XLA's CPU compiler 43 minutes in (a VL latent build's step, in
``tests/test_vl_train.py``), where the same module alone passes; one process had by then kept
every executable of ~450 tests alive. Releasing them bounds what a long run accumulates (a
mitigation: the crash was not reproduced in isolation). ``MJXHJ_TEST_MAPS_LOG=FILE`` appends each
module's memory-map count and RSS there, for the next such crash.
"""

from __future__ import annotations

import gc
import os
import socket

import mjx_hj  # noqa: F401  (XLA and GL defaults before jax is imported)
import pytest


@pytest.fixture
def no_network(monkeypatch):
    """Any socket connection in the test fails loudly (the offline-only paths: encoders, hf judges)."""

    def refuse(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args[1:] if len(args) > 1 else args}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


@pytest.fixture(scope="module", autouse=True)
def release_compiled_code(request):
    """After each test module: drop jax's compiled executables and caches (see the docstring)."""
    yield
    import jax

    jax.clear_caches()
    gc.collect()
    log = os.environ.get("MJXHJ_TEST_MAPS_LOG")
    if log:
        with open("/proc/self/maps") as f:
            n_maps = sum(1 for _ in f)
        with open("/proc/self/status") as f:
            rss = next(line.split()[1] for line in f if line.startswith("VmRSS"))
        with open(log, "a") as f:
            f.write(f"{request.module.__name__} maps={n_maps} rss_kb={rss}\n")
