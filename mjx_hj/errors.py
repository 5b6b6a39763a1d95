"""Expected errors: what the ``mjx-hj`` hub prints as one line on stderr (exit code 2).

Bad values, missing or unreadable files, unwritable outputs and corrupt checkpoints raise
one of :data:`EXPECTED` with a message that names the bad value and the accepted ones; any
other exception is a bug and keeps its traceback. ``--verbose`` shows the traceback of
expected errors too.
"""

from __future__ import annotations

import gc
import logging
import sys
import types
from typing import Any


class UserError(Exception):
    """An expected failure that is neither a bad value (ValueError) nor a file problem (OSError)."""


class NonFiniteError(UserError):
    """Training produced a non-finite loss or parameter; the last good checkpoint is kept."""


EXPECTED: tuple[type[BaseException], ...] = (ValueError, OSError, OverflowError, UserError)


def one_line(err: BaseException) -> str:
    """The first line of ``err``'s message (orbax / TensorStore append long dumps after it)."""
    text = str(err).strip() or type(err).__name__
    first = text.splitlines()[0].strip()
    if isinstance(err, OSError) and err.filename and str(err.filename) not in first:
        first = f"{first}: {err.filename}"
    return first


def storage_error(err: BaseException) -> str:
    """One line for an orbax/TensorStore read error: its root cause (``raise ... from``; it
    names the array and what failed, e.g. "ZSTD_decompressStream() failed: Data corruption
    detected"), without the TensorStore spec dump that follows the first line."""
    while err.__cause__ is not None:
        err = err.__cause__
    return one_line(err).split(" See full TensorStore details")[0]


def drop_failed_reads() -> None:
    """Collect the reads a failed orbax restore leaves behind, without their tracebacks.

    The sibling array reads of a failed restore are coroutines and asyncio futures that hold the
    same TensorStore error; when finalised, Python prints each coroutine as "Exception ignored
    in: <coroutine ...>" and asyncio logs each future as "Future exception was never retrieved",
    every one with a 60-line dump, after the one-line error. Collect them now with those reports
    dropped (anything else still reaches the previous hook and the asyncio logger).
    """
    previous = sys.unraisablehook

    def hook(report: Any) -> None:
        if not isinstance(report.object, types.CoroutineType):
            previous(report)

    class DropUnretrieved(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            return "exception was never retrieved" not in record.getMessage()

    asyncio_log, dropped = logging.getLogger("asyncio"), DropUnretrieved()
    sys.unraisablehook = hook
    asyncio_log.addFilter(dropped)
    try:
        gc.collect()
    finally:
        sys.unraisablehook = previous
        asyncio_log.removeFilter(dropped)
