"""XLA flags that must be in place before jax is imported.

On the CPU backend, XLA's fusion emitters make MJX kinematics cost grow exponentially with
kinematic-chain depth (a 7-link arm runs ~100x slower; jax-ml/jax issue 26162). The flag
only touches the CPU compiler, so appending it is harmless on GPU hosts. Set
``MJX_HJ_KEEP_XLA_FLAGS=1`` to leave ``XLA_FLAGS`` exactly as the user set it.
"""

from __future__ import annotations

import os
import sys
import warnings

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def apply_cpu_flags() -> None:
    if os.environ.get("MJX_HJ_KEEP_XLA_FLAGS") == "1":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return  # the user chose a value: respect it
    if "jax" in sys.modules:
        warnings.warn(
            "jax was imported before mjx_hj, so XLA_FLAGS can no longer take "
            f"{CPU_FLAG}; MJX on the CPU may run ~100x slower. Import mjx_hj first or "
            f"export XLA_FLAGS='{CPU_FLAG}'.",
            stacklevel=3,
        )
        return
    os.environ["XLA_FLAGS"] = (flags + " " + CPU_FLAG).strip()
