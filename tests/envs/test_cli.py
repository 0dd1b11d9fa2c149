"""`tdflow tasks` through the real CLI dispatch."""

from __future__ import annotations

from tdflow.cli import main


def test_tasks_lists_all(capsys):
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "maze-fast_slow" in out and "quadruped-jump" in out
    assert len([line for line in out.splitlines() if "-" in line.split()[0]]) == 23


def test_tasks_check_small(capsys):
    assert main(["tasks", "--check", "--steps", "60", "--tasks", "maze-loop", "cheetah-run"]) == 0
    out = capsys.readouterr().out
    assert "maze-loop" in out and "cheetah-run" in out and "steps/s" in out


def test_tasks_check_unknown_name(capsys):
    assert main(["tasks", "--check", "--tasks", "maze-lop"]) == 2
    err = capsys.readouterr().err
    assert "tdflow: error: unknown task 'maze-lop'; did you mean maze-loop" in err
