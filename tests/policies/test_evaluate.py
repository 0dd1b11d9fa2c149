"""``evaluate_return`` closes every simulator env it built: after the episodes, when the policy raises, and when
building a later env fails."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from tdflow.envs import make as real_make
from tdflow.policies import evaluate

TASK = "maze-loop"


class Record:
    """Wraps the factory ``evaluate`` uses: every env it builds, and every close of one (by index)."""

    def __init__(self, fail_at: int | None = None) -> None:
        self.made: list[Any] = []
        self.closed: list[int] = []
        self.fail_at = fail_at

    def make(self, task: str, seed: int = 0) -> Any:
        if self.fail_at is not None and len(self.made) == self.fail_at:
            raise RuntimeError("simulator failed to build")
        env = real_make(task, seed=seed)
        index, close = len(self.made), env.close

        def recorded_close() -> None:
            self.closed.append(index)
            close()

        env.close = recorded_close  # type: ignore[method-assign]
        self.made.append(env)
        return env


@pytest.fixture
def record(monkeypatch: pytest.MonkeyPatch) -> Record:
    rec = Record()
    monkeypatch.setattr(evaluate, "make", rec.make)
    return rec


def test_envs_closed_after_the_episodes(record: Record) -> None:
    returns = evaluate.evaluate_return(lambda obs: np.zeros((len(obs), 2)), TASK, episodes=3, seed=0)
    assert returns.shape == (3,)
    assert len(record.made) == 3 and sorted(record.closed) == [0, 1, 2]
    with pytest.raises(AttributeError):  # closed for real: the physics' native data is gone
        record.made[0].reset()


def test_envs_closed_when_the_policy_raises(record: Record) -> None:
    calls = []

    def policy(obs: np.ndarray) -> np.ndarray:
        calls.append(1)
        if len(calls) == 5:
            raise ValueError("policy broke")
        return np.zeros((len(obs), 2))

    with pytest.raises(ValueError, match="policy broke"):
        evaluate.evaluate_return(policy, TASK, episodes=2, seed=0)
    assert len(record.made) == 2 and sorted(record.closed) == [0, 1]


def test_envs_closed_when_the_policy_does_not_fit(record: Record) -> None:
    class WrongDims:
        def check_compatible(self, **kw: Any) -> None:
            raise ValueError(f"wrong dims for {kw['task']}")

        def __call__(self, obs: np.ndarray) -> np.ndarray:
            raise AssertionError("never called")

    with pytest.raises(ValueError, match="wrong dims"):
        evaluate.evaluate_return(WrongDims(), TASK, episodes=2)
    assert sorted(record.closed) == [0, 1]


def test_built_envs_closed_when_a_later_one_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    rec = Record(fail_at=2)
    monkeypatch.setattr(evaluate, "make", rec.make)
    with pytest.raises(RuntimeError, match="failed to build"):
        evaluate.evaluate_return(lambda obs: np.zeros((len(obs), 2)), TASK, episodes=4)
    assert len(rec.made) == 2 and sorted(rec.closed) == [0, 1]


def test_close_is_idempotent() -> None:
    env = real_make(TASK, seed=0)
    env.reset()
    env.close()
    env.close()
