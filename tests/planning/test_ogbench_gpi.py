"""The planning study on OGBench's pointmaze-medium: its presets, and `tdflow gpi-study` at the tiny preset end to
end (the local generator's data through the cache, FB, a policy-conditioned GHM, FB against GHM-GPI in the
package's simulator)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tdflow.cli import main
from tdflow.errors import TdflowError
from tdflow.experiments import planning_study as study
from tdflow.runs.cache import data_dir

DOMAIN = "ogbench-pointmaze-medium"


def test_ogbench_study_presets(tmp_path) -> None:
    for domain in (DOMAIN, "ogbench-pointmaze-large"):
        cpu, tiny = study.get_study_preset(domain, "cpu"), study.get_study_preset(domain, "tiny")
        assert cpu.tasks == tuple(f"{domain}-task{k}" for k in range(1, 6)) and tiny.tasks == (f"{domain}-task1",)
        assert cpu.data.algo == tiny.data.algo == "oracle-noisy"
        maze = study.get_study_preset("maze", "cpu")  # the maze's models and planners
        assert (cpu.fb_preset, cpu.ghm_preset, cpu.ghm_overrides, cpu.planner_preset) == \
            (maze.fb_preset, maze.ghm_preset, maze.ghm_overrides, maze.planner_preset)
    from tdflow.planning.mppi import MPPIConfig

    assert MPPIConfig().horizon_for(DOMAIN) == MPPIConfig().horizon_for("maze") == 128  # a point maze's horizon
    # the cpu data is the folder `tdflow bench ogbench --preset cpu` collects into
    from tdflow.experiments.presets import get_preset

    cpu = study.get_study_preset(DOMAIN, "cpu")
    assert data_dir(tmp_path, DOMAIN, cpu.data) == data_dir(tmp_path, DOMAIN, get_preset("ogbench", "cpu").data)
    with pytest.raises(TdflowError, match="no planning-study preset for domain 'ogbench-pointmaze-medium' at "
                                          "scale 'paper'"):
        study.get_study_preset(DOMAIN, "paper")


def test_tiny_gpi_study_end_to_end(tmp_path, capsys) -> None:
    pytest.importorskip("ogbench")
    out, cache = tmp_path / "run", tmp_path / "cache"
    argv = ["gpi-study", DOMAIN, "--preset", "tiny", "--planners", "fb,gpi", "--out", str(out),
            "--cache", str(cache)]
    assert main(argv) == 0
    data = cache / "data" / f"{DOMAIN}-oracle-noisy-2000-s0-tiny"
    assert json.loads((data / "metadata.json").read_text())["algo"] == "oracle-noisy"
    rows = {p.name: json.loads(p.read_text()) for p in sorted((out / "rows").glob("*.json"))}
    task = f"{DOMAIN}-task1"
    assert sorted(rows) == [f"{task}__fb__none__s0.json", f"{task}__gpi-td2-cfm__train__s0.json"]
    for row in rows.values():
        assert row["domain"] == DOMAIN and row["study"] == f"gpi-{DOMAIN}/tiny" and row["reward_samples"] == 2000
        assert len(row["returns"]) == 1 and np.isfinite(row["returns"]).all() and 0 <= row["return_mean"] <= 1000
    assert rows[f"{task}__gpi-td2-cfm__train__s0.json"]["latency"]["planning_steps"] > 0
    assert (out / "models" / "fb_s0.safetensors").is_file() and (out / "models" / "ghm_td2-cfm_g0.99_s0.pt").is_file()
    assert f"| {task} |" in (out / "report.md").read_text()
    capsys.readouterr()
    assert main(argv) == 0  # a rerun finds both rows done
    assert "2 rows done, 0 to run" in capsys.readouterr().out
