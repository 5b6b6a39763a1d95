"""One validation path for numbers that come from users (CLI options, configs, specs).

Every check raises ``ValueError`` whose message names the option, the bad value and the
accepted range, so the ``mjx-hj`` hub can print it as one line. Configs call these in
``__post_init__``; CLIs only parse.
"""

from __future__ import annotations

import math
from typing import Any

SEED_RANGE = (0, 2**32 - 1)  # what jax.random.PRNGKey takes without 64-bit mode


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def finite(name: str, value: Any) -> float:
    """``value`` as a float; raises unless it is a finite number."""
    if not _is_number(value) or not math.isfinite(value):
        raise ValueError(f"{name}={value!r} must be a finite number")
    return float(value)


def in_range(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """A finite ``value`` in ``[low, high]`` (``(`` / ``)`` where open; ``None`` is unbounded)."""
    number = finite(name, value)
    too_low = low is not None and (number <= low if low_open else number < low)
    too_high = high is not None and (number >= high if high_open else number > high)
    if too_low or too_high:
        raise ValueError(f"{name}={value!r} is outside the accepted range {interval(low, high, low_open, high_open)}")
    return number


def integer(name: str, value: Any, low: int | None = None, high: int | None = None) -> int:
    """An ``int`` in ``[low, high]`` (``None``: unbounded)."""
    if not isinstance(value, int) or isinstance(value, bool):
        raise ValueError(f"{name}={value!r} must be an integer")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ValueError(f"{name}={value!r} is outside the accepted range {interval(low, high)}")
    return value


def seed(name: str, value: Any) -> int:
    """A PRNG seed jax accepts: an integer in ``SEED_RANGE``."""
    return integer(name, value, *SEED_RANGE)


def interval(low: float | None, high: float | None, low_open: bool = False, high_open: bool = False) -> str:
    """``[low, high]`` as text, open ends in parentheses; integers in full (seeds: 4294967295)."""
    left = "(-inf" if low is None else ("(" if low_open else "[") + _number(low)
    right = "inf)" if high is None else _number(high) + (")" if high_open else "]")
    return f"{left}, {right}"


def _number(value: float) -> str:
    return str(value) if isinstance(value, int) else f"{value:g}"
