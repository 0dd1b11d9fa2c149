"""Shared assertions of the data tests."""

import pytest

from tdflow.errors import TdflowError


def raises(match: str, fn, *args, **kwargs) -> str:  # type: ignore[no-untyped-def]
    """``fn(*args, **kwargs)`` raises a one-line ``TdflowError`` matching ``match``; returns its message."""
    with pytest.raises(TdflowError, match=match) as e:
        fn(*args, **kwargs)
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg
