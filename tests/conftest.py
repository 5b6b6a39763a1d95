"""Test-session settings: XLA and GL defaults before jax loads.

No persistent XLA compilation cache: in CI (session 6) jax segfaulted while serialising a
compiled latent-build executable into it (``compilation_cache.put_executable_and_time``), which
killed the whole test run. Tests share compiled functions through module-level fixtures instead.
"""

from __future__ import annotations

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
