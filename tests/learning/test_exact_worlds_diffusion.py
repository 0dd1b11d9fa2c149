"""Learning test of TD²-DD (tdflow's default diffusion formulation) on the linear-Gaussian world (CI-sized).

Thresholds were fixed before the first run and are never loosened: TD²-DD meets TD²-CFM's EMD bar of
`test_exact_worlds.py` (below 1/4 of the one-step predictor's) and its KL/dim is below 0.5 (the paper's
formulation measured 2.3 at 2,500 steps with a larger network, docs/methods.md).
"""

import pytest

from tdflow.bench.exact import ExactBenchConfig, format_table, run_exact

# The bootstrap's target chain runs in at most 5 DDIM steps instead of the default 10 (CI time; not a threshold).
NET = dict(widths=(64, 64), cond_widths=(64,), time_freq_dim=32, time_widths=(32, 32), bootstrap_steps=5)


@pytest.fixture(scope="module")
def result():
    cfg = ExactBenchConfig(world="linear-gaussian", gamma=0.95, steps=1500, dataset_size=50_000, eval_points=16,
                           eval_samples=256, seed=0, preset="cpu")
    out = run_exact(cfg, ["td2-dd"], progress=False, **NET)
    print("\n" + format_table(out))  # shown with `pytest -s` (and on failure)
    return out


def test_td2_dd_learns_the_successor_measure(result):
    b = result["baselines"]
    dd = result["rows"][0]
    assert dd["emd"] < 0.25 * b["one_step"], (dd, b)
    assert dd["kl_per_dim"] < 0.5, dd
