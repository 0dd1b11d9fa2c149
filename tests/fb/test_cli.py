"""`tdflow train-fb` end to end on a tiny ExORL folder written from the real simulator."""

from __future__ import annotations

import json

import pytest

from tdflow.cli import main


@pytest.fixture(scope="module")
def exorl_dir(tmp_path_factory, write_random_exorl):
    folder = tmp_path_factory.mktemp("fb_exorl")
    write_random_exorl(folder, "maze-reach_top_left", episodes=2)
    return folder


def test_train_fb_cli(exorl_dir, tmp_path, capsys) -> None:
    out, js = tmp_path / "fb.safetensors", tmp_path / "r.json"
    rc = main(["train-fb", "maze", "--data", str(exorl_dir), "--preset", "tiny", "--steps", "20",
               "--episodes", "1", "--tasks", "loop,maze-reach_top_left", "--out", str(out), "--json", str(js),
               "--no-progress", "--set", "z_dim=8"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "orthonormality error" in text and "maze-loop" in text and "random" in text
    res = json.loads(js.read_text())
    assert [r["task"] for r in res["tasks"]] == ["maze-loop", "maze-reach_top_left"]
    assert res["config"]["z_dim"] == 8 and res["config"]["steps"] == 20
    for row in res["tasks"]:
        assert row["reward_samples"] == 2000  # capped by the dataset size
        if row["reward_mean"] == 0.0:  # no reward anywhere in the data: reported, not evaluated
            assert "no direction" in row["error"] and "fb_returns" not in row
        else:
            assert len(row["fb_returns"]) == 1 and len(row["random_returns"]) == 1 and len(row["w_r"]) == 8
    assert "fb_returns" in res["tasks"][1]  # the start room is the reach_top_left goal room: rewards exist
    assert res["orthonormality_error"] >= 0.0 and res["train"]["cpu_seconds"] > 0
    from tdflow.fb import load_fb

    fb = load_fb(out, domain="maze")
    assert fb.z_dim == 8 and fb.meta["data"] == str(exorl_dir)


def test_train_fb_cli_errors(exorl_dir, tmp_path, capsys) -> None:
    assert main(["train-fb", "pendulum", "--data", str(exorl_dir)]) == 2
    assert main(["train-fb", "maze", "--data", str(tmp_path / "nope")]) == 2
    assert main(["train-fb", "maze", "--data", str(exorl_dir), "--tasks", "run"]) == 2
    assert main(["train-fb", "maze", "--data", str(exorl_dir), "--set", "bogus=1"]) == 2
    err = capsys.readouterr().err
    assert err.count("tdflow: error:") == 4


def test_train_fb_max_seconds(exorl_dir, tmp_path, capsys) -> None:
    """--max-seconds stops the updates on the clock and says at which step; a budget <= 0 is refused."""
    js = tmp_path / "r.json"
    rc = main(["train-fb", "maze", "--data", str(exorl_dir), "--preset", "tiny", "--steps", "1000000",
               "--max-seconds", "0.5", "--episodes", "0", "--tasks", "loop", "--out", str(tmp_path / "fb.safetensors"),
               "--json", str(js), "--no-progress"])
    assert rc == 0
    res = json.loads(js.read_text())
    assert 0 < res["train"]["steps"] < 1_000_000
    assert f"stopped by --max-seconds at step {res['train']['steps']}" in capsys.readouterr().out
    assert main(["train-fb", "maze", "--data", str(exorl_dir), "--max-seconds", "0"]) == 2
    assert "--max-seconds: must be a finite number > 0" in capsys.readouterr().err


def test_train_fb_checkpoint_and_resume(exorl_dir, tmp_path, capsys) -> None:
    """--checkpoint with --max-seconds leaves a file; --resume finishes the run and says where it started;
    --resume without --checkpoint and an off-grid --checkpoint-every are refused before any work."""
    ckpt, js = tmp_path / "fb.ckpt", tmp_path / "r.json"
    common = ["train-fb", "maze", "--data", str(exorl_dir), "--preset", "tiny", "--episodes", "0", "--tasks", "loop",
              "--out", str(tmp_path / "fb.safetensors"), "--no-progress", "--checkpoint", str(ckpt)]
    assert main([*common, "--steps", "300", "--checkpoint-every", "100"]) == 0 and ckpt.is_file()
    capsys.readouterr()
    assert main([*common, "--steps", "400", "--resume", "--json", str(js)]) == 0
    assert "resumed from step 300 of" in capsys.readouterr().out
    assert json.loads(js.read_text())["train"]["resumed_from"] == 300
    assert main(["train-fb", "maze", "--data", str(exorl_dir), "--resume"]) == 2
    assert "--resume needs --checkpoint" in capsys.readouterr().err
    assert main([*common, "--checkpoint-every", "150"]) == 2
    assert "multiple of 100" in capsys.readouterr().err


def test_train_fb_model_evaluates_a_saved_model(exorl_dir, tmp_path, capsys) -> None:
    """--model re-evaluates a saved FB without training: on the same starts it gives the training run's returns
    (and records the model's training seed); other starts give other returns; training options are refused."""
    out, js, js2, js3 = (tmp_path / n for n in ("fb.safetensors", "a.json", "b.json", "c.json"))
    common = ["--data", str(exorl_dir), "--episodes", "2", "--tasks", "reach_top_left", "--no-progress"]
    assert main(["train-fb", "maze", *common, "--preset", "tiny", "--steps", "20", "--seed", "3", "--out", str(out),
                 "--json", str(js)]) == 0
    capsys.readouterr()
    assert main(["train-fb", "maze", *common, "--model", str(out), "--json", str(js2)]) == 0
    assert f"evaluating {out} (trained 20 steps, seed 3)" in capsys.readouterr().out
    a, b = json.loads(js.read_text()), json.loads(js2.read_text())
    assert b["trained_seed"] == b["seed"] == a["trained_seed"] == 3 and b["episodes"] == 2
    assert b["tasks"][0]["fb_returns"] == a["tasks"][0]["fb_returns"]
    assert b["tasks"][0]["random_returns"] == a["tasks"][0]["random_returns"]
    assert b["orthonormality_error"] == a["orthonormality_error"]
    assert main(["train-fb", "maze", *common, "--model", str(out), "--eval-seed", "5000", "--json", str(js3)]) == 0
    assert json.loads(js3.read_text())["tasks"][0]["fb_returns"] != a["tasks"][0]["fb_returns"]
    capsys.readouterr()
    assert main(["train-fb", "maze", *common, "--model", str(out), "--steps", "5", "--set", "tau=0.1"]) == 2
    assert "takes no training option (--steps, --set)" in capsys.readouterr().err
    assert main(["train-fb", "maze", *common, "--model", str(tmp_path / "none.safetensors")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["train-fb", "walker", *common[:2], "--model", str(out)]) == 2
    assert "FB model is for domain 'maze', not 'walker'" in capsys.readouterr().err


def test_train_fb_averaged_model_says_so(exorl_dir, tmp_path, capsys) -> None:
    """--set model_ema / model_ema_start reach the config; the saved line and the JSON say where the average starts."""
    js = tmp_path / "r.json"
    assert main(["train-fb", "maze", "--data", str(exorl_dir), "--preset", "tiny", "--steps", "20", "--episodes", "0",
                 "--tasks", "loop", "--out", str(tmp_path / "fb.safetensors"), "--json", str(js), "--no-progress",
                 "--set", "model_ema=0.1", "--set", "model_ema_start=10"]) == 0
    assert "the model is the average of the networks from step 10 on" in capsys.readouterr().out
    res = json.loads(js.read_text())
    assert res["train"]["average_from"] == 10 and res["config"]["model_ema"] == 0.1
