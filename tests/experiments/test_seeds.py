"""``tdflow run --seeds``: the count form (``N`` = seeds 0..N-1, as before), explicit lists and ranges."""

from __future__ import annotations

import argparse

import pytest

from tdflow.cliargs import seed_list
from tdflow.errors import TdflowError
from tdflow.experiments.presets import get_preset
from tdflow.experiments.runner import plan_rows, seed_range


def test_seed_list_forms():
    assert seed_list("3") == (0, 1, 2)  # the count form, kept for old command lines
    assert seed_list("1") == (0,)
    assert seed_list("3,4") == (3, 4) and seed_list("0-2") == (0, 1, 2) and seed_list("4-4") == (4,)
    assert seed_list(" 0-2, 7 ") == (0, 1, 2, 7) and seed_list("5,1") == (5, 1)  # the order given
    for bad, why in [("0", "count must be an integer >= 1"), ("-2", "is not a seed"), ("abc", "count"),
                     ("2-0", "runs backwards"), ("1,1", "seed 1 is given twice"), ("0-2,2", "given twice"),
                     ("3,", "expected a count"), ("", "expected a count"), ("1-x", "is not a seed"),
                     ("1--2", "is not a seed")]:
        with pytest.raises(argparse.ArgumentTypeError, match=why):
            seed_list(bad)


def test_plan_rows_takes_a_count_or_the_seeds():
    preset = get_preset("table1", "tiny")
    ids = lambda rows: sorted({k.seed for k, _ in rows})  # noqa: E731
    assert ids(plan_rows(preset, ["maze-loop"], ["td-cfm"])) == list(range(preset.seeds))
    assert ids(plan_rows(preset, ["maze-loop"], ["td-cfm"], 2)) == [0, 1]
    assert ids(plan_rows(preset, ["maze-loop"], ["td-cfm"], (3, 4))) == [3, 4]
    assert seed_range(2, None) == (0, 1) and seed_range(2, [7]) == (7,)
    for bad in (0, [], [1, 1], [-1]):
        with pytest.raises(TdflowError, match="--seeds"):
            plan_rows(preset, ["maze-loop"], ["td-cfm"], bad)


def test_run_list_with_seeds_tasks_and_methods(capsys):
    from tdflow.cli import main

    base = ["run", "table1", "--preset", "tiny", "--tasks", "maze-loop", "--methods", "td-cfm", "--list"]
    assert main([*base, "--seeds", "3,4"]) == 0
    seeds = [line.split()[0].rsplit("__s", 1)[1] for line in capsys.readouterr().out.splitlines()]
    assert seeds and sorted(set(seeds)) == ["3", "4"]
    assert main([*base, "--seeds", "0-2"]) == 0
    assert {line.split()[0].rsplit("__s", 1)[1] for line in capsys.readouterr().out.splitlines()} == {"0", "1", "2"}
    assert main([*base, "--seeds", "2"]) == 0
    assert {line.split()[0].rsplit("__s", 1)[1] for line in capsys.readouterr().out.splitlines()} == {"0", "1"}
    assert main([*base, "--seeds", "2-0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--seeds" in err and "runs backwards" in err and "\n" not in err


@pytest.mark.parametrize("argv", [["run", "table1"], ["bench", "quality"], ["bench", "ogbench"],
                                  ["gpi-study", "maze"]])
def test_every_command_with_seeds_takes_lists_and_ranges(argv, capsys):
    import importlib

    from tdflow.cli import COMMANDS

    parser = argparse.ArgumentParser(prog=f"tdflow {argv[0]}")  # as tdflow.cli.main builds it
    importlib.import_module(COMMANDS[argv[0]][0]).add_arguments(parser)
    assert parser.parse_args([*argv[1:], "--seeds", "0-2,5"]).seeds == (0, 1, 2, 5)
    assert parser.parse_args([*argv[1:], "--seeds", "3"]).seeds == (0, 1, 2)  # the count form
    with pytest.raises(SystemExit):
        parser.parse_args([*argv[1:], "--seeds", "2-0"])
    assert "runs backwards" in capsys.readouterr().err


def test_the_planning_study_runs_the_seeds_given(tmp_path):
    from tdflow.experiments import planning_study as study

    p = study.get_study_preset("maze", "tiny")
    with pytest.raises(TdflowError, match="--seeds"):
        study.run_study(p, tmp_path / "run", tmp_path / "cache", seeds=[1, 1])
    assert not (tmp_path / "cache").exists()  # refused before any work
