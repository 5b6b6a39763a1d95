"""Expected errors: what the ``mjx-hj`` hub prints as one line on stderr (exit code 2).

Bad values, missing or unreadable files, unwritable outputs and corrupt checkpoints raise
one of :data:`EXPECTED` with a message that names the bad value and the accepted ones; any
other exception is a bug and keeps its traceback. ``--verbose`` shows the traceback of
expected errors too.
"""

from __future__ import annotations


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
