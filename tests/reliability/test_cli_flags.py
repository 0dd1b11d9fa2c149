"""Every numeric flag of every ``tdflow`` subcommand refuses a bad value with one line and exit status 2.

The flags are found by walking each subcommand's parser as ``tdflow.cli.main`` builds it, so a flag added
later is covered too. Each one is given values that no flag accepts (negative, not a number, NaN; 0 for the
counts that must be >= 1) and must fail before any work with exactly one line on stderr that names it. The
last tests cover the checks that are not a single flag's type: output paths that are files or folders,
row files of the wrong shape, and an operating-system error during a command.
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

import pytest

from tdflow import cliargs
from tdflow.bench import BENCHES
from tdflow.cli import COMMANDS, main

CHECKED = {cliargs.positive_int, cliargs.nonneg_int, cliargs.finite_float, cliargs.positive_float,
           cliargs.nonneg_float, cliargs.unit_float, cliargs.discount, cliargs.out_file, cliargs.out_dir}


def command_parser(name: str, harden: bool = True) -> argparse.ArgumentParser:
    parser = cliargs.OneLineParser(prog=f"tdflow {name}")
    importlib.import_module(COMMANDS[name][0]).add_arguments(parser)
    return cliargs.harden(parser) if harden else parser


COMMAND_PATHS = [[c] for c in COMMANDS if c != "bench"] + [["bench", b] for b in BENCHES]


def _numeric(path: list[str]) -> list[argparse.Action]:
    acts = cliargs.numeric_actions(command_parser(path[0]))
    return [a for sub, a in acts if sub == path[1:]]


@pytest.mark.parametrize("path", COMMAND_PATHS, ids=[" ".join(p) for p in COMMAND_PATHS])
def test_every_numeric_flag_refuses_bad_values_in_one_line(path: list[str], capsys, monkeypatch) -> None:
    def ran(args: argparse.Namespace) -> int:
        raise AssertionError(f"tdflow {' '.join(path)} accepted a bad value and ran: {args}")

    # A value the parser wrongly accepts must fail the test, not start the command's work.
    monkeypatch.setattr(importlib.import_module(COMMANDS[path[0]][0]), "run", ran)
    actions = _numeric(path)
    assert actions, f"{path}: no numeric flags found"
    failures = []
    for action in actions:
        flag = action.option_strings[-1]
        bad = ["abc", "nan", "inf"] + ([] if action.type is cliargs.finite_float else ["-2"])
        if action.type in (cliargs.positive_int, cliargs.positive_float, cliargs.discount):
            bad.append("0")
        if action.type is cliargs.discount:
            bad += ["1", "1.5"]
        for value in bad:
            capsys.readouterr()
            try:
                rc = main([*path, flag, value])
            except AssertionError as e:
                failures.append(str(e))
                continue
            err = capsys.readouterr().err
            lines = err.strip().splitlines()
            if rc != 2 or len(lines) != 1 or flag not in lines[0] or "Traceback" in err:
                failures.append(f"{flag} {value}: rc {rc}, stderr {err!r}")
    assert not failures, "\n".join(failures)


def _required(parser: argparse.ArgumentParser) -> list[str]:
    """Valid values of the positionals and required flags, so that one flag at a time can be parsed."""
    out = []
    for a in parser._actions:
        if not a.option_strings and not isinstance(a, argparse._SubParsersAction) and a.nargs != 0:
            out.append(str(next(iter(a.choices))) if a.choices else "x")
        elif a.option_strings and a.required:
            out += [a.option_strings[-1], "0.5" if a.type is cliargs.discount else "x"]
    return out


# The subcommands that declare their flags with tdflow.cliargs's types themselves (any other, like the
# benchmarks, gets them from harden by the flag's name, as test_bench_flags_are_hardened checks).
EXPLICIT = ["tasks", "collect", "coverage", "train-policy", "train-fb", "ground-truth", "demo", "run", "gpi-study",
            "report", "train-ghm", "plan"]


@pytest.mark.parametrize("name", EXPLICIT)
def test_every_numeric_flag_has_a_checked_type_from_one_module(name: str) -> None:
    """These subcommands use ``tdflow.cliargs``'s types themselves (not bare int/float), and their boundary
    values parse: 0 for what may be 0, 1 for counts."""
    parser = command_parser(name, harden=False)
    bare = [a.option_strings[-1] for a in parser._actions if a.type in (int, float)]
    assert not bare, f"tdflow {name}: flags with a bare int/float type: {bare}"
    parser = cliargs.harden(parser)
    pos = _required(parser)
    for _, action in cliargs.numeric_actions(parser):
        ok = {cliargs.nonneg_int: "0", cliargs.positive_int: "1", cliargs.discount: "0.5",
              cliargs.unit_float: "1", cliargs.nonneg_float: "0"}.get(action.type)
        if ok is not None:
            ns = parser.parse_args([*pos, action.option_strings[-1], ok])
            assert getattr(ns, action.dest) == type(getattr(ns, action.dest))(ok)


def test_bench_flags_are_hardened() -> None:
    """The benchmarks' flags are declared with bare int/float: ``harden`` gives them checked types by name."""
    parser = command_parser("bench")
    by_flag = {(tuple(p), a.option_strings[-1]): a.type for p, a in cliargs.numeric_actions(parser)}
    assert by_flag[(("exact",), "--steps")] is cliargs.positive_int
    assert by_flag[(("exact",), "--seed")] is cliargs.nonneg_int
    assert by_flag[(("exact",), "--gamma")] is cliargs.discount
    assert by_flag[(("exact",), "--horizon-warmup")] is cliargs.unit_float
    assert by_flag[(("accuracy",), "--on-policy")] is cliargs.nonneg_int
    assert by_flag[(("plan-latency",), "--warmup")] is cliargs.nonneg_int
    assert by_flag[(("gradvar",), "--gammas")] is cliargs.discount
    assert not [k for k, t in by_flag.items() if t in (int, float)]


# ---------------------------------------------------------------------------------------------- cases
def _refused(capsys, argv: list[str], *names: str) -> str:
    capsys.readouterr()
    rc = main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, (rc, err)
    assert lines[0].startswith("tdflow: error:"), lines
    for n in names:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def test_examples(tmp_path: Path, capsys) -> None:
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    _refused(capsys, ["train-policy", "maze-loop", "--episodes", "-2"], "--episodes", "'-2'", ">= 0")
    _refused(capsys, ["train-policy", "maze-loop", "--hidden", "256,abc"], "--hidden", "256,abc")
    _refused(capsys, ["train-policy", "maze-loop", "--hidden", "256,0"], "--hidden", ">= 1")
    _refused(capsys, ["train-policy", "maze-loop", "--bc", "-1"], "--bc")
    _refused(capsys, ["run", "table1", "--out", str(a_file)], "--out", "is a file")
    _refused(capsys, ["run", "table1", "--out", str(a_file / "sub")], "--out", "is a file, not a folder")
    _refused(capsys, ["run", "table1", "--seeds", "0"], "--seeds")
    _refused(capsys, ["run", "table1", "--jobs", "2.5"], "--jobs", "2.5")
    _refused(capsys, ["train-ghm", "maze", "--fb", "f", "--out", str(tmp_path)], "--out", "is a folder")
    _refused(capsys, ["train-ghm", "maze", "--fb", "f", "--checkpoint-every", "0"], "--checkpoint-every")
    _refused(capsys, ["ground-truth", "maze-loop", "--gamma", "1.5"], "--gamma", "(0, 1)")
    _refused(capsys, ["plan", "maze-loop", "--fb", "f", "--num-samples", "0"], "--num-samples")
    _refused(capsys, ["demo", "--out", str(a_file)], "--out")
    _refused(capsys, ["bench", "exact", "--steps", "0"], "--steps", "tdflow bench exact --help")
    _refused(capsys, ["bench", "horizon", "--gamma", "nan"], "--gamma")
    _refused(capsys, ["coverage", "d", "--cell", "0"], "--cell")
    assert list(tmp_path.iterdir()) == [a_file]  # nothing was written


def _row(**over):
    row = {"format": 1, "experiment": "table1", "scale": "tiny", "task": "maze-loop", "method": "td2-cfm",
           "seed": 0, "variant": "g0.99", "domain": "maze", "gamma": 0.99, "preset": "table1/tiny",
           "metrics": {"mse_v": 1.0}, "eval": {"num_starts": 2, "num_samples": 4, "horizon": 5,
                                               "paper_protocol": False}, "timings": {"train_s": 1.0}}
    row.update(over)
    return {k: v for k, v in row.items() if v is not None}


@pytest.mark.parametrize("bad,names", [
    ([1, 2, 3], ("not a row", "list")),
    ("just a string", ("not a row", "str")),
    (_row(metrics=None), ("'metrics'", "missing")),
    (_row(metrics=[1.0]), ("'metrics'", "list")),
    (_row(seed="0"), ("'seed'", "str")),
    (_row(seed=True), ("'seed'", "bool")),
    (_row(task=None), ("'task'", "missing")),
    (_row(eval=3), ("'eval'", "int")),
], ids=["list", "string", "no-metrics", "metrics-list", "seed-str", "seed-bool", "no-task", "eval-int"])
def test_a_row_file_of_the_wrong_shape_is_one_line(tmp_path: Path, capsys, bad, names) -> None:
    from tdflow.errors import TdflowError
    from tdflow.experiments.rows import read_row
    from tdflow.experiments.runner import RowKey

    run = tmp_path / "run"
    (run / "rows").mkdir(parents=True)
    (run / "rows" / "good.json").write_text(json.dumps(_row()))
    bad_file = run / "rows" / "maze-loop__td2-cfm__g0.99__s0.json"
    bad_file.write_text(json.dumps(bad))
    line = _refused(capsys, ["report", str(run), "--no-figures"], bad_file.name, *names)
    assert "delete it" in line
    key = RowKey("table1", "tiny", "maze-loop", "td2-cfm", 0, "g0.99")
    if isinstance(bad, dict):
        bad["key"] = {"experiment": "table1", "scale": "tiny", "task": "maze-loop", "method": "td2-cfm",
                      "seed": 0, "variant": "g0.99"}
        bad_file.write_text(json.dumps(bad))
    with pytest.raises(TdflowError) as e:
        read_row(bad_file, key)
    assert "\n" not in str(e.value) and all(n in str(e.value) for n in names), str(e.value)
    good = _row(key=dict(key.__dict__))
    bad_file.write_text(json.dumps(good))
    assert read_row(bad_file, key) == good


def test_an_os_error_during_a_command_is_one_line(monkeypatch, capsys) -> None:
    import tdflow.envs.cli as envs_cli

    def run(args):
        raise PermissionError(13, "Permission denied", "data/some/file")

    monkeypatch.setattr(envs_cli, "run", run)
    capsys.readouterr()
    assert main(["tasks"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Permission denied" in err and "data/some/file" in err and "Traceback" not in err


def test_help_and_good_flags_still_work(capsys) -> None:
    assert main(["tasks", "--help"]) == 0
    assert "--steps" in capsys.readouterr().out
    assert main(["tasks", "--tasks", "maze-loop"]) == 0
