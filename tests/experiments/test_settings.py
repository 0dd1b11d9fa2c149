"""``--set FIELD=VALUE`` on tdflow run and the benches: the checks of tdflow.train, one line for a bad one."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tdflow.cli import main
from tdflow.cliargs import parse_set
from tdflow.errors import TdflowError
from tdflow.experiments.presets import Variant, get_preset
from tdflow.experiments.runner import RowProgress, with_settings
from tdflow.runs.store import check_out_dir


def test_parse_set_values_are_json_where_they_parse() -> None:
    assert parse_set(["lr=3e-4", "widths=[256,256]", "path=cosine", "ema=null"]) == {
        "lr": 3e-4, "widths": (256, 256), "path": "cosine", "ema": None}
    with pytest.raises(TdflowError, match="FIELD=VALUE"):
        parse_set(["lr"])


def test_settings_go_to_every_method_or_only_to_the_methods_that_have_the_field() -> None:
    p = get_preset("table1", "cpu")
    q = with_settings(p, {"lr": 1e-4, "train_ode_steps": 4})
    assert q.row_overrides("gan", Variant(""))["lr"] == 1e-4
    assert "train_ode_steps" not in q.row_overrides("gan", Variant(""))
    # TD²-CFM's own cpu recipe (train_ode_steps=2) gives way to the --set value
    assert q.row_overrides("td2-cfm", Variant(""))["train_ode_steps"] == 4
    assert dict(q.settings) == {"lr": 1e-4, "train_ode_steps": 4} and with_settings(p, {}) is p


@pytest.mark.parametrize(("settings", "message"), [
    ({"nope": 1}, "--set nope=...: unknown field; valid names: "),
    ({"lr": -1.0}, "lr must be a finite number >= 0"),
    ({"steps": 0}, "steps"),
    ({"amp": "fp8"}, "amp"),
    ({"seed": 3}, "use --seeds"),
])
def test_bad_settings_are_one_line(settings: dict, message: str) -> None:
    with pytest.raises(TdflowError, match=message) as e:
        with_settings(get_preset("table1", "tiny"), settings)
    assert "\n" not in str(e.value)


def test_a_field_the_experiment_varies_is_refused() -> None:
    with pytest.raises(TdflowError, match="varies path over its rows"):
        with_settings(get_preset("curved", "tiny"), {"path": "cosine"})


def test_cli_refuses_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r"
    for argv in (["run", "table1", "--preset", "tiny", "--set", "lr=-2", "--out", str(out)],
                 ["bench", "quality", "--preset", "tiny", "--set", "widths=oops", "--out", str(out)],
                 ["bench", "exact", "--set", "nope=1"],
                 ["bench", "accuracy", "--preset", "tiny", "--set", "lr=-1", "--out", str(out)],
                 ["bench", "horizon", "--set", "widths=3"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("tdflow: error: ") and "\n" not in err, err
    assert not out.exists()


def test_cli_list_shows_the_rows_with_settings(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "table1", "--preset", "tiny", "--tasks", "maze-loop", "--methods", "gan", "--seeds", "1",
                 "--set", "lr=1e-4", "--list"]) == 0
    assert capsys.readouterr().out.split()[0] == "maze-loop__gan__g0.99__s0"


def test_a_run_folder_never_mixes_two_settings(tmp_path: Path) -> None:
    check_out_dir(tmp_path, "table1/tiny", {}, {"lr": 1e-4, "widths": (8, 8)})
    check_out_dir(tmp_path, "table1/tiny", {}, {"lr": 1e-4, "widths": [8, 8]})  # the same, read back from JSON
    assert json.loads((tmp_path / "preset.json").read_text())["settings"] == {"lr": 1e-4, "widths": [8, 8]}
    with pytest.raises(TdflowError, match="with --set lr=0.0001 widths=\\[8, 8\\], not \\(none\\)"):
        check_out_dir(tmp_path, "table1/tiny", {}, None)


def test_row_progress_gives_elapsed_and_an_estimate(capsys: pytest.CaptureFixture[str]) -> None:
    prog = RowProgress(4)
    prog.t0 -= 60.0  # as if the first row took a minute
    row = {"metrics": {"emd_euclidean": 0.5, "nll": None, "mse_v": 1.0}, "timings": {"train_s": 50, "eval_s": 9}}
    prog.finished({"row_id": "a", "status": "done", "row": row})
    prog.finished({"row_id": "b", "status": "error", "error": "boom"})
    prog.close()
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("[1/4] a: EMD(euclid) 0.5000") and lines[0].endswith("[1m00s elapsed, ~3m00s left]")
    assert lines[1].startswith("[2/4] b: FAILED: boom [1m00s elapsed, ~1m00s left]")
