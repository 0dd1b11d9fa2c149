"""``tdflow bench exact`` on the row store: one row per (world, method, seed, settings), a rerun skips the
finished rows, other settings are other rows, and the numbers are the ones the bench gave before it had rows."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import pytest
import torch

from tdflow.bench import exact
from tdflow.bench.exact import ExactBenchConfig, run_exact
from tdflow.cli import main


def tiny(world: str) -> ExactBenchConfig:
    return ExactBenchConfig(world=world, steps=4, dataset_size=2000, eval_points=4, eval_samples=64, preset="tiny")


def _numbers(result: dict[str, Any]) -> dict[str, Any]:
    rows = [{k: v for k, v in r.items() if k not in ("train_seconds", "train_cpu_seconds")} for r in result["rows"]]
    return {"config": result["config"], "baselines": result["baselines"], "rows": rows}


@pytest.mark.parametrize("world", ["linear-gaussian", "ring"])
def test_rows_give_the_numbers_of_the_bench_before_rows(world: str, tmp_path: Path) -> None:
    """What the bench computed before it had rows: the baselines, then run_one's training and evaluation per
    method (no checkpoint, in this process) and the ratio; a row (checkpointed training, run by the executor,
    read back from its JSON) holds the same numbers, to the last digit."""
    cfg = tiny(world)
    got = _numbers(run_exact(cfg, ["td2-cfm"], progress=False, run_dir=tmp_path, amp="none"))
    world_, s, a = exact._setup(cfg)
    base = exact.baselines(world_, s, a, cfg.gamma, cfg.eval_samples, cfg.seed)
    before = exact.run_one(cfg, "td2-cfm", progress=False, amp="none")
    before["emd_ratio_one_step"] = before["emd"] / base["one_step"]
    want = _numbers({"config": asdict(cfg), "baselines": base, "rows": [before]})
    # through JSON text, so that a NaN (a mode test with too few samples on the ring) compares equal to itself
    assert json.dumps(got, sort_keys=True) == json.dumps(want, sort_keys=True)
    assert len(list((tmp_path / "rows").glob("*.json"))) == 1


def test_a_rerun_skips_finished_rows_and_other_settings_are_other_rows(tmp_path: Path, monkeypatch,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "rows-here"
    argv = ["bench", "exact", "--world", "linear-gaussian", "--steps", "4", "--methods", "td2-cfm", "--preset", "tiny",
            "--paper-net", "--eval-points", "4", "--eval-samples", "64", "--amp", "none", "--jobs", "1",
            "--run-dir", str(run_dir)]
    assert main([*argv, "--out", str(tmp_path / "first.json")]) == 0
    (row_file,) = (run_dir / "rows").glob("*.json")
    assert row_file.name.startswith("linear-gaussian__td2-cfm__") and row_file.name.endswith("__s0.json")
    row = json.loads(row_file.read_text())
    assert row["format"] == 1 and row["key"]["experiment"] == "bench-exact" and row["executor"]["executor"] == "local"
    first = json.loads((tmp_path / "first.json").read_text())
    assert set(first) == {"config", "baselines", "rows"}  # --out FILE: the JSON it always wrote
    assert first["rows"][0] == {**row["result"], "emd_ratio_one_step": first["rows"][0]["emd_ratio_one_step"]}
    table = capsys.readouterr().out.splitlines()

    def no_training(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("a finished row was run again")

    monkeypatch.setattr(exact, "run_one", no_training)
    assert main([*argv, "--out", str(tmp_path / "again.json")]) == 0
    assert json.loads((tmp_path / "again.json").read_text()) == first  # read back from its row
    again = capsys.readouterr().out.splitlines()
    assert [line for line in again if not line.startswith("[exact]")] == [
        line for line in table if not line.startswith(("[exact]", "[1/1]"))]
    assert "1 already done, 0 to run" in "\n".join(again)

    monkeypatch.undo()
    assert main([*argv[:5], "3", *argv[6:]]) == 0  # --steps 3: a new row beside the first
    assert len(list((run_dir / "rows").glob("*.json"))) == 2 and json.loads(row_file.read_text()) == row


def test_the_table_prints_the_uniform_mixing_and_reads_rows_without_it() -> None:
    """A ring row's table line carries the uniform component's share and the TV left; a row written before the
    diagnosis existed prints dashes there instead of failing."""
    modes = {"tv": 0.101, "off_ring": 0.13, "modes_hit": 1.0, "frac_p_below_0.01": 1.0, "median_p": 3e-8}
    row = {"method": "td2-dd", "emd": 0.095, "emd_ratio_one_step": 0.2, "ema": 0.012, "train_seconds": 1.0,
           "train_cpu_seconds": 1.0}
    result = {"config": asdict(tiny("ring")), "baselines": {"one_step": 0.47, "constant_gaussian": 0.6, "floor": 0.03},
              "rows": [{**row, "modes": {**modes, "uniform_mix": 0.157, "tv_unmixed": 0.038}},
                       {**row, "method": "td2-cfm", "modes": modes}]}
    lines = exact.format_table(result).splitlines()
    new = next(ln for ln in lines if ln.strip().startswith("td2-dd") and "0.157" in ln)
    assert new.split()[-2:] == ["0.157", "0.038"]
    old = [ln for ln in lines if ln.strip().startswith("td2-cfm") and "1.00" in ln]
    assert len(old) == 1 and old[0].split()[-2:] == ["—", "—"]


def test_the_oracle_data_are_exact_successor_samples_at_the_dataset_conditions() -> None:
    """exact_future_data keeps (s, a) and draws X ~ m^π(·|s, a): on the linear-Gaussian world the residuals
    against the closed-form moments, whitened, have mean 0 and identity covariance; a one-step next state
    does not pass (it is the gamma = 0 measure)."""
    from tdflow.envs.toy import make_world

    world = make_world("linear-gaussian")
    data = world.dataset(20_000, seed=0)
    oracle = exact.exact_future_data(world, data, 0.95, seed=0)
    assert torch.equal(oracle.obs, data.obs) and torch.equal(oracle.action, data.action)

    mean, cov = world.successor_moments(data.obs, data.action, 0.95)
    chol = torch.linalg.cholesky(cov)

    def whitened(x: torch.Tensor) -> torch.Tensor:
        r = (x.to(torch.float64) - mean).unsqueeze(-1)
        return torch.linalg.solve_triangular(chol, r, upper=False).squeeze(-1)

    z = whitened(oracle.next_obs)
    d = z.shape[1]
    assert z.mean(0).abs().max() < 0.05  # 4.5 SE at n = 20k
    assert (torch.cov(z.T) - torch.eye(d, dtype=torch.float64)).abs().max() < 0.06
    assert (torch.cov(whitened(data.next_obs).T) - torch.eye(d, dtype=torch.float64)).abs().max() > 0.15


def test_the_bench_trains_mc_cfm_on_the_oracle_data(monkeypatch) -> None:
    """run_one hands mc-cfm the exact futures (and every other method the one-step transitions)."""
    seen: dict[str, Any] = {}
    real_train = exact.tdflow.train

    def spy(data, *args, **kwargs):
        seen[kwargs["method"]] = data
        return real_train(data, *args, **kwargs)

    monkeypatch.setattr(exact.tdflow, "train", spy)
    cfg = tiny("ring")
    for m in ("mc-cfm", "td2-cfm"):
        exact.run_one(cfg, m, progress=False, amp="none")
    world = exact.make_world("ring")
    plain = world.dataset(cfg.dataset_size, seed=cfg.seed)
    assert torch.equal(seen["td2-cfm"].next_obs, plain.next_obs)
    want = exact.exact_future_data(world, plain, cfg.gamma, cfg.seed)
    assert torch.equal(seen["mc-cfm"].next_obs, want.next_obs)
    assert not torch.equal(want.next_obs, plain.next_obs)


def test_only_the_oracle_trains_on_futures() -> None:
    """The benches pick the oracle's data by the method's ``trains_on_futures``: mc-cfm alone sets it, so
    ``--methods all`` (every method but the oracle) is the 7 TD and one-step methods."""
    from tdflow.methods import METHODS

    assert [m for m, cls in METHODS.items() if cls.trains_on_futures] == ["mc-cfm"]


def test_the_methods_train_on_the_configs_device(monkeypatch, capsys) -> None:
    """``ExactBenchConfig.device`` is where tdflow.train runs (the spy trains on the CPU in its place and the
    evaluation, always on the CPU, reads that model); ``--device cuda`` without CUDA is a one-line error."""
    from dataclasses import replace

    seen: list[str] = []
    real_train = exact.tdflow.train

    def spy(data, *args, **kwargs):
        seen.append(kwargs["device"])
        return real_train(data, *args, **{**kwargs, "device": "cpu"})

    monkeypatch.setattr(exact.tdflow, "train", spy)
    res = exact.run_one(replace(tiny("ring"), device="cuda"), "td2-cfm", progress=False, amp="none")
    assert seen == ["cuda"] and res["emd"] > 0
    if not torch.cuda.is_available():
        assert main(["bench", "exact", "--device", "cuda", "--steps", "2"]) == 2
        assert "cuda" in capsys.readouterr().err.lower()
