"""XLA flags that must be in place before jax is imported.

On the CPU backend, XLA's fusion emitters make MJX kinematics cost grow exponentially with
kinematic-chain depth (a 7-link arm runs ~100x slower; jax-ml/jax issue 26162). The flag
only touches the CPU compiler, so appending it is harmless on GPU hosts. XLA aborts on
flags it does not know, and the flag exists only in the jaxlib releases that have the fusion
emitters and still let them be switched off (0.4.36 up to 0.10.x; 0.11 rejects it), so it is
applied only there, read from the installed jaxlib's metadata without importing it. Set
``MJX_HJ_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS`` exactly as the user set it.
"""

from __future__ import annotations

import os
import re
import sys
import warnings
from importlib import metadata

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
FLAG_JAXLIB_RANGE = ((0, 4, 36), (0, 11, 0))  # [first with the emitters, first without the flag)


def _jaxlib_version() -> tuple[int, ...] | None:
    try:
        return tuple(int(x) for x in re.findall(r"\d+", metadata.version("jaxlib"))[:3])
    except (metadata.PackageNotFoundError, ValueError):
        return None


def flag_supported(version: tuple[int, ...] | None = None) -> bool:
    version = _jaxlib_version() if version is None else version
    lo, hi = FLAG_JAXLIB_RANGE
    return version is not None and lo <= version < hi


def apply_cpu_flags() -> None:
    if os.environ.get("MJX_HJ_KEEP_XLA_FLAGS") == "1":
        return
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
