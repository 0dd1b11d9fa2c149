"""FB on OGBench's pointmaze-medium: the presets, and `tdflow train-fb` on data of the local generator, evaluated
zero-shot in the package's simulator on the maze's 5 tasks (nothing mocked)."""

from __future__ import annotations

import json
from pathlib import Path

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


@pytest.fixture(scope="module")
def navigate(tmp_path_factory) -> Path:
    """4,000 steps of the local generator's oracle-noisy data (OGBench's navigate recipe) in the real simulator."""
    pytest.importorskip("ogbench")
    data = tmp_path_factory.mktemp("og_fb") / "navigate"
    # the generator's 4 episodes of seed 6 pass within the success distance of every task's goal, so each task
    # has rewards to infer its w_r from
    assert main(["collect", DOMAIN, "--algo", "oracle-noisy", "--steps", "4000", "--seed", "6",
                 "--out", str(data)]) == 0
    return data


def _train(data: Path, out: Path, episodes: int) -> dict:
    rc = main(["train-fb", DOMAIN, "--data", str(data), "--preset", "tiny", "--steps", "50", "--episodes",
               str(episodes), "--out", str(out / "fb.safetensors"), "--json", str(out / "r.json"), "--no-progress"])
    assert rc == 0
    return json.loads((out / "r.json").read_text())


def test_train_fb_on_generated_ogbench_data(navigate, tmp_path, capsys) -> None:
    res = _train(navigate, tmp_path, episodes=1)
    text = capsys.readouterr().out
    assert all(t in text for t in TASKS) and "orthonormality error" in text and "no w_r" not in text
    assert [r["task"] for r in res["tasks"]] == TASKS
    assert res["config"]["goal_prob"] == 0.5 and res["config"]["steps"] == 50
    for row in res["tasks"]:
        assert row["reward_samples"] == 4000 and row["reward_mean"] > 0.0
        assert len(row["w_r"]) == 16 and np.isfinite(row["w_r"]).all()
        # the reward is OGBench's success flag: a return counts the steps within the goal's distance
        for r in (*row["fb_returns"], *row["random_returns"]):
            assert np.isfinite(r) and 0.0 <= r <= 1000.0
    assert np.isfinite(res["orthonormality_error"])
    from tdflow.fb import load_fb

    fb = load_fb(tmp_path / "fb.safetensors", domain=DOMAIN)
    assert (fb.obs_dim, fb.action_dim, fb.z_dim) == (2, 2, 16)


def test_train_fb_on_an_ogbench_file(navigate, tmp_path, capsys) -> None:
    """The same data in OGBench's own file layout trains the same FB and gives the same w_r (its rewards come from
    reward_fn on the file's positions instead of the folder's relabelled physics)."""
    from tdflow.data.ogbench import save_ogbench

    (tmp_path / "folder").mkdir(), (tmp_path / "file").mkdir()
    npz = save_ogbench(tmp_path / "pointmaze-medium-navigate-v0.npz", navigate)
    res, res2 = _train(navigate, tmp_path / "folder", episodes=0), _train(npz, tmp_path / "file", episodes=0)
    for a, b in zip(res["tasks"], res2["tasks"], strict=True):
        assert a["reward_mean"] == b["reward_mean"] > 0 and np.allclose(a["w_r"], b["w_r"], atol=1e-5)
    capsys.readouterr()
    large = save_ogbench(tmp_path / "pointmaze-large-navigate-v0.npz", navigate)  # its name says the other maze
    assert main(["train-fb", DOMAIN, "--data", str(large), "--preset", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "an OGBench pointmaze-large file" in err and err.count("\n") == 1
