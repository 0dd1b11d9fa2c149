"""``--set FIELD=VALUE`` on the training commands and benches: an unknown field is refused with one line, before
any data, model or network is read or built (the paths below do not exist)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from tdflow.bench import speed
from tdflow.cli import main


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("tdflow: error: unknown override 'nope'"), err


def test_train_refuses_an_unknown_field_before_reading_data(capsys: pytest.CaptureFixture[str],
                                                            tmp_path: Path) -> None:
    _refused(capsys, ["train", "--data", str(tmp_path / "none.npz"), "--policy", "zero", "--preset", "tiny",
                      "--out", str(tmp_path / "out"), "--set", "nope=1"])
    assert not (tmp_path / "out").exists()


def test_train_ghm_refuses_an_unknown_field_before_loading(capsys: pytest.CaptureFixture[str],
                                                           tmp_path: Path) -> None:
    _refused(capsys, ["train-ghm", "maze", "--fb", str(tmp_path / "none.safetensors"), "--preset", "tiny",
                      "--set", "lr=1e-4", "--set", "nope=1"])


def test_bench_speed_refuses_an_unknown_field(capsys: pytest.CaptureFixture[str]) -> None:
    _refused(capsys, ["bench", "speed", "--presets", "tiny", "--methods", "td2-cfm", "--set", "nope=1"])


def test_bench_gradvar_refuses_an_unknown_field(capsys: pytest.CaptureFixture[str]) -> None:
    _refused(capsys, ["bench", "gradvar", "--steps", "1", "--set", "nope=1"])


def test_bench_plan_latency_refuses_an_unknown_field(capsys: pytest.CaptureFixture[str]) -> None:
    _refused(capsys, ["bench", "plan-latency", "--study", "cpu", "--set", "nope=1"])


def test_reserved_fields_point_at_their_flag(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["train-ghm", "maze", "--fb", str(tmp_path / "x"), "--set", "steps=3"]) == 2
    assert "use --steps instead" in capsys.readouterr().err
    assert main(["bench", "speed", "--presets", "tiny", "--set", "amp=bf16"]) == 2
    assert "use --precisions instead" in capsys.readouterr().err


def test_bench_speed_times_the_steps_with_the_settings() -> None:
    p = argparse.ArgumentParser()
    speed.add_arguments(p)
    cfg = speed.config_from_args(p.parse_args(["--presets", "tiny", "--methods", "td2-cfm", "--quick",
                                               "--set", "widths=[16,16]", "--set", "lr=1e-4"]))
    assert dict(cfg.settings) == {"widths": (16, 16), "lr": 1e-4}
