"""What a measurement ran on, and how it is timed: the one place benchmarks take these from."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import time
from collections.abc import Callable
from typing import Any

MEASURED_PACKAGES = (
    "mjx-hj", "jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "numpy", "orbax-checkpoint", "brax",
)


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (``platform.processor()`` elsewhere)."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_count() -> int:
    """Cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def hardware_info() -> dict[str, Any]:
    """The machine and jax backend a measurement ran on."""
    import jax

    devices = jax.devices()
    first = devices[0]
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": cpu_model(),
        "cpu_count": cpu_count(),
        "backend": first.platform,
        "device": first.device_kind if first.platform != "cpu" else cpu_model(),
        "devices": [getattr(d, "device_kind", str(d)) for d in devices],
        "device_count": len(devices),
        "jax": jax.__version__,
    }


def describe(info: dict[str, Any] | None = None) -> str:
    """One line for printed benchmarks: backend, device(s), CPU and cores."""
    info = hardware_info() if info is None else info
    return (
        f"{info['backend']} {info['device']} x{info['device_count']}; {info['cpu']}, "
        f"{info['cpu_count']} cores; jax {info['jax']}"
    )


def package_versions() -> dict[str, str]:
    """Versions of the packages the numbers depend on (those installed)."""
    out = {}
    for name in MEASURED_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def time_calls_ms(fn: Callable[..., Any], args: tuple, steps: int, warmup: int = 10) -> list[float]:
    """Wall-clock milliseconds of ``steps`` synchronised calls ``fn(*args)`` after ``warmup`` calls."""
    import jax

    if steps < 1:
        raise ValueError(f"steps={steps!r} is outside the accepted range [1, inf)")
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - start) * 1e3)
    return times


def best_time_s(step: Callable[[Any], Any], state: Any, repeats: int) -> tuple[float, Any]:
    """(best seconds of ``repeats`` calls ``state = step(state)`` after one warm-up, final state)."""
    import jax

    if repeats < 1:
        raise ValueError(f"repeats={repeats!r} is outside the accepted range [1, inf)")
    state = jax.block_until_ready(step(state))
    best = float("inf")
    for _ in range(repeats):
        tick = time.perf_counter()
        state = jax.block_until_ready(step(state))
        best = min(best, time.perf_counter() - tick)
    return best, state
