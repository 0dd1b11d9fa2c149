"""`tdflow train-ghm` and `tdflow plan` end to end on a tiny maze folder written by the real collector.

The FB model is the stand-in (``standin_fb.py``) behind the CLI's loading seam, so these tests do not
train FB; the GHMs are real (a few training steps) and the episodes run in the real simulator.
"""

from __future__ import annotations

import json

import pytest

import tdflow.planning.cli as plan_cli
import tdflow.planning.train_ghm as train_ghm
from tdflow.cli import main

from .standin_fb import StandInFB

TASK = "maze-reach_top_left"  # random data reaches its reward, so w_r is defined


@pytest.fixture(scope="module")
def maze_dir(tmp_path_factory):
    from tdflow.data.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("maze") / "rnd"
    collect(CollectConfig("maze", "random", 300, out, seed=0, episode_len=100, sim_steps=0), progress=False)
    return out


@pytest.fixture()
def standin(monkeypatch, tmp_path):
    """Route the CLI's FB loading to a stand-in; the file only carries bytes for the GHM's FB checksum."""
    made = {}

    def load(path, domain, device="cpu"):
        with open(path) as f:
            fb = StandInFB(z_dim=8, domain=f.read().strip() or "maze")
        if fb.domain != domain:
            from tdflow.errors import TdflowError

            raise TdflowError(f"{path}: FB model is for domain {fb.domain!r}, not {domain!r}")
        made[str(path)] = fb
        return fb

    monkeypatch.setattr(train_ghm, "load_fb_file", load)
    monkeypatch.setattr(plan_cli, "load_fb_file", load)
    fb_file = tmp_path / "fb.safetensors"
    fb_file.write_text("maze\n")
    return fb_file


@pytest.fixture()
def ghms(standin, maze_dir, tmp_path):
    paths = {}
    for gamma in ("0.99", "0.95"):
        out = tmp_path / f"ghm_{gamma}.pt"
        rc = main(["train-ghm", "maze", "--fb", str(standin), "--data", str(maze_dir), "--preset", "tiny",
                   "--steps", "3", "--gamma", gamma, "--out", str(out), "--no-progress"])
        assert rc == 0
        paths[gamma] = out
    return paths


def _plan(standin, maze_dir, tmp_path, *extra):
    js = tmp_path / "res.json"
    rc = main(["plan", TASK, "--fb", str(standin), "--data", str(maze_dir), "--preset", "tiny",
               "--episodes", "1", "--replan-every", "25", "--json", str(js), "--no-progress", *extra])
    return rc, (json.loads(js.read_text()) if rc == 0 else None)


def test_train_ghm_records_domain_and_fb(ghms, standin):
    import tdflow

    ghm = tdflow.load(ghms["0.95"])
    assert ghm.meta["domain"] == "maze" and ghm.meta["z_dim"] == 8 and ghm.gamma == 0.95
    assert ghm.meta["fb"]["sha256"] == train_ghm.file_sha256(standin) and ghm.meta["step"] == 3


@pytest.mark.parametrize("planner", ["gpi", "gpi-crn", "fb", "fb-gpi", "switching"])
def test_plan_every_planner(planner, ghms, standin, maze_dir, tmp_path, capsys):
    extra = {"gpi": ["--ghm", str(ghms["0.99"]), "--num-samples", "2", "--candidates", "local", "--common-noise"],
             "gpi-crn": ["--ghm", str(ghms["0.99"]), "--num-samples", "2"],
             "fb": [], "fb-gpi": ["--candidates", "random", "--num-candidates", "5"],
             "switching": ["--ghm", str(ghms["0.99"]), "--ghm-switch", str(ghms["0.95"])]}[planner]
    rc, res = _plan(standin, maze_dir, tmp_path, "--planner", planner, *extra)
    assert rc == 0
    out = capsys.readouterr().out
    assert "±" in out and ("planning latency per step" in out or planner == "fb")
    assert len(res["returns"]) == 1 and res["reward_samples"] == 300 and res["planner"] == planner
    if planner != "fb":
        assert res["latency"]["planning_steps"] == 1000 // 25 and res["latency"]["cpu_mean_s"] > 0
        assert res["config"]["replan_every"] == 25
    if planner in ("gpi", "gpi-crn"):
        assert res["config"]["common_noise"] is True


def _error(capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tdflow: error:") and "\n" not in err and "Traceback" not in err
    return err


def test_plan_bad_input(ghms, standin, maze_dir, tmp_path, capsys):
    base = ["--fb", str(standin), "--data", str(maze_dir), "--preset", "tiny", "--no-progress"]
    g = ["--ghm", str(ghms["0.99"])]
    assert "quadruped" in _error(capsys, ["plan", "quadruped-run", *base, *g])
    assert "unknown task" in _error(capsys, ["plan", "maze-lop", *base, *g])
    assert "--ghm FILE is required" in _error(capsys, ["plan", TASK, *base])
    sw = ["--planner", "switching"]
    assert "--ghm-switch FILE is required" in _error(capsys, ["plan", TASK, *base, *g, *sw])
    assert "uses no GHM" in _error(capsys, ["plan", TASK, *base, *g, "--planner", "fb"])
    assert "does not apply" in _error(capsys, ["plan", TASK, *base, *g, *sw, "--num-samples", "3"])
    assert "--common-noise does not apply" in _error(capsys, ["plan", TASK, *base, *g, *sw, "--common-noise"])
    assert "below" in _error(capsys, ["plan", TASK, *base, *g, "--planner", "switching", "--ghm-switch",
                                      str(ghms["0.99"])])
    assert "checkpoint" in _error(capsys, ["plan", TASK, *base, "--ghm", str(standin)])
    other = tmp_path / "other_fb.safetensors"
    other.write_text("maze\n\n")
    assert "another FB model" in _error(capsys, ["plan", TASK, *base[2:], "--fb", str(other), *g])
    walker_fb = tmp_path / "walker_fb.safetensors"
    walker_fb.write_text("walker")
    assert "domain 'walker'" in _error(capsys, ["plan", TASK, *base[2:], "--fb", str(walker_fb), *g])
    assert "non-zero" in _error(capsys, ["plan", "maze-loop", *base, *g])  # no loop reward in random data
    assert "dataset not found" in _error(capsys, ["plan", TASK, "--fb", str(standin), "--data",
                                                  str(tmp_path / "nope"), *g])
    assert "unknown planner preset" in _error(capsys, ["plan", TASK, *base[:4], "--preset", "huge", *g])


def test_train_ghm_bad_input(standin, maze_dir, tmp_path, capsys):
    d = ["--data", str(maze_dir)]
    assert "quadruped" in _error(capsys, ["train-ghm", "quadruped", "--fb", str(standin), *d])
    assert "unknown domain" in _error(capsys, ["train-ghm", "mase", "--fb", str(standin), *d])
    assert "gamma" in _error(capsys, ["train-ghm", "maze", "--fb", str(standin), *d, "--gamma", "1.0"])
    assert "--resume needs" in _error(capsys, ["train-ghm", "maze", "--fb", str(standin), *d, "--resume"])
    walker_fb = tmp_path / "walker_fb.safetensors"
    walker_fb.write_text("walker")
    assert "domain 'walker'" in _error(capsys, ["train-ghm", "maze", "--fb", str(walker_fb), *d])


def test_train_ghm_resumes_from_its_checkpoint(standin, maze_dir, tmp_path):
    import tdflow

    ck, out = tmp_path / "ck.pt", tmp_path / "g.pt"
    common = ["train-ghm", "maze", "--fb", str(standin), "--data", str(maze_dir), "--preset", "tiny", "--out",
              str(out), "--checkpoint", str(ck), "--checkpoint-every", "2", "--no-progress"]
    assert main([*common, "--steps", "4"]) == 0 and ck.exists()
    assert main([*common, "--steps", "6", "--resume"]) == 0
    assert tdflow.load(out).meta["step"] == 6


def test_plan_latency_only(ghms, standin, maze_dir, tmp_path, capsys):
    js = tmp_path / "lat.json"
    rc = main(["plan", TASK, "--fb", str(standin), "--data", str(maze_dir), "--preset", "tiny",
               "--episodes", "2", "--ghm", str(ghms["0.99"]), "--latency-steps", "3", "--json", str(js),
               "--no-progress"])
    assert rc == 0
    assert "3 env steps of 2 episode(s)" in capsys.readouterr().out
    lat = json.loads(js.read_text())["latency"]
    assert lat["planning_steps"] == 3 and lat["episodes_per_step"] == 2
    assert lat["wall_max_s"] >= lat["wall_mean_s"] > 0
