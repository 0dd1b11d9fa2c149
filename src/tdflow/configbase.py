"""The base of the project's frozen dataclass configs and the one accessor of their preset tables.

Imports nothing of the project but :mod:`tdflow.errors`, so every layer (data collection, policies, FB,
planning) can use it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, TypeVar

from tdflow.errors import TdflowError

_C = TypeVar("_C", bound="FrozenConfig")


class FrozenConfig:
    """What every frozen dataclass config of the project shares (TD3, FB, the dynamics model, the planners):
    ``replace`` with the one unknown-field check, and ``to_dict`` / ``from_dict`` for JSON (tuple fields are
    written as lists and read back as tuples). Range and type checks stay in each config's ``__post_init__``,
    which ``replace`` and ``from_dict`` run."""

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
