"""Learning tests on a world with an exact successor measure (CI-sized).

Thresholds were fixed before the first run and are never loosened:
- TD²-CFM's EMD to the exact successor measure is below 1/4 of the one-step predictor's and below
  1/2 of the best constant Gaussian's (that weak model itself beats the one-step predictor);
- at an equal budget TD²-CFM's EMD is below TD-CFM's.

The diffusion methods' learning test is `test_exact_worlds_diffusion.py` (its own file, so the two
fixtures train in parallel under pytest-xdist).
"""

import pytest

from tdflow.bench.exact import ExactBenchConfig, format_table, run_exact

# The bootstrap's target samples come from 5 midpoint steps instead of the default 10: the ODE solve is most
# of a TD²-CFM step, and at this budget 5 steps gave the same EMD (0.1050 against 0.1052 with 10 steps).
NET = dict(widths=(64, 64), cond_widths=(64,), time_freq_dim=32, time_widths=(32, 32), train_ode_steps=5)


@pytest.fixture(scope="module")
def result():
    cfg = ExactBenchConfig(world="linear-gaussian", gamma=0.95, steps=1500, dataset_size=50_000, eval_points=16,
                           eval_samples=256, seed=0, preset="cpu")
    out = run_exact(cfg, ["td2-cfm", "td-cfm"], progress=False, **NET)
    print("\n" + format_table(out))  # shown with `pytest -s` (and on failure)
    return out


def test_td2_cfm_far_below_one_step_and_constant_gaussian(result):
    b = result["baselines"]
    td2 = next(r for r in result["rows"] if r["method"] == "td2-cfm")
    assert b["constant_gaussian"] < b["one_step"], b  # the weak model beats the one-step predictor
    assert td2["emd"] < 0.25 * b["one_step"], (td2, b)
    assert td2["emd"] < 0.5 * b["constant_gaussian"], (td2, b)


def test_td2_cfm_beats_td_cfm_at_equal_budget(result):
    rows = {r["method"]: r for r in result["rows"]}
    assert rows["td2-cfm"]["emd"] < rows["td-cfm"]["emd"], rows
    assert rows["td2-cfm"]["kl_per_dim"] < rows["td-cfm"]["kl_per_dim"], rows

