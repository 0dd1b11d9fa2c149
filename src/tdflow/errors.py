"""One error type for bad user input.

Every check on user-supplied files, arrays, names and numbers raises :class:`TdflowError` with a
single-line message that names the offending file, field or value. The CLI prints it as
``tdflow: error: <message>`` and exits with status 2, with no traceback.
"""

from __future__ import annotations


class TdflowError(ValueError):
    """Bad input: a one-line, user-facing message (subclass of ValueError for Python callers)."""


def check_gamma(gamma: float) -> float:
    """Return ``gamma`` as a float if it lies in the open interval (0, 1), else raise."""
    try:
        g = float(gamma)
    except (TypeError, ValueError):
        raise TdflowError(f"gamma must be a number in (0, 1), got {gamma!r}") from None
    if not 0.0 < g < 1.0:
        raise TdflowError(f"gamma must lie in the open interval (0, 1), got {gamma!r}")
    return g


def brief(e: BaseException, limit: int = 200) -> str:
    """``"TypeName: first sentence"`` of an exception's message on one line (its lines joined by ``"; "`` and cut
    to ``limit`` characters): for wrapping a library's error into a :class:`TdflowError`."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    text = "; ".join(lines)
    if lines and ". " in lines[0]:
        text = lines[0].split(". ", 1)[0]
    text = text.rstrip(":;").rstrip()
    if len(text) > limit:
        text = text[: limit - 3].rstrip() + "..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
