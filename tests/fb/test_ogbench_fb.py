"""FB on OGBench's pointmaze-medium: the presets, and `tdflow train-fb` on data of the local generator, evaluated
zero-shot in the package's simulator on the maze's 5 tasks (nothing mocked)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tdflow.cli import main
from tdflow.errors import TdflowError
from tdflow.fb.config import get_fb_preset

DOMAIN = "ogbench-pointmaze-medium"
TASKS = [f"{DOMAIN}-task{k}" for k in range(1, 6)]


def test_presets_start_from_the_maze() -> None:
    for domain in (DOMAIN, "ogbench-pointmaze-large"):
        for name in ("paper", "cpu", "tiny"):
            og, maze = get_fb_preset(domain, name), get_fb_preset("maze", name)
            # the maze's values, but for the paper LRs of B and pi (the other domains' 1e-4, not the maze's 1e-6)
            assert og.replace(lr_b=maze.lr_b, lr_actor=maze.lr_actor) == maze
        assert get_fb_preset(domain, "paper").lr_b == get_fb_preset(domain, "paper").lr_actor == 1e-4
    assert get_fb_preset(DOMAIN, "tiny", steps=7).steps == 7


def test_bad_domain_is_one_line(tmp_path, capsys, monkeypatch) -> None:
    assert main(["train-fb", "ogbench-pointmaze-small", "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tdflow: error: unknown domain 'ogbench-pointmaze-small'") and err.count("\n") == 1
    assert DOMAIN in err
    with pytest.raises(TdflowError, match="unknown domain 'ogbench-pointmaze-small'"):
        get_fb_preset("ogbench-pointmaze-small", "tiny")
    # without --data the OGBench mazes default to the generator's oracle-noisy folder, and say how to make it
    monkeypatch.setenv("TDFLOW_DATA", str(tmp_path))
    assert main(["train-fb", DOMAIN, "--preset", "tiny"]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / DOMAIN / 'oracle-noisy'}: dataset not found" in err and "--algo oracle-noisy" in err
    assert err.count("\n") == 1


def test_train_fb_on_generated_ogbench_data(tmp_path, capsys) -> None:
    pytest.importorskip("ogbench")
    data, model, js = tmp_path / "navigate", tmp_path / "fb.safetensors", tmp_path / "r.json"
    # the generator's 4 episodes of seed 6 pass within the success distance of every task's goal, so each task
    # has rewards to infer its w_r from
    assert main(["collect", DOMAIN, "--algo", "oracle-noisy", "--steps", "4000", "--seed", "6",
                 "--out", str(data)]) == 0
    rc = main(["train-fb", DOMAIN, "--data", str(data), "--preset", "tiny", "--steps", "100", "--episodes", "1",
               "--out", str(model), "--json", str(js), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert all(t in text for t in TASKS) and "orthonormality error" in text and "no w_r" not in text
    res = json.loads(js.read_text())
    assert [r["task"] for r in res["tasks"]] == TASKS
    assert res["config"]["goal_prob"] == 0.5 and res["config"]["steps"] == 100
    for row in res["tasks"]:
        assert row["reward_samples"] == 4000 and row["reward_mean"] > 0.0
        assert len(row["w_r"]) == 16 and np.isfinite(row["w_r"]).all()
        # the reward is OGBench's success flag: a return counts the steps within the goal's distance
        for r in (*row["fb_returns"], *row["random_returns"]):
            assert np.isfinite(r) and 0.0 <= r <= 1000.0
    assert np.isfinite(res["orthonormality_error"])
    from tdflow.fb import load_fb

    fb = load_fb(model, domain=DOMAIN)
    assert (fb.obs_dim, fb.action_dim, fb.z_dim) == (2, 2, 16)
