"""Test-session settings: XLA and GL defaults before jax loads.

No persistent XLA compilation cache: in CI (session 6) jax segfaulted while serialising a
compiled latent-build executable into it (``compilation_cache.put_executable_and_time``), which
killed the whole test run. Tests share compiled functions through module-level fixtures instead.
"""

from __future__ import annotations

import mjx_hj  # noqa: F401  (XLA and GL defaults before jax is imported)
