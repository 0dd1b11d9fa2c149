"""The command line's manners: --version, python -m tdflow, a closed pipe, help for every flag, package metadata."""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest

import tdflow
from tdflow import cliargs
from tdflow.cli import COMMANDS, main

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11 (3.10 has no TOML reader)
ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "MUJOCO_GL": "disable"}


def _parser(name: str) -> argparse.ArgumentParser:
    parser = cliargs.OneLineParser(prog=f"tdflow {name}")
    importlib.import_module(COMMANDS[name][0]).add_arguments(parser)
    return parser


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert tdflow.__version__ == pyproject["project"]["version"] == importlib.metadata.version("tdflow")
    for flag in ("--version", "-V"):
        assert main([flag]) == 0
        assert capsys.readouterr().out == f"tdflow {tdflow.__version__}\n"
    out = subprocess.run([sys.executable, "-m", "tdflow", "--version"], capture_output=True, text=True, env=ENV,
                         timeout=120)
    assert out.returncode == 0 and out.stdout == f"tdflow {tdflow.__version__}\n" and not out.stderr


def test_python_m_tdflow_runs_commands() -> None:
    out = subprocess.run([sys.executable, "-m", "tdflow", "run", "table1", "--preset", "tiny", "--list"],
                         capture_output=True, text=True, env=ENV, timeout=300)
    assert out.returncode == 0 and "maze-loop__td2-cfm__g0.99__s0" in out.stdout


@pytest.mark.parametrize("argv", [["run", "table1", "--preset", "paper", "--list"], ["tasks"], ["--help"]])
def test_a_closed_pipe_ends_quietly(argv: list[str]) -> None:
    """As `tdflow run ... --list | head` does: the reader goes away; no traceback, no error line."""
    p = subprocess.Popen([sys.executable, "-m", "tdflow", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env=ENV)
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()  # the reader is gone before the first line
    err = p.stderr.read().decode()
    p.wait(timeout=300)
    assert err == "", err
    assert p.returncode in (0, 141)
    # with a reader that takes one line and stops (`| head -1`)
    shell = subprocess.run(f"{sys.executable} -m tdflow {' '.join(argv)} | head -1", shell=True, capture_output=True,
                           text=True, env=ENV, timeout=300)
    assert shell.stderr == "" and len(shell.stdout.splitlines()) == 1


def _flags(parser: argparse.ArgumentParser, path: list[str]) -> list[tuple[str, argparse.Action]]:
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += _flags(sub, [*path, name])
        elif not isinstance(action, argparse._HelpAction):
            out.append((" ".join(path), action))
    return out


def test_every_flag_has_help() -> None:
    flags = [f for name in COMMANDS for f in _flags(_parser(name), [name])]
    assert len(flags) > 200
    missing = [f"{where} {a.option_strings or a.dest}" for where, a in flags
               if not a.help or a.help == argparse.SUPPRESS]
    assert not missing, missing


def test_run_and_bench_help_list_everything(capsys: pytest.CaptureFixture[str]) -> None:
    from tdflow.bench import BENCHES
    from tdflow.experiments.presets import EXPERIMENTS, PRESETS

    assert main(["run", "--help"]) == 0
    text = capsys.readouterr().out
    listing = text.split("experiments:", 1)[1]
    for e in EXPERIMENTS:
        scales = ", ".join(s for x, s in PRESETS if x == e)
        assert any(line.split()[:1] == [e] and f"[--preset {scales}]" in line for line in listing.splitlines()), e
    assert main(["bench", "--help"]) == 0
    text = capsys.readouterr().out
    for name in BENCHES:
        assert any(line.split()[:1] == [name] for line in text.splitlines()), name
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    for name in COMMANDS:
        assert name in text
    assert "--version" in text


def test_license_and_metadata() -> None:
    license_text = (ROOT / "LICENSE").read_text()
    assert license_text.startswith("MIT License") and "tdflow developers" in license_text
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    assert project["authors"] == [{"name": "tdflow developers"}]
    assert any(c.startswith("Programming Language :: Python :: 3") for c in project["classifiers"])
    # every optional extra is pinned, as the core is
    for extra, reqs in project["optional-dependencies"].items():
        assert all("==" in r for r in reqs), (extra, reqs)
