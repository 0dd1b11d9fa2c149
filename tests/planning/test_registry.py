"""The planner registry and the Planner contract: every built-in planner satisfies it, and a planner added
with one ``register`` call is offered by ``tdflow plan`` and run by the study's row code (stubs, no training)."""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import pytest
import torch

import tdflow.planning.cli as plan_cli
from tdflow.errors import TdflowError
from tdflow.experiments import planning_study as study
from tdflow.planning.base import Planner
from tdflow.planning.latency import latency_summary
from tdflow.planning.registry import PLANNERS, PlannerInputs, PlannerSpec, get_planner, register, row_kind
from tdflow.policies.base import Policy

from .standin_fb import StandInFB
from .test_gpi import ShiftGHM
from .test_mppi import PointMass

TASK = "maze-reach_top_left"


class DummyPlanner(Policy):
    """Always the zero action; records one latency entry per call."""

    def __init__(self, fb, task: str, w_r, seed: int = 0) -> None:
        self.obs_dim, self.action_dim, self.task, self.seed = fb.obs_dim, fb.action_dim, task, seed
        self.w_r = w_r
        self.reset()

    def reset(self) -> None:
        self.latency: list[tuple[float, float]] = []

    def check_compatible(self, task: str, obs_dim: int, action_dim: int, source: str = "env") -> None:
        if task != self.task:
            raise TdflowError(f"{source}: dummy planner is for {self.task}")
        self.reset()

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        self.latency.append((0.0, 0.0))
        return torch.zeros(obs.shape[0], self.action_dim)

    def latency_summary(self) -> dict[str, float]:
        return latency_summary(self.latency, 1)

    def choice_summary(self) -> dict[str, float]:
        return {"dummy": 1.0}


@pytest.fixture()
def dummy():
    spec = register(PlannerSpec("dummy", lambda x: DummyPlanner(x.fb, x.task, x.w_r, x.seed),
                                "always the zero action (a test planner)"))
    try:
        yield spec
    finally:
        PLANNERS.pop("dummy")


def test_builtin_specs_are_consistent():
    assert list(PLANNERS)[:6] == ["fb", "fb-gpi", "gpi", "gpi-crn", "switching", "mppi"]
    assert plan_cli.planner_choices() == ["fb", "fb-gpi", "gpi", "gpi-crn", "switching"]  # MPPI needs dynamics
    assert get_planner("gpi-crn").config("tiny").common_noise is True
    assert get_planner("gpi-crn").config("tiny", common_noise=False).common_noise is True  # fixed wins
    assert get_planner("gpi").config("tiny").common_noise is False and get_planner("fb").config("tiny") is None
    assert row_kind("gpi-crn-td2-cfm", "td2-cfm") == "gpi-crn" and row_kind("mppi", None) == "mppi"
    for spec in PLANNERS.values():
        assert set(spec.options) <= set(plan_cli.PLANNER_OPTIONS), spec.name
    with pytest.raises(TdflowError, match="unknown planner 'gpy'; choose from fb, fb-gpi"):
        get_planner("gpy")
    with pytest.raises(TdflowError, match="already registered"):
        register(PLANNERS["fb"])
    with pytest.raises(TdflowError, match="unknown model"):
        PlannerSpec("x", lambda x: None, "", needs=frozenset({"world-model"}))  # type: ignore[arg-type,return-value]
    with pytest.raises(TdflowError, match="needs 'ghm'"):
        PlannerSpec("x", lambda x: None, "", per_method="all")  # type: ignore[arg-type,return-value]


def test_every_builtin_planner_keeps_the_contract():
    """Each registered planner, built from one PlannerInputs, is a Planner: act, reset, records."""
    fb = StandInFB(z_dim=8)
    w_r = fb.sample_z_uniform(1, torch.Generator().manual_seed(1))[0]
    models = {"ghm": ShiftGHM(gamma=0.99), "ghm_switch": ShiftGHM(gamma=0.95), "dynamics": PointMass()}
    obs = np.zeros((2, 4), np.float32)
    for name, spec in PLANNERS.items():
        cfg = spec.config("tiny", candidates="random") if spec.candidates else spec.config("tiny")
        x = PlannerInputs(TASK, fb, w_r, cfg, seed=0, **{m: models[m] for m in spec.needs})
        planner = spec.build(x)
        assert isinstance(planner, Planner), name
        planner.check_compatible(TASK, 4, 2, source="test")
        a1 = planner(obs)
        assert a1.shape == (2, 2) and np.all(np.abs(a1) <= 1.0), name
        assert planner.latency_summary()["planning_steps"] >= (0 if name == "fb" else 1), name
        assert isinstance(planner.choice_summary(), dict), name
        planner.reset()
        assert planner.latency_summary()["planning_steps"] == 0, name
        np.testing.assert_array_equal(planner(obs), a1, err_msg=name)  # reset restarts the random streams
    with pytest.raises(TdflowError, match="needs a ghm model"):
        get_planner("gpi").build(PlannerInputs(TASK, fb, w_r, get_planner("gpi").config("tiny")))


def test_a_registered_planner_is_offered_by_the_plan_cli(dummy):
    parser = argparse.ArgumentParser()
    plan_cli.add_arguments(parser)
    choices = next(a.choices for a in parser._actions if a.dest == "planner")
    assert "dummy" in choices and "mppi" not in choices
    args = parser.parse_args([TASK, "--fb", "f", "--planner", "dummy", "--preset", "tiny"])
    pcfg, run_cfg = plan_cli._config(args, dummy)
    assert pcfg is None and run_cfg.episodes == 1  # the run settings of a planner without config
    plan_cli._check_models(args, dummy)
    with pytest.raises(TdflowError, match="--planner dummy uses no GHM"):
        plan_cli._check_models(parser.parse_args([TASK, "--fb", "f", "--planner", "dummy", "--ghm", "g"]), dummy)
    with pytest.raises(TdflowError, match="--num-samples does not apply to --planner dummy"):
        plan_cli._config(parser.parse_args([TASK, "--fb", "f", "--planner", "dummy", "--num-samples", "2"]), dummy)
    fb = StandInFB(z_dim=8)
    planner = plan_cli._planner(args, dummy, pcfg, fb, fb.project(torch.ones(8)), None, "cpu")
    assert isinstance(planner, DummyPlanner) and isinstance(planner, Planner)


def test_a_registered_planner_runs_in_the_study(dummy, tmp_path, monkeypatch):
    """The study's rows, dispatch, row file and report take a new planner from the registry alone."""
    p = dataclasses.replace(study.get_study_preset("maze", "tiny"), planners=("dummy", "fb"))
    assert study.planner_rows(p) == [("dummy", None, None, "dummy"), ("fb", None, None, "fb")]
    fb = StandInFB(z_dim=8)

    class Data:
        def transitions(self):
            return self

    def no_training(*args, **kwargs):
        raise AssertionError("the study must not train models these planners do not need")

    def evaluate(planner, task, episodes, seed, progress):  # a few steps instead of the simulator's episodes
        planner.check_compatible(task, 4, 2)
        for _ in range(3):
            planner(np.zeros((episodes, 4), np.float32))
        return np.full(episodes, 7.0)

    def no_fb_file(p, data, seed, models, progress, fingerprint=None):  # load_fb is the stand-in below
        return fb, models / f"fb_s{seed}.safetensors"

    monkeypatch.setattr(study, "ensure_data", lambda *a, **k: (tmp_path, 0.0))
    monkeypatch.setattr(study, "load", lambda *a, **k: Data())
    monkeypatch.setattr(study, "ensure_fb", no_fb_file)
    monkeypatch.setattr(study, "load_fb", lambda *a, **k: fb)
    monkeypatch.setattr(study, "ensure_ghm", no_training)
    monkeypatch.setattr(study, "ensure_dynamics", no_training)
    monkeypatch.setattr(study, "infer_task", lambda *a: (fb.project(torch.ones(8)), None, 5))
    monkeypatch.setattr(study, "evaluate_return", evaluate)
    assert study.run_study(p, tmp_path, tmp_path / "cache", progress=False) == 2
    row = json.loads((tmp_path / "rows" / f"{TASK}__dummy__none__s0.json").read_text())
    assert row["planner"] == "dummy" and (tmp_path / "rows" / f"{TASK}__fb__none__s0.json").is_file()
    assert row["returns"] == [7.0] * p.episodes and row["latency"]["planning_steps"] == 3
    assert row["choices"] == {"dummy": 1.0} and row["config"] is None
    report = study.write_report(tmp_path).read_text()
    header = next(line for line in report.splitlines() if line.startswith("| Task |"))
    assert header == "| Task | fb | dummy |"  # registry order: built-ins first, then the new planner


def test_study_cli_accepts_a_registered_planner(dummy, tmp_path, monkeypatch):
    seen = {}
    monkeypatch.setattr(study, "run_study", lambda p, *a, **k: seen.setdefault("planners", p.planners) and 0)
    monkeypatch.setattr(study, "write_report", lambda out: out / "report.md")
    args = argparse.Namespace(domain="maze", preset="tiny", planners="dummy,fb", out=str(tmp_path), cache=None,
                              data=None, report_only=False, seeds=None, jobs=1, threads=1)
    assert study.run(args) == 0 and seen["planners"] == ("dummy", "fb")
    with pytest.raises(TdflowError, match="unknown planner 'dumy'"):
        study.run(argparse.Namespace(**{**vars(args), "planners": "dumy"}))
