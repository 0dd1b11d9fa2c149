"""``LoadedData`` (what a data file held) and ``checked_transitions``: a module of their own, below every
reader (``data/formats.py`` and the OGBench reader ``data/ogbench.py``, which ``formats`` imports), so that each
reader imports them at module top."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tdflow.errors import TdflowError


@dataclass(frozen=True, eq=False)  # arrays: no element-wise __eq__
class LoadedData:
    """What :func:`tdflow.data.formats.read_data` found: the transitions and what else the file holds.

    Attributes:
        transitions: ``tdflow.Transitions(obs, action, next_obs)`` (GHM states for ExORL / URLB folders).
        format: one of :data:`tdflow.data.formats.FORMATS`. source: the path read.
        reward: ``(N,)`` float32 if the data has rewards (relabelled for ``task`` in an ExORL / URLB folder).
        terminal: ``(N,)`` bool if the data marks terminal transitions (ExORL / URLB: ``discount == 0``).
        domain: the tdflow domain of an ExORL / URLB folder, else None.
    """

    transitions: Any
    format: str
    source: Path
    reward: np.ndarray | None = None
    terminal: np.ndarray | None = None
    domain: str | None = None

    def __len__(self) -> int:
        return len(self.transitions)

    def summary(self) -> str:
        """One line: format, size, dims and what optional arrays there are."""
        t = self.transitions
        extra = [name for name, a in (("reward", self.reward), ("terminal", self.terminal)) if a is not None]
        terms = f", {int(self.terminal.sum())} terminal" if self.terminal is not None else ""
        dom = f", domain {self.domain}" if self.domain else ""
        return (f"{self.source} ({self.format}{dom}): {len(t)} transitions, state_dim {t.state_dim}, "
                f"action_dim {t.action_dim}{terms}; also {', '.join(extra) or 'no reward or terminal'}")


def checked_transitions(where: Path | str, obs: Any, action: Any, next_obs: Any) -> Any:
    """``Transitions(obs (N, ds), action (N, da), next_obs (N, ds))``; a bad array is one line naming ``where``."""
    # start-up cost: torch; reading the arrays needs none
    from tdflow.types import Transitions

    try:
        return Transitions(obs, action, next_obs)
    except TdflowError as e:
        raise TdflowError(f"{where}: {e}") from None
