"""OGBench's point mazes through ``tdflow run``: the ``ogbench`` experiment at the tiny preset, end to end.

Data (the local generator), the distilled waypoint oracle, the Monte-Carlo ground truth, one TD²-CFM row and
the report, all real and all a few steps (~20 s on 2 busy cores).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tdflow.cli import main
from tdflow.experiments.presets import get_preset
from tdflow.experiments.runner import plan_rows

TASK = "ogbench-pointmaze-medium-task1"


def test_presets_and_planned_rows() -> None:
    assert [k.task for k, _ in plan_rows(get_preset("ogbench", "tiny"))] == [TASK, TASK]
    assert {k.task for k, _ in plan_rows(get_preset("ogbench-large", "cpu"))} == {"ogbench-pointmaze-large-task3"}
    # another maze's task in the same experiment: its data is collected for its own domain
    rows = plan_rows(get_preset("ogbench", "tiny"), tasks=["ogbench-pointmaze-large-task2"], methods=["td2-cfm"])
    assert [k.row_id for k, _ in rows] == ["ogbench-pointmaze-large-task2__td2-cfm__g0.99__s0"]


def test_bad_tasks_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "ogbench", "--preset", "tiny", "--tasks", "maze-loop", "--list"]) == 2
    assert "tdflow: error: task maze-loop: the 'waypoint-bc' policy is the OGBench mazes' waypoint oracle" in \
        capsys.readouterr().err
    assert main(["run", "ogbench", "--preset", "tiny", "--tasks", "ogbench-pointmaze-medium-task9", "--list"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tdflow: error: unknown task 'ogbench-pointmaze-medium-task9'") and err.count("\n") == 1
    # a TD3 experiment's RND data does not exist for an OGBench maze: the collection refuses it before any work
    assert main(["run", "table1", "--preset", "tiny", "--tasks", "ogbench-pointmaze-medium-task1", "--methods",
                 "td2-cfm", "--seeds", "1", "--jobs", "1", "--out", str(tmp_path / "run"), "--cache",
                 str(tmp_path / "cache")]) == 2
    err = capsys.readouterr().err
    assert "tdflow: error: unknown collection algo 'rnd' for ogbench-pointmaze-medium" in err and err.count("\n") == 1


def test_tiny_run_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("ogbench")
    out, cache = tmp_path / "run", tmp_path / "cache"
    argv = ["run", "ogbench", "--preset", "tiny", "--methods", "td2-cfm", "--episodes", "1", "--jobs", "1",
            "--out", str(out), "--cache", str(cache)]
    assert main(argv) == 0
    data = cache / "data" / "ogbench-pointmaze-medium-oracle-noisy-1000-s0-tiny"
    assert json.loads((data / "metadata.json").read_text())["algo"] == "oracle-noisy"
    row = json.loads((out / "rows" / f"{TASK}__td2-cfm__g0.99__s0.json").read_text())
    assert row["preset"] == "ogbench/tiny" and row["domain"] == "ogbench-pointmaze-medium"
    assert np.isfinite(row["metrics"]["emd_euclidean"]) and np.isfinite(row["metrics"]["nll"])
    assert row["eval"]["num_starts"] == 2 and row["inputs"]["policy_returns"]["policy"] == "waypoint-bc"
    assert "__waypoint-bc-" in Path(row["inputs"]["policy"]).name
    assert "success" in capsys.readouterr().out  # the policy line: the oracle's success rate, not a TD3 return
    assert main(argv) == 0  # a second run finds the row done
    assert "1 already done" in capsys.readouterr().out
    assert main(["report", str(out), "--no-figures"]) == 0
    text = next((out / "report").glob("*.md")).read_text()
    assert "distilled waypoint oracle: success" in text and "not in the paper's tables" in text
