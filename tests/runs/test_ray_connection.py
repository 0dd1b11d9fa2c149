"""The Ray executor connects once per command: several stages (runs) on one executor share one local
instance, which stops when the command ends. Checked against a stand-in ``ray`` module that counts the calls,
so no Ray instance starts (the real executor runs are in test_executors.py and test_study_executors.py)."""

from __future__ import annotations

import sys
import types
from typing import Any

import pytest

from tdflow.runs import executors
from tdflow.runs.executors import RAY_NICENESS, RayExecutor, close_executors


class FakeRay(types.ModuleType):
    def __init__(self) -> None:
        super().__init__("ray")
        self.up = False
        self.inits: list[str] = []
        self.shutdowns = 0

    def is_initialized(self) -> bool:
        return self.up

    def init(self, address: str, **_: Any) -> None:
        assert not self.up, "ray.init twice"
        self.up = True
        self.inits.append(address)

    def shutdown(self) -> None:
        self.up = False
        self.shutdowns += 1


@pytest.fixture()
def fake_ray(monkeypatch: pytest.MonkeyPatch) -> FakeRay:
    fake = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.setattr(executors, "_CONNECTED", [])
    return fake


def test_stages_on_one_executor_start_ray_once(fake_ray: FakeRay) -> None:
    ex = RayExecutor()
    for _ in range(3):  # gpi-study: models, GHMs, planner rows
        assert ex._init() is fake_ray
    assert fake_ray.inits == ["local"] and fake_ray.shutdowns == 0
    close_executors()
    assert fake_ray.shutdowns == 1 and not fake_ray.up
    close_executors()  # nothing left to close
    assert fake_ray.shutdowns == 1
    ex._init()  # a later run connects again
    assert fake_ray.inits == ["local", "local"]
    ex.close()
    assert fake_ray.shutdowns == 2


def test_a_callers_connection_is_used_and_left_open(fake_ray: FakeRay) -> None:
    fake_ray.up = True  # the caller's own ray.init
    ex = RayExecutor(address="auto")
    ex._init()
    ex.close()
    close_executors()
    assert fake_ray.inits == [] and fake_ray.shutdowns == 0 and fake_ray.up


def test_the_command_closes_its_connection(fake_ray: FakeRay, monkeypatch: pytest.MonkeyPatch) -> None:
    from tdflow import cli

    def command(argv: list[str] | None) -> int:
        RayExecutor(address="10.0.0.1:6379")._init()
        return 0

    monkeypatch.setattr(cli, "_main", command)
    assert cli.main([]) == 0
    assert fake_ray.inits == ["10.0.0.1:6379"] and fake_ray.shutdowns == 1 and not fake_ray.up


def test_a_local_instance_runs_its_rows_at_the_drivers_priority(fake_ray: FakeRay,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    monkeypatch.delenv(RAY_NICENESS, raising=False)
    RayExecutor(address="10.0.0.1:6379")._init()  # a cluster's workers: as its raylets were started
    assert RAY_NICENESS not in os.environ
    close_executors()
    RayExecutor()._init()  # a local instance started here: Ray's default would be niceness 15
    assert os.environ.get(RAY_NICENESS) == str(os.nice(0))
    close_executors()
    monkeypatch.setenv(RAY_NICENESS, "7")  # the user's choice stands
    RayExecutor()._init()
    assert os.environ.get(RAY_NICENESS) == "7"
