"""tdflow bench accuracy: milestones, overrides, the power-law fit and one tiny end-to-end run."""

import argparse
import json
import math

import numpy as np
import pytest

from tdflow.bench import accuracy as acc
from tdflow.errors import TdflowError


def test_milestones_and_overrides():
    assert acc.milestones("1000,250", 2000) == [250, 1000, 2000]
    assert acc.milestones("log:3", 1000) == [250, 500, 1000]
    for bad in ("0", "3000", "a,b", "log:0"):
        with pytest.raises(TdflowError):
            acc.milestones(bad, 2000)
    ov = acc.parse_overrides(["ema=0.2", "lr_schedule=cosine", "widths=[256, 256]", "sample_ema=null"])
    assert ov == {"ema": 0.2, "lr_schedule": "cosine", "widths": (256, 256), "sample_ema": None}
    with pytest.raises(TdflowError, match="FIELD=VALUE"):
        acc.parse_overrides(["ema"])


def _record(name, seed, a, b, xs):
    return {"name": name, "seed": seed, "evals": [
        {"step": i + 1, "train_cpu_s": x, "emd": a * x ** b, "mse_v": 10 * a * x ** b, "v_hat": 1.0, "v": 2.0,
         "effective_horizon_ratio": 0.9} for i, x in enumerate(xs)]}


def test_power_law_fit_recovers_the_exponent_and_where_it_reaches_the_paper():
    xs = [10.0, 100.0, 1000.0, 10000.0]
    s = acc.summarise([_record("r", 0, 2.0, -0.5, xs), _record("r", 1, 2.0, -0.5, xs)], fit_from=0.0)
    fit = s["r"]["fits"]["emd"]
    assert fit["exponent"] == pytest.approx(-0.5) and fit["a"] == pytest.approx(2.0)
    # 2 x^-0.5 = 0.02  <=>  x = 1e4
    assert fit["cpu_s_to_paper"] == pytest.approx(1e4)
    assert s["r"]["rows"][0]["seeds"] == 2
    # a curve that does not fall never reaches it
    flat = acc.summarise([_record("f", 0, 1.0, 0.1, xs)], fit_from=0.0)
    assert math.isinf(flat["f"]["fits"]["emd"]["cpu_s_to_paper"])


def test_plot_and_table(tmp_path):
    xs = [10.0, 100.0, 1000.0]
    s = acc.summarise([_record("r", 0, 2.0, -0.5, xs)], fit_from=0.0)
    path = acc.plot(s, tmp_path / "f.png")
    assert path.stat().st_size > 1000
    text = "\n".join(acc.markdown(s))
    assert "| r | 1 | 3 | 1000 |" in text and "-0.500" in text


def test_protocol_starts_are_refused_without_the_flag(tmp_path):
    p = argparse.ArgumentParser()
    acc.add_arguments(p)
    with pytest.raises(TdflowError, match="protocol's evaluation starts"):
        acc.run(p.parse_args(["--gt-seed", "0", "--out", str(tmp_path)]))


def test_tiny_end_to_end(tmp_path):
    p = argparse.ArgumentParser()
    acc.add_arguments(p)
    args = p.parse_args(["--preset", "tiny", "--evals", "5", "--set", "steps=10", "--set", "ema=0.2",
                         "--starts", "2", "--samples", "16", "--cache", str(tmp_path / "c"),
                         "--out", str(tmp_path / "o"), "--name", "t", "--diagnose", "3", "--on-policy", "2"])
    assert acc.run(args) == 0
    rec = json.loads((tmp_path / "o" / "t__s0.json").read_text())
    assert [e["step"] for e in rec["evals"]] == [5, 10] and rec["ema"] == 0.2 and rec["gt_seed"] == 1
    # two episodes of the policy's own transitions (1,000 steps each) were added to the tiny preset's 400
    assert rec["on_policy_starts"] == 2 and rec["num_transitions"] == 400 + 2 * 1000
    later = rec["evals"][1]
    assert later["train_cpu_s"] > rec["evals"][0]["train_cpu_s"] > 0
    assert np.isfinite(later["emd"]) and later["v"] is not None
    # the diagnostics: the target network and a 3-step sampler, each a full set of metrics
    assert set(later["target"]) == set(later["ode3"]) >= {"emd", "mse_v", "v_hat", "effective_horizon_ratio"}
    assert later["ode3"]["emd"] != later["emd"]


def test_monte_carlo_oracle_data_are_geometric_futures_of_the_first_states():
    """The oracle's pairs: conditions are the first K states of on-policy episodes, futures lie j >= 1 steps
    later on the same episode, with mean offset near 1 / (1 - gamma)."""
    from tdflow import envs
    from tdflow.eval.ground_truth import rollout

    task, gamma, k = "maze-loop", 0.9, 5

    def policy(obs):
        return np.tile(np.array([[0.5, -0.3]], dtype=np.float32), (len(obs), 1))

    data = acc.monte_carlo_data(task, policy, gamma, num_episodes=3, conditions=k, seed=7)
    horizon = k + 50  # conditions + 5 / (1 - gamma)
    traj = rollout(task, policy, 3, horizon, seed=7, progress=False)["trajectory"]
    assert data.obs.shape == (3 * k, envs.make(task).spec.state_dim)
    np.testing.assert_allclose(data.obs.numpy(), traj[:, :k].reshape(-1, traj.shape[-1]))
    np.testing.assert_allclose(data.action.numpy(), 0.5 * np.sign(data.action.numpy()) * [1, 0.6], rtol=1e-6)
    offsets = []
    for row in range(3 * k):
        e, i = divmod(row, k)
        hit = np.flatnonzero(np.all(np.isclose(traj[e, i + 1:], data.next_obs[row].numpy()), axis=1))
        assert hit.size, "the future must be a later state of the same episode"
        offsets.append(hit[0] + 1)
    assert min(offsets) >= 1 and max(offsets) <= horizon
    with pytest.raises(TdflowError, match="conditions"):
        acc.monte_carlo_data(task, policy, gamma, num_episodes=1, conditions=0)
