"""The planning study runner end to end at the tiny preset (real simulator, real FB/GHM/dynamics training)."""

import dataclasses
import json

import pytest
import torch

import tdflow
from tdflow.bench.plan_latency import PlanLatencyConfig, build_untrained
from tdflow.errors import TdflowError
from tdflow.experiments import planning_study as study
from tdflow.fb.model import load_fb


def _shapes(module):
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def test_study_rows_resume_and_report(tmp_path):
    p = dataclasses.replace(study.get_study_preset("maze", "tiny"), planners=("fb", "gpi", "gpi-crn", "mppi"))
    out, cache = tmp_path / "run", tmp_path / "cache"
    n = study.run_study(p, out, cache, progress=False)
    assert n == 4
    rows = sorted((out / "rows").glob("*.json"))
    assert [r.name for r in rows] == ["maze-reach_top_left__fb__none__s0.json",
                                      "maze-reach_top_left__gpi-crn-td2-cfm__train__s0.json",
                                      "maze-reach_top_left__gpi-td2-cfm__train__s0.json",
                                      "maze-reach_top_left__mppi__none__s0.json"]
    row = json.loads(rows[2].read_text())
    assert len(row["returns"]) == p.episodes and row["latency"]["planning_steps"] > 0
    assert row["config"]["common_noise"] is False and json.loads(rows[1].read_text())["config"]["common_noise"]
    assert (out / "models" / "fb_s0.safetensors").is_file() and (out / "models" / "ghm_td2-cfm_g0.99_s0.pt").is_file()
    mppi_lat = json.loads(rows[3].read_text())["latency"]  # MPPI reports latency like the GPI planners
    assert mppi_lat["planning_steps"] > 0 and mppi_lat["episodes_per_step"] == p.episodes
    # `tdflow bench plan-latency` times untrained networks of exactly the study's trained sizes
    ghm_u, fb_u, gp = build_untrained(PlanLatencyConfig(domain="maze", study="tiny"), torch.device("cpu"))
    ghm_t = tdflow.load(out / "models" / "ghm_td2-cfm_g0.99_s0.pt")
    fb_t = load_fb(out / "models" / "fb_s0.safetensors")
    assert _shapes(ghm_u.nets) == _shapes(ghm_t.nets) and ghm_u.meta["z_dim"] == ghm_t.meta["z_dim"]
    assert _shapes(fb_u.actor) == _shapes(fb_t.actor) and _shapes(fb_u.forward_net) == _shapes(fb_t.forward_net)
    assert (gp.num_candidates, gp.num_samples) == (row["config"]["num_candidates"], row["config"]["num_samples"])
    assert study.run_study(p, out, cache, progress=False) == 0  # finished rows are skipped
    report = study.write_report(out).read_text()
    assert "| maze-reach_top_left |" in report and "% over FB" in report
    assert report.index("gpi-td2-cfm (train)") < report.index("gpi-crn-td2-cfm (train)") < report.index("| mppi")
    (out / "rows" / "maze-reach_top_left__gpi-td2-cfm__train__s0.json").unlink()
    longer = study.with_study_settings(p, {"steps": 21})  # `--set steps=21`: a changed GHM is never reused
    with pytest.raises(TdflowError, match=r"ghm_td2-cfm_g0.99_s0.pt: trained with steps=20, this study's preset says 21"):
        study.run_study(longer, out, cache, progress=False)
    with pytest.raises(TdflowError, match="holds the study"):
        study.run_study(study.get_study_preset("walker", "tiny"), out, cache, progress=False)


def test_study_presets_and_bad_input():
    paper = study.get_study_preset("maze", "paper")
    assert paper.episodes == 100 and paper.candidates == ("random", "local", "train")
    assert paper.ghm_methods == study.TD_METHODS and paper.ghm_preset == "paper-multi"
    assert len(study.planner_rows(paper)) == 1 + 3 + 5 * 3 + 5 * 3 + 3 + 1
    with pytest.raises(TdflowError, match="quadruped"):
        study.get_study_preset("quadruped", "cpu")
    with pytest.raises(TdflowError, match="no planning-study preset"):
        study.get_study_preset("maze", "huge")


def test_gpi_study_cli_runs_a_subset_of_planners(tmp_path, capsys):
    from tdflow.cli import main

    base = ["gpi-study", "maze", "--preset", "tiny", "--out", str(tmp_path / "run"), "--cache", str(tmp_path / "c")]
    assert main([*base, "--planners", "fb,gpy"]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown planner 'gpy'" in err and "\n" not in err
    assert main([*base, "--planners", "fb"]) == 0
    assert [f.name for f in (tmp_path / "run" / "rows").glob("*.json")] == ["maze-reach_top_left__fb__none__s0.json"]
    assert json.loads((tmp_path / "run" / "preset.json").read_text())["planners"] == ["fb"]


def test_study_resume_skips_finished_rows_and_refuses_changed_fingerprints(tmp_path):
    """Rows are the row store's: a rerun computes only the missing rows and retrains nothing; a row or model
    made with other settings than the preset's now is one line."""
    p = dataclasses.replace(study.get_study_preset("maze", "tiny"), planners=("fb", "mppi"))
    out, cache = tmp_path / "run", tmp_path / "cache"
    assert study.run_study(p, out, cache, progress=False) == 2
    rows = {f.name: f.read_text() for f in (out / "rows").glob("*.json")}
    models = {f.name: f.stat().st_mtime_ns for f in (out / "models").iterdir()}
    assert set(models) == {"fb_s0.safetensors", "fb_s0.json", "dynamics_s0.safetensors", "dynamics_s0.json"}
    mppi = "maze-reach_top_left__mppi__none__s0.json"
    row = json.loads(rows[mppi])
    assert row["format"] == 1 and row["key"]["method"] == "mppi" and row["executor"]["executor"] == "local"
    assert set(row["models"]) == {"fb", "dynamics"} and len(row["fingerprint"]) == 16
    assert json.loads((out / "models" / "fb_s0.json").read_text())["fingerprint"] == row["models"]["fb"]

    (out / "rows" / mppi).unlink()
    assert study.run_study(p, out, cache, progress=False) == 1  # only the deleted row
    again = {f.name: f.read_text() for f in (out / "rows").glob("*.json")}
    assert again[rows_fb := "maze-reach_top_left__fb__none__s0.json"] == rows[rows_fb]  # not rewritten
    assert {f.name: f.stat().st_mtime_ns for f in (out / "models").iterdir()} == models  # nothing retrained
    fresh, old = json.loads(again[mppi]), json.loads(rows[mppi])
    assert (fresh["returns"], fresh["fingerprint"]) == (old["returns"], old["fingerprint"])
    assert study.run_study(p, out, cache, progress=False) == 0

    with pytest.raises(TdflowError, match=r"fb__none__s0.json: computed with other settings .* \(2 such rows\)"):
        study.run_study(dataclasses.replace(p, episodes=2), out, cache, progress=False)
    side = out / "models" / "fb_s0.json"
    side.write_text(json.dumps({**json.loads(side.read_text()), "fingerprint": "0" * 16}))
    (out / "rows" / rows_fb).unlink()
    with pytest.raises(TdflowError, match=r"fb_s0.safetensors: trained with other settings \(training fingerprint 0+"):
        study.run_study(p, out, cache, progress=False)


def test_fb_set_reaches_every_seeds_fb_and_refuses_the_old_one(tmp_path, capsys):
    """``--fb-set`` changes the study's FB config (its fingerprint too, so a folder's FB of other settings is
    refused); a bad field or value is one line before any work."""
    from tdflow.cli import main

    p = study.get_study_preset("maze", "tiny")
    wide = study.with_fb_settings(p, {"batch_size": 32, "backward_hidden": (16, 16)})
    assert dict(wide.fb_overrides) == {"batch_size": 32, "backward_hidden": (16, 16)}
    assert "--fb-set batch_size=32" in wide.note and study.with_fb_settings(p, {}) is p
    data = tmp_path / "d"
    assert study.fb_fingerprint(wide, 0, data) != study.fb_fingerprint(p, 0, data)
    assert study.fb_fingerprint(study.with_fb_settings(wide, {"batch_size": 64}), 0, data) == \
        study.fb_fingerprint(study.with_fb_settings(p, {"batch_size": 64, "backward_hidden": (16, 16)}), 0, data)
    for bad, msg in ((["batch_size=1"], "--fb-set: FBConfig.batch_size must be an integer >= 2"),
                     (["widht=3"], "--fb-set 'widht=3': expected FIELD=VALUE"),
                     (["lr_f=fast"], "cannot parse 'fast'"), (["bf16=maybe"], "FBConfig.bf16 must be")):
        base = ["gpi-study", "maze", "--preset", "tiny", "--out", str(tmp_path / "bad"), "--cache", str(tmp_path / "c")]
        assert main([*base, *(f"--fb-set={b}" for b in bad)]) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and "\n" not in err, err
    assert not (tmp_path / "bad").exists()  # refused before any work

    base = ["gpi-study", "maze", "--preset", "tiny", "--out", str(tmp_path / "run"), "--cache", str(tmp_path / "c"),
            "--planners", "fb"]
    assert main(base) == 0
    plain = load_fb(tmp_path / "run" / "models" / "fb_s0.safetensors")
    assert plain.config.batch_size == study.get_fb_preset("maze", "tiny").batch_size != 32
    capsys.readouterr()
    assert main([*base, "--fb-set", "batch_size=32"]) == 2  # the folder's FB row was made with the other FB
    assert "computed with other settings" in capsys.readouterr().err
    assert main([*base, "--fb-set", "batch_size=32", "--out", str(tmp_path / "run32")]) == 0
    assert load_fb(tmp_path / "run32" / "models" / "fb_s0.safetensors").config.batch_size == 32
    assert json.loads((tmp_path / "run32" / "preset.json").read_text())["fb_overrides"] == [["batch_size", 32]]


def test_study_fb_resumes_from_its_training_checkpoint(tmp_path, capsys):
    """A seed's FB trains with a checkpoint beside its file (deleted at the end), so a study stopped while FB
    trains continues it: a run resumed from step 100 gives the FB of the run that was not stopped."""
    from safetensors.torch import load_file

    from tdflow.data import load as load_data

    p = dataclasses.replace(study.get_study_preset("maze", "tiny"), planners=("fb",))
    cache = tmp_path / "cache"
    assert study.run_study(p, tmp_path / "straight", cache, progress=False) == 1
    assert not (tmp_path / "straight" / "models" / "fb_s0.ckpt").exists()
    (data_dir,) = [d for d in (cache / "data").iterdir() if d.is_dir()]
    data = load_data(data_dir, domain="maze", progress=False).transitions()
    models = tmp_path / "resumed" / "models"
    models.mkdir(parents=True)
    tdflow.fb.train_fb(data, "maze", preset="tiny", seed=0, steps=100, checkpoint=models / "fb_s0.ckpt")
    capsys.readouterr()
    assert study.run_study(p, tmp_path / "resumed", cache, progress=False) == 1
    assert "[resume] seed 0: FB from its training checkpoint at step 100" in capsys.readouterr().out
    assert not (models / "fb_s0.ckpt").exists()
    a, b = (load_file(str(d / "models" / "fb_s0.safetensors")) for d in (tmp_path / "straight", tmp_path / "resumed"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # another seed's checkpoint is refused in one line by train_fb's resume check
    tdflow.fb.train_fb(data, "maze", preset="tiny", seed=1, steps=100, checkpoint=models / "fb_s0.ckpt")
    (models / "fb_s0.safetensors").unlink()
    (tmp_path / "resumed" / "rows" / "maze-reach_top_left__fb__none__s0.json").unlink()
    with pytest.raises(TdflowError, match="seed 1 there, 0 here"):
        study.run_study(p, tmp_path / "resumed", cache, progress=False)
