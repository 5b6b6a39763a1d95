"""XLA flags and thread-pool settings that must be in place before jax is imported.

On the CPU backend, XLA's fusion emitters make MJX kinematics cost grow exponentially with
kinematic-chain depth (a 7-link arm runs ~100x slower; jax-ml/jax issue 26162). The flag
only touches the CPU compiler, so appending it is harmless on GPU hosts. XLA aborts on
flags it does not know, and the flag exists only in the jaxlib releases that have the fusion
emitters and still let them be switched off (0.4.36 up to 0.10.x; 0.11 rejects it), so it is
applied only there, read from the installed jaxlib's metadata without importing it. Set
``MJX_HJ_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS`` exactly as the user set it.

On hosts with fewer than ``MIN_CPU_POOL_THREADS`` schedulable cores, XLA CPU's intra-op thread
pool (one thread per core) can deadlock jit-compiled MJX batches: jaxlib's LAPACK kernels
(``lapack_spotrf_ffi`` and the other batched factorisations, ``ParallelBatchMap``) split a
batch whose work exceeds ~2e5 FLOP (Stack Blocks' 27x27 mass matrix at batch >= 32) into
chunks on that same pool and block the worker they run on until the chunks finish. MJX's step
has independent Cholesky factorisations (the implicit integrator's and the constraint solver's),
so two of them can start at once on the only two workers of a 2-core machine; each then waits
for chunks that no free worker is left to run, every thread sleeps in a futex, forever. A pool
with more threads than LAPACK calls that can be in flight at once always keeps a worker free,
so the pool size (``PJRT_NPROC``, read by XLA's ``DefaultThreadPoolSize`` when the CPU client
is made) is raised to ``MIN_CPU_POOL_THREADS`` there. It changes no result (LAPACK factorises
each matrix alone, whatever the chunking) and leaves hosts with more cores, and a
``PJRT_NPROC`` / ``NPROC`` the user set, alone.
"""

from __future__ import annotations

import os
import re
import sys
import warnings
from importlib import metadata

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
FLAG_JAXLIB_RANGE = ((0, 4, 36), (0, 11, 0))  # [first with the emitters, first without the flag)
# More than the LAPACK calls an MJX step can have in flight at once (mass matrix, implicit
# integrator, solver init / iteration, the controller's solves); oversubscribing 2 cores with
# 8 mostly idle threads measured no slowdown (BENCHMARKS.md).
MIN_CPU_POOL_THREADS = 8
POOL_ENV_VARS = ("PJRT_NPROC", "NPROC")  # what XLA's DefaultThreadPoolSize reads, in order


def _jaxlib_version() -> tuple[int, ...] | None:
    try:
        return tuple(int(x) for x in re.findall(r"\d+", metadata.version("jaxlib"))[:3])
    except (metadata.PackageNotFoundError, ValueError):
        return None


def flag_supported(version: tuple[int, ...] | None = None) -> bool:
    version = _jaxlib_version() if version is None else version
    lo, hi = FLAG_JAXLIB_RANGE
    return version is not None and lo <= version < hi


def schedulable_cores() -> int:
    """The cores this process may run on (what XLA sizes its CPU thread pool by)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def cpu_pool_threads(cores: int | None = None, environ: dict[str, str] | None = None) -> int | None:
    """The ``PJRT_NPROC`` to set so the CPU pool cannot deadlock, or None to leave it alone."""
    environ = os.environ if environ is None else environ
    if any(environ.get(name) for name in POOL_ENV_VARS):
        return None  # the user sized the pool
    cores = schedulable_cores() if cores is None else cores
    return MIN_CPU_POOL_THREADS if cores < MIN_CPU_POOL_THREADS else None


def apply_cpu_flags() -> None:
    if os.environ.get("MJX_HJ_KEEP_XLA_FLAGS") == "1":
        return
    threads = cpu_pool_threads()
    if threads is not None:
        # Read when jax makes its CPU client (first computation), so setting it after a bare
        # `import jax` still works; only a client made before mjx_hj was imported keeps its pool.
        os.environ["PJRT_NPROC"] = str(threads)
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return  # the user chose a value: respect it
    if not flag_supported():
        return
    if "jax" in sys.modules:
        warnings.warn(
            "jax was imported before mjx_hj, so XLA_FLAGS can no longer take "
            f"{CPU_FLAG}; MJX on the CPU may run ~100x slower. Import mjx_hj first or "
            f"export XLA_FLAGS='{CPU_FLAG}'.",
            stacklevel=3,
        )
        return
    os.environ["XLA_FLAGS"] = (flags + " " + CPU_FLAG).strip()
