"""The runner with the ``tiny`` preset on the real maze: rows, skip-on-restart, and bad input.

One module-scoped run (real data collection, TD3, ground truth and GHM training, all a few steps)
is shared by the tests; each bad-input test works on its own copy of the run folder.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import tdflow
from tdflow.cli import main
from tdflow.errors import TdflowError
from tdflow.experiments.presets import PRESETS, Variant, get_preset
from tdflow.experiments.rows import check_model, model_path
from tdflow.experiments.runner import RowKey, plan_rows, run_experiment

# A per-method override on one method only (ExperimentPreset.method_overrides), checked on the real rows.
PRESET = dataclasses.replace(get_preset("table1", "tiny"), methods=("td-cfm", "gan"), seeds=1,
                             method_overrides=(("td-cfm", (("ema", 0.3),)),))


@pytest.fixture(scope="module")
def done(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("runner")
    out, cache = base / "run", base / "cache"
    summary = run_experiment(PRESET, out, cache, jobs=1, tasks=["maze-loop"], episodes=1)
    assert len(summary["done"]) == 2 and summary["skipped"] == 0
    return out, cache


def _copy(done: tuple[Path, Path], tmp_path: Path) -> tuple[Path, Path]:
    out, cache = tmp_path / "run", tmp_path / "cache"
    shutil.copytree(done[0], out)
    shutil.copytree(done[1], cache)
    return out, cache


def test_rows_are_written_with_metrics_timings_and_versions(done: tuple[Path, Path]) -> None:
    out, _ = done
    rows = {p.stem: json.loads(p.read_text()) for p in (out / "rows").glob("*.json")}
    assert set(rows) == {"maze-loop__td-cfm__g0.99__s0", "maze-loop__gan__g0.99__s0"}
    td = rows["maze-loop__td-cfm__g0.99__s0"]
    assert td["preset"] == "table1/tiny" and td["gamma"] == 0.99 and td["eval"]["num_starts"] == 2
    assert np.isfinite(td["metrics"]["emd_euclidean"]) and np.isfinite(td["metrics"]["nll"])
    assert rows["maze-loop__gan__g0.99__s0"]["metrics"]["nll"] is None  # no density
    # The standardised NLL uses the normaliser saved with the real model (docs/evaluation.md §5).
    std = tdflow.load(out / "models" / "maze-loop__td-cfm__g0.99__s0.safetensors").std
    assert td["metrics"]["state_log_scale"] == pytest.approx(float(torch.log(std.double()).mean()))
    assert td["metrics"]["nll_standardized"] == pytest.approx(td["metrics"]["nll"] - td["metrics"]["state_log_scale"])
    assert "nll_standardized" not in rows["maze-loop__gan__g0.99__s0"]["metrics"]
    # The effective discount: the runner's ground truth keeps its rollouts, so every row has one.
    for r in rows.values():
        assert 0.0 < r["metrics"]["effective_gamma"] < 1.0 and r["metrics"]["effective_horizon_ratio"] > 0
        assert isinstance(r["metrics"]["effective_gamma_at_edge"], bool)
        assert len(r["effective_discount"]["grid_emd"]) == len(r["effective_discount"]["grid_gamma"]) == 14
    assert td["ghm_meta"]["ema"] == 0.3 and td["ghm_overrides"]["ema"] == 0.3  # td-cfm's own recipe ...
    assert rows["maze-loop__gan__g0.99__s0"]["ghm_meta"]["ema"] != 0.3  # ... and not the GAN's
    assert td["timings"]["train_s"] > 0 and td["versions"]["torch"].startswith("2.13")
    assert td["inputs"]["policy_id"].startswith("file:") and Path(td["samples_file"]).is_file()
    assert not list((out / "rows").glob(".*"))  # no temporary files left behind
    curve = (out / "logs" / "maze-loop__td-cfm__g0.99__s0" / "metrics.csv").read_text().splitlines()
    assert curve[0].startswith("step,train/loss_model") and curve[-1].startswith("30,")  # per-row training log


def test_restart_skips_finished_rows_and_reevaluates_saved_models(done: tuple[Path, Path], tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out, cache = _copy(done, tmp_path)
    before = (out / "rows" / "maze-loop__gan__g0.99__s0.json").read_text()
    (out / "rows" / "maze-loop__td-cfm__g0.99__s0.json").unlink()  # as if evaluation had crashed
    summary = run_experiment(PRESET, out, cache, jobs=1, tasks=["maze-loop"], episodes=1)
    assert summary["skipped"] == 1 and [r["row_id"] for r in summary["done"]] == ["maze-loop__td-cfm__g0.99__s0"]
    assert summary["done"][0]["row"]["timings"]["model_reused"] is True  # trained model kept, not retrained
    assert (out / "rows" / "maze-loop__gan__g0.99__s0.json").read_text() == before
    capsys.readouterr()
    again = run_experiment(PRESET, out, cache, jobs=1, tasks=["maze-loop"], episodes=1)
    assert again["skipped"] == 2 and not again["done"]
    assert "2 already done, 0 to run" in capsys.readouterr().out


def test_checkpoint_of_another_dimension_or_row_is_refused(done: tuple[Path, Path], tmp_path: Path) -> None:
    out, cache = _copy(done, tmp_path)
    key = RowKey("table1", "tiny", "maze-loop", "td-cfm", 0, "g0.99")
    ghm = tdflow.load(model_path(out, key))
    walker = SimpleNamespace(state_dim=24, action_dim=6)
    with pytest.raises(TdflowError, match="checkpoint belongs to row maze-loop/td-cfm, not walker-run/td-cfm"):
        check_model(ghm, model_path(out, key), dataclasses.replace(key, task="walker-run"), walker, 0.99)
    # Without its sidecar (a bare checkpoint copied in), the dimensions still give it away.
    sidecar = model_path(out, key).with_suffix(".json")
    saved = sidecar.read_text()
    sidecar.unlink()
    with pytest.raises(TdflowError, match="state_dim 4, action_dim 2; task walker-run has 24, 6"):
        check_model(ghm, model_path(out, key), dataclasses.replace(key, task="walker-run"), walker, 0.99)
    with pytest.raises(TdflowError, match="checkpoint is td-cfm gamma=0.99, expected td-cfm gamma=0.9"):
        check_model(ghm, model_path(out, key), key, SimpleNamespace(state_dim=4, action_dim=2), 0.9)
    sidecar.write_text(saved)
    # A checkpoint of another row placed where this row's model goes: one-line error, rows kept.
    gan = dataclasses.replace(key, method="gan")
    for suffix in (".safetensors", ".json"):
        shutil.copy(model_path(out, key).with_suffix(suffix), model_path(out, gan).with_suffix(suffix))
    (out / "rows" / f"{gan.row_id}.json").unlink()
    with pytest.raises(TdflowError, match="belongs to row maze-loop/td-cfm, not maze-loop/gan"):
        run_experiment(PRESET, out, cache, jobs=1, tasks=["maze-loop"], episodes=1)
    assert (out / "rows" / f"{key.row_id}.json").is_file()


def test_policy_of_another_task_is_refused(done: tuple[Path, Path], tmp_path: Path) -> None:
    out, cache = _copy(done, tmp_path)
    (pol,) = (cache / "policies").glob("maze-loop__*.safetensors")
    meta = json.loads(__import__("safetensors").safe_open(str(pol), "pt").metadata()["meta"])
    from tdflow.policies import load_policy

    p = load_policy(pol)
    p.meta = {**meta, "task": "maze-reach_top_left"}
    p.save(pol)
    (out / "rows" / "maze-loop__gan__g0.99__s0.json").unlink()
    with pytest.raises(TdflowError, match="policy was trained for task 'maze-reach_top_left', not 'maze-loop'"):
        run_experiment(PRESET, out, cache, jobs=1, tasks=["maze-loop"], episodes=1)
    assert (out / "rows" / "maze-loop__td-cfm__g0.99__s0.json").is_file()


def test_missing_ground_truth_file_is_a_one_line_error(done: tuple[Path, Path], tmp_path: Path) -> None:
    out, cache = _copy(done, tmp_path)
    (npz,) = (cache / "ground_truth").glob("*.npz")
    npz.unlink()
    (out / "rows" / "maze-loop__gan__g0.99__s0.json").unlink()
    with pytest.raises(TdflowError, match=r"ground truth file .*\.npz does not exist") as e:
        run_experiment(PRESET, out, cache, jobs=1, tasks=["maze-loop"], episodes=1)
    assert "\n" not in str(e.value)
    assert list((cache / "ground_truth").glob("*.json"))  # the cache is not silently overwritten
    assert (out / "rows" / "maze-loop__td-cfm__g0.99__s0.json").is_file()


def test_bad_names_and_foreign_out_dir(done: tuple[Path, Path], tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    out, cache = _copy(done, tmp_path)
    with pytest.raises(TdflowError, match="unknown task 'maze-nowhere'"):
        plan_rows(PRESET, tasks=["maze-nowhere"])
    with pytest.raises(TdflowError, match="unknown method 'td3-cfm'"):
        plan_rows(PRESET, methods=["td3-cfm"])
    with pytest.raises(TdflowError, match="holds rows of preset 'table1/tiny', not 'horizon/tiny'"):
        run_experiment(get_preset("horizon", "tiny"), out, cache, jobs=1)
    assert main(["run", "table1", "--preset", "huge"]) == 2
    assert "has no preset 'huge'" in capsys.readouterr().err


def test_row_overrides_are_preset_then_method_then_variant() -> None:
    p = dataclasses.replace(get_preset("quality", "tiny"), ghm_overrides=(("steps", 5), ("lr", 1.0)),
                            method_overrides=(("td2-cfm", (("lr", 2.0), ("ema", 0.1))),))
    v = Variant("v", 0.99, (("ema", 0.2),))
    assert p.row_overrides("td2-cfm", v) == {"steps": 5, "lr": 2.0, "ema": 0.2}
    assert p.row_overrides("td-cfm", Variant("w")) == {"steps": 5, "lr": 1.0}


def test_cpu_td2_cfm_bootstrap_uses_two_ode_steps_and_nothing_else_changes() -> None:
    q = get_preset("quality", "cpu")
    v = q.variants[0]
    assert q.row_overrides("td2-cfm", v)["train_ode_steps"] == 2
    assert "train_ode_steps" not in q.row_overrides("td-cfm", v)  # other methods keep the method default 10
    assert "train_ode_steps" not in get_preset("quality", "paper").row_overrides("td2-cfm", v)
    ode = get_preset("ode-steps", "cpu")
    assert [ode.row_overrides("td2-cfm", w)["train_ode_steps"] for w in ode.variants] == [2, 5, 10, 20]


def test_every_experiment_has_paper_and_cpu_presets() -> None:
    for exp in ("table1", "horizon", "ode-steps", "curved", "quality"):
        paper, cpu = PRESETS[(exp, "paper")], PRESETS[(exp, "cpu")]
        assert paper.ghm_preset == "paper" and paper.seeds == 3
        assert (paper.eval.num_starts, paper.eval.num_samples, paper.eval.horizon) == (64, 2048, 1000)
        assert cpu.ghm_preset == "cpu"
    assert len(PRESETS[("table1", "paper")].tasks) == 19
    assert [v.gamma for v in PRESETS[("horizon", "paper")].variants] == [0.8, 0.9, 0.95, 0.98, 0.99]
    rows = plan_rows(PRESETS[("ode-steps", "cpu")])
    assert [dict(v.overrides)["eval_ode_steps"] for _, v in rows[::3]] == [2, 5, 10, 20]


def test_pending_rows_run_seed_major(done: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A study stopped part-way should hold every method at seed 0 before any method's seed 1.
    import tdflow.experiments.runner as runner

    out, cache = _copy(done, tmp_path)
    order: list[str] = []
    monkeypatch.setattr(runner, "_dispatch", lambda jobs, executor: order.extend(j.key.row_id for j in jobs) or [])
    run_experiment(dataclasses.replace(PRESET, seeds=2), out, cache, jobs=1, tasks=["maze-loop"], episodes=1)
    assert order == ["maze-loop__td-cfm__g0.99__s1", "maze-loop__gan__g0.99__s1"]  # seed 0 rows are done
    order.clear()
    run_experiment(dataclasses.replace(PRESET, seeds=2), tmp_path / "fresh", cache, jobs=1, tasks=["maze-loop"],
                   episodes=1)
    assert order == ["maze-loop__td-cfm__g0.99__s0", "maze-loop__gan__g0.99__s0",
                     "maze-loop__td-cfm__g0.99__s1", "maze-loop__gan__g0.99__s1"]


def test_interrupted_row_resumes_from_its_checkpoint_bit_for_bit(done: tuple[Path, Path], tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    # A row stopped part-way (a job's time limit, Ctrl-C) continues from its last training checkpoint on the
    # next run, and ends with the very model an uninterrupted run trains; its curve has each step once.
    from tdflow.training.trainer import Trainer

    _, cache = _copy(done, tmp_path)
    preset = dataclasses.replace(PRESET, methods=("td-cfm",), ghm_overrides=(*PRESET.ghm_overrides, ("log_every", 5)))
    row = "maze-loop__td-cfm__g0.99__s0"
    straight = run_experiment(preset, tmp_path / "straight", cache, jobs=1, tasks=["maze-loop"], episodes=1)
    assert straight["done"][0]["status"] == "done"

    real_step = Trainer.train_step

    def stop_at_23(self: Trainer):  # type: ignore[no-untyped-def]
        if self.step == 23:
            raise RuntimeError("interrupted")
        return real_step(self)

    monkeypatch.setattr(Trainer, "train_step", stop_at_23)
    out = tmp_path / "resumed"
    with pytest.raises(TdflowError, match="1 of 1 rows failed.*interrupted"):
        run_experiment(preset, out, cache, jobs=1, tasks=["maze-loop"], episodes=1)
    ckpt = out / "checkpoints" / f"{row}.ckpt"
    assert ckpt.is_file() and not (out / "models" / f"{row}.safetensors").exists()
    monkeypatch.setattr(Trainer, "train_step", real_step)
    capsys.readouterr()
    second = run_experiment(preset, out, cache, jobs=1, tasks=["maze-loop"], episodes=1)
    assert f"[resume] {row}: from its training checkpoint at step 20/30" in capsys.readouterr().out
    assert second["done"][0]["row"]["timings"]["resumed_from_step"] == 20
    assert not ckpt.exists()  # replaced by the saved model
    a = tdflow.load(tmp_path / "straight" / "models" / f"{row}.safetensors")
    b = tdflow.load(out / "models" / f"{row}.safetensors")
    for pa, pb in zip(a.nets.parameters(), b.nets.parameters(), strict=True):
        assert torch.equal(pa, pb)
    steps = [int(line.split(",", 1)[0]) for line in (out / "logs" / row / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == [5, 10, 15, 20, 25, 30]
    assert second["done"][0]["row"]["metrics"] == straight["done"][0]["row"]["metrics"]


def test_reuse_models_copies_an_identically_trained_model(done: tuple[Path, Path], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    # The quality bench's seed-0 TD-CFM row trains exactly what table1's does (same task, method, seed, gamma,
    # GHM preset and overrides, dataset and policy): with --reuse-models it copies that model and only
    # evaluates, and gets the very same metrics. Its seed 1 has no twin and is trained. The run folder and
    # cache are copies, so the match goes by content (dataset tag, policy hash), not by paths.
    from tdflow.runs.store import row_fingerprint

    table1_out, cache = _copy(done, tmp_path)
    out = tmp_path / "quality"
    # (the same per-method recipe as table1's rows: without it the training differs and nothing is reused)
    preset = dataclasses.replace(get_preset("quality", "tiny"), methods=("td-cfm",), seeds=2,
                                 method_overrides=PRESET.method_overrides)
    capsys.readouterr()
    run_experiment(preset, out, cache, jobs=1, episodes=1, reuse_models=[str(table1_out)])
    row0, row1 = (json.loads((out / "rows" / f"maze-loop__td-cfm__g0.99__s{s}.json").read_text()) for s in (0, 1))
    twin = json.loads((table1_out / "rows" / "maze-loop__td-cfm__g0.99__s0.json").read_text())
    source = str(table1_out / "models" / "maze-loop__td-cfm__g0.99__s0.safetensors")
    assert f"[reuse] maze-loop__td-cfm__g0.99__s0: the model of {source}" in capsys.readouterr().out
    assert row0["timings"]["model_reused"] is True and row0["timings"]["reused_from"] == source
    assert not (out / "logs" / "maze-loop__td-cfm__g0.99__s0").exists()  # no training happened
    assert row0["metrics"] == twin["metrics"]
    assert row0["train_fingerprint"] == row_fingerprint(twin) != row1["train_fingerprint"]
    assert row1["timings"]["model_reused"] is False and row1["timings"]["reused_from"] is None
    # A run folder of a differently trained model (other GHM steps) is not a match.
    other = dataclasses.replace(preset, ghm_overrides=(("steps", 31),), seeds=1)
    capsys.readouterr()
    run_experiment(other, tmp_path / "other", cache, jobs=1, episodes=1, reuse_models=[str(table1_out)])
    assert "[reuse]" not in capsys.readouterr().out


def test_training_fingerprint_sees_every_input_and_nothing_else() -> None:
    from tdflow.api import expected_configs
    from tdflow.runs.store import training_fingerprint

    train, method = expected_configs("cpu", "td2-cfm", {"steps": 10})
    base = dict(task="maze-loop", method="td2-cfm", seed=0, gamma=0.99, train_config=train, method_config=method,
                data="/nonexistent/data", policy_id="abc")
    ref = training_fingerprint(**base)
    # the configs are resolved: naming a default explicitly (the ODE-steps ablation's 10-step row) or a
    # JSON round trip (tuples read back as lists) is the same training; log/checkpoint cadences are not part
    assert training_fingerprint(**{**base, "train_config": json.loads(json.dumps(train))}) == ref
    assert training_fingerprint(**{**base, "train_config": {**train, "log_every": 7, "checkpoint_every": 9}}) == ref
    t10, m10 = expected_configs("cpu", "td2-cfm", {"steps": 10, "train_ode_steps": 10, "eval_ode_steps": 10})
    assert training_fingerprint(**{**base, "train_config": t10, "method_config": m10}) == ref
    t2, m2 = expected_configs("cpu", "td2-cfm", {"steps": 10, "train_ode_steps": 2, "eval_ode_steps": 2})
    changed = [("task", "maze-square"), ("method", "td-cfm"), ("seed", 1), ("gamma", 0.98),
               ("train_config", {**train, "steps": 11}), ("train_config", {**train, "amp": "bf16"}),
               ("method_config", m2), ("data", "/other"), ("policy_id", "abd")]
    for k, v in changed:
        assert training_fingerprint(**{**base, k: v}) != ref, k


def test_reuse_models_of_a_folder_that_is_not_a_run_is_a_one_line_error(done: tuple[Path, Path],
                                                                         tmp_path: Path) -> None:
    out, cache = _copy(done, tmp_path)
    with pytest.raises(TdflowError, match="not a run folder"):
        run_experiment(PRESET, out, cache, jobs=1, tasks=["maze-loop"], episodes=1, reuse_models=[str(tmp_path)])
    with pytest.raises(TdflowError, match="the run folder itself"):
        run_experiment(PRESET, out, cache, jobs=1, tasks=["maze-loop"], episodes=1, reuse_models=[str(out)])


def test_diffusion_methods_sample_in_40_ddim_steps_at_cpu_and_paper_scale() -> None:
    v = get_preset("quality", "cpu").variants[0]
    for scale in ("cpu", "paper"):
        q = get_preset("quality", scale)
        assert q.row_overrides("td-dd", v)["ddim_steps"] == 40
        assert q.row_overrides("td2-dd", v)["ddim_steps"] == 40
        assert "ddim_steps" not in q.row_overrides("td2-cfm", v)  # a diffusion setting only
