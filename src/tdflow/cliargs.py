"""Checked argparse types for the ``tdflow`` command's flags, and a parser whose errors are one line.

Every numeric flag of every subcommand uses one of these as its ``type=``: a bad value (negative, zero where
that means nothing, NaN, not a number) stops the command before any work with one line,
``tdflow: error: argument --steps: must be an integer >= 1, got '-2' (see `tdflow <command> --help`)``, and
exit status 2.
:func:`harden` gives the flags still declared with a bare ``int`` or ``float`` a checked type by their name
(a seed or a warm-up count may be 0, a gamma lies in (0, 1), an EMA rate or warm-up fraction in [0, 1], any
other count is >= 1, any other float finite), so a flag added without one is never left unchecked.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from tdflow.errors import TdflowError


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` that reports a usage error as one line (no usage block, no traceback)."""

    def error(self, message: str) -> NoReturn:
        text = " ".join(message.split())
        self.exit(2, f"tdflow: error: {text} (see `{self.prog} --help`)\n")


def _integer(minimum: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}")
        return value

    parse.__name__ = "nonneg_int" if minimum == 0 else "positive_int"
    return parse


positive_int = _integer(1)
"""An integer >= 1: steps, episodes to run, samples, batch sizes, jobs, threads, widths."""
nonneg_int = _integer(0)
"""An integer >= 0: seeds, optional counts where 0 means "none" (``--episodes 0`` skips the evaluation)."""


def _real(what: str, ok: Callable[[float], bool], name: str) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if not math.isfinite(value) or not ok(value):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    parse.__name__ = name
    return parse


finite_float = _real("a finite number", lambda v: True, "finite_float")
positive_float = _real("a finite number > 0", lambda v: v > 0, "positive_float")
nonneg_float = _real("a finite number >= 0", lambda v: v >= 0, "nonneg_float")
unit_float = _real("a number in [0, 1]", lambda v: 0 <= v <= 1, "unit_float")
discount = _real("a number in the open interval (0, 1)", lambda v: 0 < v < 1, "discount")
"""A discount factor gamma, in (0, 1)."""


def int_list(item: Callable[[str], int] = positive_int) -> Callable[[str], tuple[int, ...]]:
    """A comma list of integers each checked by ``item``: ``--hidden 256,256``."""
    def parse(text: str) -> tuple[int, ...]:
        parts = [p.strip() for p in text.split(",")]
        if not parts or any(not p for p in parts):
            raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")
        out = []
        for p in parts:
            try:
                out.append(item(p))
            except argparse.ArgumentTypeError as e:
                raise argparse.ArgumentTypeError(f"{text!r}: each entry {e}") from None
        return tuple(out)

    parse.__name__ = "int_list"
    return parse


def seed_list(text: str) -> tuple[int, ...]:
    """``--seeds``: ``N`` alone is the count form, seeds ``0..N-1`` (``--seeds 3`` = 0, 1, 2); otherwise a comma
    list of seeds and inclusive ranges, ``--seeds 3,4``, ``--seeds 0-2``, ``--seeds 0-2,7``. Seeds are
    integers >= 0, each at most once, ranges ascending; the result keeps the order given."""
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(not p for p in parts):
        raise argparse.ArgumentTypeError(f"expected a count N (seeds 0..N-1), seeds a,b or a range a-b, got {text!r}")
    if len(parts) == 1 and "-" not in parts[0]:
        try:
            return tuple(range(positive_int(parts[0])))
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"a seed count must be an integer >= 1, got {text!r}") from None
    out: list[int] = []
    for p in parts:
        lo_text, dash, hi_text = p.partition("-")
        try:
            lo = nonneg_int(lo_text.strip())
            hi = nonneg_int(hi_text.strip()) if dash else lo
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"{text!r}: {p!r} is not a seed (integer >= 0) or a range a-b") from None
        if hi < lo:
            raise argparse.ArgumentTypeError(f"{text!r}: the range {p!r} runs backwards")
        out.extend(range(lo, hi + 1))
    if len(set(out)) != len(out):
        dup = next(s for s in out if out.count(s) > 1)
        raise argparse.ArgumentTypeError(f"{text!r}: seed {dup} is given twice")
    return tuple(out)


def out_file(text: str) -> str:
    """A file to write: not an existing folder, and not under an existing file."""
    if not text:
        raise argparse.ArgumentTypeError("must be a file path, got ''")
    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder, expected a file path")
    _no_file_above(p, text)
    return text


def out_dir(text: str) -> str:
    """A folder to write into (created if missing): not an existing file, and not under one."""
    if not text:
        raise argparse.ArgumentTypeError("must be a folder path, got ''")
    p = Path(text)
    if p.exists() and not p.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a file, expected a folder")
    _no_file_above(p, text)
    return text


def _no_file_above(p: Path, text: str) -> None:
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise argparse.ArgumentTypeError(f"{text}: {parent} is a file, not a folder")
            return


# harden(): the checked type of a flag still declared with a bare int or float, by its name.
_NONNEG_INT_NAMES = ("seed", "warmup", "on_policy", "checkpoint_every")
_GAMMA_NAMES = ("gamma",)
_UNIT_NAMES = ("horizon_warmup", "ema")


def checked_type(dest: str, bare: Any) -> Callable[[str], Any]:
    """The checked replacement of a bare ``int`` / ``float`` type for the flag stored at ``dest``."""
    if bare is int:
        return nonneg_int if any(n in dest for n in _NONNEG_INT_NAMES) else positive_int
    if any(n == dest for n in _UNIT_NAMES):
        return unit_float
    if any(n in dest for n in _GAMMA_NAMES):
        return discount
    return finite_float


def harden(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Give every flag of ``parser`` (and of its subcommands) declared with ``type=int`` or ``type=float`` the
    checked type :func:`checked_type` picks; flags with one of this module's types are left as they are."""
    for action in parser._actions:
        if action.type is int or action.type is float:
            action.type = checked_type(action.dest, action.type)
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                harden(sub)
    return parser


NUMERIC_TYPES = ("positive_int", "nonneg_int", "finite_float", "positive_float", "nonneg_float", "unit_float",
                 "discount", "int_list", "seed_list", "int", "float")


def numeric_actions(parser: argparse.ArgumentParser) -> list[tuple[list[str], argparse.Action]]:
    """``(subcommand path, action)`` of every flag with a numeric type (this module's, or a bare int/float),
    subcommands included (for tests)."""
    out: list[tuple[list[str], argparse.Action]] = []

    def walk(p: argparse.ArgumentParser, path: list[str]) -> None:
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, [*path, name])
            elif action.option_strings and getattr(action.type, "__name__", None) in NUMERIC_TYPES:
                out.append((path, action))

    walk(parser, [])
    return out



def parse_set(items: list[str], flag: str = "--set") -> dict[str, Any]:
    """``["lr=3e-4", "widths=[256,256]", "path=cosine"]`` -> overrides. Values are JSON where they parse
    (numbers, ``true``, ``null``, lists, which become tuples), else strings. Only the syntax is checked here; the
    fields and their ranges are checked where the overrides meet a config (``tdflow.config.apply_overrides``
    and ``tdflow.validation``, as ``tdflow.train`` does)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise TdflowError(f"{flag} takes FIELD=VALUE, got {item!r}")
        try:
            value: Any = json.loads(text)
        except json.JSONDecodeError:
            value = text
        out[key] = tuple(value) if isinstance(value, list) else value
    return out
