"""The project's configs: where a field's type and range are declared, the one checker of them, the base of the
frozen dataclass configs and the one accessor of their preset tables.

A config field declares its range once, at the field, with :func:`ranged`::

    steps: int = ranged(1_000_000)                                  # an int >= 1 (the default minimum)
    checkpoint_every: int = ranged(0, lo=0)                         # an int >= 0
    tau: float = ranged(0.005, lo=0.0, hi=1.0, lo_open=True)        # a finite float in (0, 1]
    ema: float | None = ranged(None, lo=0.0, hi=1.0, lo_open=True)  # ... or None (the hint is Optional)
    prediction: str = ranged("v", choices=("eps", "v", "x0"))

and :func:`check_fields` checks every field of a config against its resolved type hint and that declaration:
an ``int`` is an integer (not a bool) in ``[lo, hi]`` (``lo`` 1 unless declared), a ``float`` a finite real
number in the declared interval (any finite number if none is declared), a ``bool`` a bool, a ``str`` a string
(one of ``choices`` where declared), a ``tuple[int, ...]`` a non-empty tuple of positive widths, a
``tuple[float, float]`` a pair of numbers each in the declared interval, a dataclass-typed field an instance of
that class whose own fields are checked; ``None`` passes where the hint is Optional. A field with a plain
``dataclasses.field`` or a bare default gets the same type checks with the default ranges. Every refusal is one
:class:`~tdflow.errors.TdflowError` line naming the config, the field and the value, e.g.
"TD3Config.tau must lie in (0, 1], got 2.0".

:class:`FrozenConfig` (TD3, FB, RND, the dynamics model, the planners) runs :func:`check_fields` at
construction (so ``replace`` and ``from_dict`` are checked too); a subclass keeps a ``__post_init__`` only for
rules across fields, calling ``super().__post_init__()`` first. ``TrainConfig``, ``NetConfig`` and the GHM
methods' configs declare their ranges the same way but are checked when ``tdflow.train`` starts
(:mod:`tdflow.validation`), not when they are built.

Imports nothing of the project but :mod:`tdflow.errors`, so every layer can use it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from tdflow.errors import TdflowError

_C = TypeVar("_C", bound="FrozenConfig")

RANGE_KEY = "tdflow_range"
"""The key of a field's :class:`Range` in its ``dataclasses.field`` metadata."""

ADDED_KEY = "tdflow_added"
"""The metadata key of a field added after caches were keyed by its config (``ranged(..., added=True)``)."""


@dataclasses.dataclass(frozen=True)
class Range:
    """What :func:`ranged` declares about a field. ``lo`` / ``hi``: the interval of a number (of each element of
    a tuple of numbers); ``None`` = unbounded, except that an int's ``lo`` defaults to 1. Int bounds are
    closed. ``choices``: the values a string field may take; ``what`` names them in the error message."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[Any, ...] | None = None
    what: str = ""


_NO_RANGE = Range()


def ranged(default: Any = dataclasses.MISSING, *, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False, hi_open: bool = False, choices: tuple[Any, ...] | None = None,
           what: str = "", default_factory: Any = dataclasses.MISSING, added: bool = False) -> Any:
    """A dataclass field with its range declared (``dataclasses.field(default=..., metadata=...)``); the
    module docstring shows the forms. :func:`check_fields` enforces it.

    ``added=True``: a field added after files were cached under keys that hash the config (:func:`cache_key_dict`).
    At its default it is left out of those keys, so the caches made before it existed stay valid; its default
    must therefore compute exactly what the code computed before the field existed (a test pins such keys).
    """
    rng = Range(lo, hi, lo_open, hi_open, None if choices is None else tuple(choices), what)
    meta = {RANGE_KEY: rng, ADDED_KEY: True} if added else {RANGE_KEY: rng}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def cache_key_dict(cfg: Any) -> dict[str, Any]:
    """``dataclasses.asdict(cfg)`` without the fields declared ``added=True`` that hold their default: what a
    cache key hashes, so that adding a field (at a default that changes nothing) keeps every key."""
    d = dataclasses.asdict(cfg)
    for f in dataclasses.fields(cfg):
        if f.metadata.get(ADDED_KEY) and f.default is not dataclasses.MISSING and d[f.name] == f.default:
            del d[f.name]
    return d


# ---------------------------------------------------------------------------------------------- checkers


def check_int(name: str, value: Any, minimum: int = 1, maximum: int | None = None) -> int:
    """``value`` as an int if it is an integer (not a bool) in ``[minimum, maximum]``, else raise."""
    what = f"an integer >= {minimum}" if maximum is None else f"an integer in [{minimum}, {maximum}]"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TdflowError(f"{name} must be {what}, got {value!r}")
    v = int(value)
    if v < minimum or (maximum is not None and v > maximum):
        raise TdflowError(f"{name} must be {what}, got {value!r}")
    return v


def _interval(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    if hi == math.inf:
        return "be a finite number" + ("" if lo == -math.inf else f" {'>' if lo_open else '>='} {lo:g}")
    if lo == -math.inf:
        return f"be a finite number {'<' if hi_open else '<='} {hi:g}"
    return f"lie in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


def check_number(name: str, value: Any, lo: float = -math.inf, hi: float = math.inf, *,
                 lo_open: bool = False, hi_open: bool = False) -> float:
    """``value`` as a float if it is a finite real number (not a bool, not a string) in the interval
    ``lo .. hi`` (each end open or closed), else raise."""
    what = _interval(lo, hi, lo_open, hi_open)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TdflowError(f"{name} must {what}, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise TdflowError(f"{name} must {what}, got {value!r}")
    if v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
        raise TdflowError(f"{name} must {what}, got {value!r}")
    return v


def check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise TdflowError(f"{name} must be True or False, got {value!r}")
    return value


def check_widths(name: str, value: Any) -> tuple[int, ...]:
    """A non-empty tuple (or list) of positive ints."""
    if not isinstance(value, (tuple, list)) or len(value) == 0:
        raise TdflowError(f"{name} must be a non-empty tuple of positive integers, got {value!r}")
    for w in value:
        if isinstance(w, bool) or not isinstance(w, numbers.Integral) or w < 1:
            raise TdflowError(f"{name} must be a non-empty tuple of positive integers, got {value!r}")
    return tuple(int(w) for w in value)


def check_choice(name: str, value: Any, choices: tuple[Any, ...], what: str = "") -> Any:
    """``value`` if it is one of ``choices`` (compared with its type, so ``1`` is not ``True``), else raise."""
    if not any(type(value) is type(c) and value == c for c in choices):
        about = f" ({what})" if what else ""
        raise TdflowError(f"{name} must be one of {', '.join(str(c) for c in choices)}{about}, got {value!r}")
    return value


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    """The resolved type hints of a config class (``from __future__ import annotations`` makes them strings)."""
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _is_union(hint: Any) -> bool:
    return typing.get_origin(hint) in (typing.Union, types.UnionType)


def check_fields(cfg: Any) -> None:
    """Check every field of the dataclass instance ``cfg`` against its type hint and its :func:`ranged`
    declaration (module docstring); the first bad field raises one :class:`TdflowError` line."""
    hints = _hints(type(cfg))
    for f in dataclasses.fields(cfg):
        _check_value(f"{type(cfg).__name__}.{f.name}", getattr(cfg, f.name), hints.get(f.name, Any),
                     f.metadata.get(RANGE_KEY, _NO_RANGE))


def _check_value(name: str, value: Any, hint: Any, rng: Range) -> None:
    if _is_union(hint):
        members = tuple(a for a in typing.get_args(hint) if a is not type(None))
        if value is None and len(members) < len(typing.get_args(hint)):
            return
        if len(members) == 1:
            hint = members[0]
        else:  # a union of several types: the value is one of them (the config's own rule says more)
            plain = tuple(m for m in members if isinstance(m, type))
            if len(plain) == len(members) and not isinstance(value, plain):
                raise TdflowError(f"{name} must be {' or '.join(m.__name__ for m in plain)}, got {value!r}")
            if rng.choices is not None:
                check_choice(name, value, rng.choices, rng.what)
            return
    if hint is bool:
        check_bool(name, value)
    elif hint is int:
        check_int(name, value, 1 if rng.lo is None else int(rng.lo), None if rng.hi is None else int(rng.hi))
    elif hint is float:
        _check_float(name, value, rng)
    elif hint is str:
        if not isinstance(value, str):
            raise TdflowError(f"{name} must be a string, got {value!r}")
    elif typing.get_origin(hint) is tuple:
        _check_tuple(name, value, typing.get_args(hint), rng)
    elif typing.get_origin(hint) is typing.Literal:
        check_choice(name, value, typing.get_args(hint), rng.what)
    elif isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if not isinstance(value, hint):
            raise TdflowError(f"{name} must be a {hint.__name__}, got {type(value).__name__}")
        check_fields(value)
    if rng.choices is not None:
        check_choice(name, value, rng.choices, rng.what)


def _check_float(name: str, value: Any, rng: Range) -> None:
    check_number(name, value, -math.inf if rng.lo is None else rng.lo, math.inf if rng.hi is None else rng.hi,
                 lo_open=rng.lo_open, hi_open=rng.hi_open)


def _check_tuple(name: str, value: Any, args: tuple[Any, ...], rng: Range) -> None:
    if len(args) == 2 and args[1] is Ellipsis:
        if args[0] is int:
            check_widths(name, value)
            return
        if not isinstance(value, (tuple, list)):
            raise TdflowError(f"{name} must be a tuple, got {value!r}")
        elems = [args[0]] * len(value)
    else:
        if not isinstance(value, (tuple, list)) or len(value) != len(args):
            noun = "numbers" if all(a is float for a in args) else "values"
            raise TdflowError(f"{name} must be a tuple of {len(args)} {noun}, got {value!r}")
        elems = list(args)
    for i, (v, h) in enumerate(zip(value, elems)):
        _check_value(f"{name}[{i}]", v, h, dataclasses.replace(rng, choices=None))


def _normalise_tuples(cfg: Any) -> None:
    """Store a list given for a tuple field as a tuple, with Python ints and floats (hashable, JSON-ready)."""
    hints = _hints(type(cfg))
    for f in dataclasses.fields(cfg):
        hint, value = hints.get(f.name), getattr(cfg, f.name)
        if typing.get_origin(hint) is not tuple or not isinstance(value, (tuple, list)):
            continue
        args = typing.get_args(hint)
        elems = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        object.__setattr__(cfg, f.name, tuple(int(v) if h is int else float(v) if h is float else v
                                              for v, h in zip(value, elems)))


# ---------------------------------------------------------------------------------------------- the base


class FrozenConfig:
    """What every frozen dataclass config of the project shares (TD3, FB, RND, the dynamics model, the
    planners): construction runs :func:`check_fields` (the ranges declared at the fields with :func:`ranged`)
    and stores tuple fields as tuples; ``replace`` with the one unknown-field check; ``to_dict`` / ``from_dict``
    for JSON (tuple fields are written as lists and read back as tuples). ``replace`` and ``from_dict`` build a
    new config, so they are checked too. A subclass's ``__post_init__`` holds only rules across fields and
    calls ``super().__post_init__()`` first."""

    def __post_init__(self) -> None:
        check_fields(self)
        _normalise_tuples(self)

    def replace(self: _C, **overrides: Any) -> _C:
        """A copy with ``overrides`` (unknown names raise a one-line TdflowError)."""
        known = {f.name for f in dataclasses.fields(self)}  # type: ignore[arg-type]
        bad = sorted(set(overrides) - known)
        if bad:
            raise TdflowError(f"{type(self).__name__}: unknown field(s) {', '.join(bad)}; "
                              f"known: {', '.join(sorted(known))}")
        return dataclasses.replace(self, **overrides)  # type: ignore[type-var]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)  # type: ignore[call-overload]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls: type[_C], d: dict[str, Any]) -> _C:
        """The config of ``d`` (a ``to_dict`` output): the defaults, replaced by ``d``'s fields."""
        base = cls()
        return base.replace(**{k: tuple(v) if isinstance(getattr(base, k, None), tuple) and isinstance(v, list)
                               else v for k, v in d.items()})


def pick_preset(table: Mapping[str, _C], name: str, what: str, **overrides: Any) -> _C:
    """``table[name]`` with ``overrides`` applied; ``what`` names the table in the one-line error of an unknown
    preset (``"TD3"`` gives "unknown TD3 preset 'x'; choose from paper, cpu"). Unknown fields are refused by
    :meth:`FrozenConfig.replace`."""
    if name not in table:
        raise TdflowError(f"unknown {what} preset {name!r}; choose from {', '.join(table)}")
    return table[name].replace(**overrides) if overrides else table[name]
