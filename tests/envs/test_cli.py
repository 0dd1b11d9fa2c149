"""`tdflow tasks` through the real CLI dispatch."""

from __future__ import annotations

import pytest

from tdflow.cli import main


def test_tasks_lists_all(capsys):
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "maze-fast_slow" in out and "quadruped-jump" in out
    rows = [line.split() for line in out.splitlines() if "-" in line.split()[0]]
    assert len(rows) == 33  # the 23 built-in tasks, then OGBench's 10 (listed with or without the package)
    domains = {r[0]: r[1] for r in rows}
    assert domains["walker-run"] == "walker" and domains["maze-loop"] == "maze"
    assert domains["ogbench-pointmaze-medium-task1"] == "ogbench-pointmaze-medium"
    assert domains["ogbench-pointmaze-large-task5"] == "ogbench-pointmaze-large"


def test_tasks_check_small(capsys):
    assert main(["tasks", "--check", "--steps", "60", "--tasks", "maze-loop", "cheetah-run"]) == 0
    out = capsys.readouterr().out
    assert "maze-loop" in out and "cheetah-run" in out and "steps/s" in out


def test_tasks_check_unknown_name(capsys):
    assert main(["tasks", "--check", "--tasks", "maze-lop"]) == 2
    err = capsys.readouterr().err
    assert "tdflow: error: unknown task 'maze-lop'; did you mean maze-loop" in err


def test_tasks_check_ogbench(capsys):
    pytest.importorskip("ogbench")
    assert main(["tasks", "--check", "--steps", "300", "--episode-steps", "100", "--tasks",
                 "ogbench-pointmaze-medium-task3"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("ogbench-pointmaze-medium-task3"))
    assert line.split()[-1] == "yes" and 0.0 < float(line.split()[-2]) < 1.0  # the goal both hit and missed
    assert "ogbench-pointmaze-medium" in out.split("throughput")[1]
