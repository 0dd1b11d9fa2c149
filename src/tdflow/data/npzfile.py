"""Opening a user's ``.npz`` file: one place that turns every way it can fail into one line naming it."""

from __future__ import annotations

import contextlib
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from tdflow.errors import TdflowError, brief


@contextlib.contextmanager
def open_npz(p: Path) -> Iterator[np.lib.npyio.NpzFile]:
    """``np.load(p, allow_pickle=False)`` as a context; a missing or unreadable file (and a ``TdflowError``
    raised by the caller's body, passed on as is) ends in one ``TdflowError`` line naming ``p``."""
    try:
        with np.load(p, allow_pickle=False) as z:
            yield z
    except TdflowError:
        raise
    except FileNotFoundError:
        raise TdflowError(f"{p}: no such file") from None
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as e:
        raise TdflowError(f"{p}: not a readable .npz ({brief(e)})") from None
