"""``tdflow bench ogbench``: each maze keeps its own preset record in a shared ``--out``, a rerun of another preset
is refused in one line before any work, and a folder of an older tdflow (one ``preset.json``) is still checked."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tdflow.bench import ogbench as bench
from tdflow.errors import TdflowError


def _name(path: Path) -> str:
    return str(json.loads(path.read_text())["name"])


def test_both_mazes_keep_their_record(tmp_path: Path) -> None:
    medium, large = bench.bench_preset("medium", "cpu"), bench.bench_preset("large", "cpu")
    bench.record_preset(tmp_path, medium)
    bench.record_preset(tmp_path, large)
    assert bench.preset_record(tmp_path, medium).name == "preset-medium.json"
    assert _name(tmp_path / "preset-medium.json") == "ogbench/cpu"
    assert _name(tmp_path / "preset-large.json") == "ogbench-large/cpu"
    assert not (tmp_path / "preset.json").exists()
    bench.record_preset(tmp_path, medium)  # a rerun of the same preset: fine, nothing changes
    assert _name(tmp_path / "preset-medium.json") == "ogbench/cpu"


def test_another_preset_of_a_maze_is_refused_in_one_line(tmp_path: Path) -> None:
    bench.record_preset(tmp_path, bench.bench_preset("large", "cpu"))
    with pytest.raises(TdflowError) as err:
        bench.record_preset(tmp_path, bench.bench_preset("large", "tiny"))
    msg = str(err.value)
    assert "\n" not in msg and "'ogbench-large/cpu'" in msg and "'ogbench-large/tiny'" in msg
    assert _name(tmp_path / "preset-large.json") == "ogbench-large/cpu"
    bench.record_preset(tmp_path, bench.bench_preset("medium", "tiny"))  # the other maze is free to differ


def test_old_folder_with_one_preset_json(tmp_path: Path) -> None:
    old = {"name": "ogbench/cpu", "preset": bench.bench_preset("medium", "cpu").to_dict()}
    text = json.dumps(old)
    (tmp_path / "preset.json").write_text(text)
    with pytest.raises(TdflowError, match="'ogbench/cpu'"):  # it recorded the medium maze's rows
        bench.record_preset(tmp_path, bench.bench_preset("medium", "tiny"))
    assert not (tmp_path / "preset-medium.json").exists()
    bench.record_preset(tmp_path, bench.bench_preset("large", "tiny"))  # it says nothing about the large maze
    bench.record_preset(tmp_path, bench.bench_preset("medium", "cpu"))
    assert _name(tmp_path / "preset-medium.json") == "ogbench/cpu"
    assert (tmp_path / "preset.json").read_text() == text  # left as it was


def test_run_rows_refuses_before_any_work(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_data(*args: object, **kwargs: object) -> None:
        raise AssertionError("collected data before checking the run folder")

    monkeypatch.setattr(bench, "ensure_data", no_data)
    bench.record_preset(tmp_path, bench.bench_preset("medium", "cpu"))
    with pytest.raises(TdflowError, match="use another --out"):
        bench.run_rows(bench.bench_preset("medium", "tiny"), tmp_path, tmp_path / "cache", ["td2-cfm"], 1, "cpu", 1, 1)
