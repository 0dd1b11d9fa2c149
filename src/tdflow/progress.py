"""Progress display shared by every long loop: a tqdm bar on a terminal, else a periodic one-line status.

``progress_bar(...)`` takes tqdm's arguments and returns an object with tqdm's interface (iteration, ``update``,
``set_postfix``, ``close``, a context manager). When its stream (stderr by default) is a terminal that is a
real tqdm bar. When it is not (a log file, a pipe, CI), redrawn bars would fill the log with carriage returns,
so it prints one plain line every ``interval`` seconds instead (``$TDFLOW_PROGRESS_INTERVAL``, default 30),
and one when the loop ends::

    collect maze/rnd: 48000/200000 step (24%), 101 step/s, 7m55s elapsed, ~25m left
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import IO, Any

DEFAULT_INTERVAL = 30.0
# tqdm arguments that only shape a redrawn bar; the status line ignores them
_BAR_ONLY = ("mininterval", "maxinterval", "dynamic_ncols", "ncols", "position", "ascii", "colour", "smoothing",
             "bar_format", "miniters", "delay")


def is_terminal(stream: Any) -> bool:
    """Whether ``stream`` is an interactive terminal (a closed or fake stream is not)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


def _interval() -> float:
    try:
        value = float(os.environ.get("TDFLOW_PROGRESS_INTERVAL", DEFAULT_INTERVAL))
    except ValueError:
        return DEFAULT_INTERVAL
    return value if value > 0 else DEFAULT_INTERVAL


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


class StatusLine:
    """tqdm's interface, printing a line every ``interval`` seconds (and at the end) instead of a bar."""

    def __init__(self, iterable: Iterable[Any] | None = None, total: float | None = None, desc: str | None = None,
                 unit: str = "it", file: IO[str] | None = None, disable: bool = False, initial: float = 0,
                 leave: bool = True, interval: float | None = None, **kwargs: Any) -> None:
        unknown = [k for k in kwargs if k not in _BAR_ONLY and k not in ("postfix", "unit_scale")]
        if unknown:
            raise TypeError(f"progress_bar() got unexpected arguments {unknown}")
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.total, self.desc, self.unit, self.file = total, desc or "", unit, file or sys.stderr
        self.disable, self.leave = disable, leave
        self.n = initial
        self.interval = _interval() if interval is None else interval
        self._start_n = initial
        self._t0 = time.monotonic()
        self._last = self._t0
        self._postfix = ""
        self._closed = False

    # -------------------------------------------------------------------------------- tqdm's interface
    def __iter__(self) -> Iterator[Any]:
        if self.iterable is None:
            raise TypeError("progress_bar() without an iterable cannot be iterated; call update()")
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> StatusLine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self.total or 0)

    def update(self, n: float = 1) -> None:
        self.n += n
        now = time.monotonic()
        if not self.disable and now - self._last >= self.interval:
            self._last = now
            self._print(now)

    def set_postfix(self, ordered_dict: dict[str, Any] | None = None, refresh: bool = True, **kwargs: Any) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self._postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def refresh(self) -> None:
        """Nothing to redraw (tqdm compatibility)."""

    def write(self, s: str) -> None:
        print(s, file=self.file, flush=True)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if not self.disable and self.leave and self.n > self._start_n:
            self._print(time.monotonic(), done=True)

    # -------------------------------------------------------------------------------- the line
    def line(self, now: float | None = None, done: bool = False) -> str:
        """The status line as printed at time ``now`` (monotonic seconds)."""
        now = time.monotonic() if now is None else now
        elapsed = max(now - self._t0, 1e-9)
        rate = (self.n - self._start_n) / elapsed
        count = f"{self.n:g}" if self.total is None else f"{self.n:g}/{self.total:g}"
        parts = [f"{count} {self.unit}"]
        if self.total:
            parts[0] += f" ({100.0 * self.n / self.total:.0f}%)"
        parts.append(f"{rate:.3g} {self.unit}/s")
        parts.append(f"{_duration(elapsed)} elapsed")
        if not done and self.total and rate > 0 and self.n < self.total:
            parts.append(f"~{_duration((self.total - self.n) / rate)} left")
        if self._postfix:
            parts.append(self._postfix)
        head = f"{self.desc}: " if self.desc else ""
        return f"{head}{', '.join(parts)}{' (done)' if done else ''}"

    def _print(self, now: float, done: bool = False) -> None:
        try:
            print(self.line(now, done), file=self.file, flush=True)
        except (OSError, ValueError):  # the stream went away; progress is not worth failing for
            self.disable = True


def progress_bar(iterable: Iterable[Any] | None = None, *, file: IO[str] | None = None, disable: bool = False,
             **kwargs: Any) -> Any:
    """A tqdm bar over ``iterable`` when ``file`` (default stderr) is a terminal, else a :class:`StatusLine`.

    Takes tqdm's arguments (``total``, ``desc``, ``unit``, ``initial``, ``leave``, ``mininterval``, ...);
    ``disable=True`` shows nothing either way.
    """
    stream = file if file is not None else sys.stderr
    if not disable and is_terminal(stream):
        # start-up cost: tqdm.auto probes for IPython; only a terminal needs it
        from tqdm.auto import tqdm

        return tqdm(iterable, file=stream, **kwargs)
    return StatusLine(iterable, file=stream, disable=disable, **kwargs)
