"""MPPI: the elite update by hand, a 1-D problem with a known optimum, batching, seeding, warm starts."""

import numpy as np
import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.planning.dynamics import DynamicsModel
from tdflow.planning.dynamics import preset as dyn_preset
from tdflow.planning.mppi import (
    PRESETS,
    MPPIConfig,
    MPPIPlanner,
    elite_update,
    evaluate_mppi,
    model_returns,
    mppi_plan,
    preset,
)
from tdflow.policies import RandomPolicy, evaluate_return


class PointMass:
    """An analytic stand-in for the maze's point mass away from walls (element-wise, so exact in any batch).

    ``v' = 0.9375 v + 0.00625 a`` (terminal speed 0.1 at a = 1, first step 0.00625) and ``p' = p + 0.02 v'``.
    """

    obs_dim, action_dim = 4, 2

    def predict(self, obs, action):
        v = 0.9375 * obs[:, 2:] + 0.00625 * action
        return torch.cat([obs[:, :2] + 0.02 * v, v], dim=1)


class Integrator:
    """1-D ``s' = s + a``."""

    obs_dim, action_dim = 1, 1

    def predict(self, obs, action):
        return obs + action


def target_reward(states, actions):
    """``r(s', a) = −(s' − 3)²`` on ``(N, H, 1)`` states."""
    return -((states[..., 0] - 3.0) ** 2)


def test_elite_update_by_hand():
    cfg = MPPIConfig(num_candidates=3, num_elites=2, temperature=1.0, min_std=0.01, max_std=1.0, init_std=0.5)
    values = torch.tensor([[1.0, 3.0, 2.0]])
    actions = torch.tensor([0.9, -0.2, 0.4]).reshape(1, 3, 1, 1)
    mean, std = elite_update(values, actions, cfg)
    # elites: J = 3 (a = -0.2) and J = 2 (a = 0.4); std of (3, 2) = 0.5; logits (0, -1 / 0.5) = (0, -2)
    w = torch.softmax(torch.tensor([0.0, -2.0]), 0)
    m = w[0] * -0.2 + w[1] * 0.4
    assert torch.allclose(mean, m.reshape(1, 1, 1))
    s = torch.sqrt(w[0] * (-0.2 - m) ** 2 + w[1] * (0.4 - m) ** 2)
    assert torch.allclose(std, s.reshape(1, 1, 1))
    # equal returns: uniform weights over the first num_elites candidates (stable order)
    mean, std = elite_update(torch.zeros(1, 3), actions, cfg)
    assert torch.allclose(mean, torch.tensor(0.35).reshape(1, 1, 1))
    # the std is clamped into [min_std, max_std]
    mean, std = elite_update(torch.zeros(1, 3), torch.full((1, 3, 1, 1), 0.3), cfg)
    assert torch.allclose(std, torch.tensor(0.01).reshape(1, 1, 1))


def test_model_returns_discount():
    acts = torch.ones(1, 3, 1)
    j = model_returns(Integrator().predict, lambda s, a: s[..., 0], torch.zeros(1, 1), acts, gamma=0.5)
    assert torch.allclose(j, torch.tensor([1.0 + 0.5 * 2.0 + 0.25 * 3.0]))  # r = ŝ_{h+1} = h + 1


def test_mppi_finds_the_known_optimum_of_a_1d_problem():
    # From s = 0 the best sequence is (1, 1, 1, 0, 0, 0): reach 3 as fast as |a| <= 1 allows, then stay.
    cfg = preset("paper", horizon=6)
    best = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]).reshape(1, 6, 1)
    mean = mppi_plan(Integrator().predict, target_reward, torch.zeros(1, 1), torch.zeros(1, 6, 1), cfg,
                     [torch.Generator().manual_seed(0)])
    assert torch.allclose(mean, best, atol=0.05), mean.flatten()

    def value(a):
        return float(model_returns(Integrator().predict, target_reward, torch.zeros(1, 1), a, cfg.gamma))

    assert value(mean) > value(best) - 0.01 and value(best) > value(torch.zeros(1, 6, 1)) + 20


def test_one_round_with_few_candidates_is_worse():
    # the refinement matters: a single round of 8 candidates lands far from the optimum
    cfg = MPPIConfig(horizon=6, num_candidates=8, num_rounds=1, num_elites=2)
    mean = mppi_plan(Integrator().predict, target_reward, torch.zeros(1, 1), torch.zeros(1, 6, 1), cfg,
                     [torch.Generator().manual_seed(0)])
    best = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]).reshape(1, 6, 1)
    assert (mean - best).abs().max() > 0.2


def starts(n, seed=0):
    rng = np.random.default_rng(seed)
    pos = np.c_[rng.uniform(-0.29, -0.15, n), rng.uniform(0.15, 0.29, n)]
    return np.c_[pos, rng.uniform(-0.05, 0.05, (n, 2))].astype(np.float32)


def run(planner, obs, steps):
    out = []
    model = PointMass()
    o = torch.as_tensor(obs)
    for _ in range(steps):
        a = planner(o.numpy())
        assert a.shape == (o.shape[0], 2) and a.dtype == np.float32 and np.abs(a).max() <= 1.0
        out.append(a)
        o = model.predict(o, torch.as_tensor(a))
    return np.stack(out, 1)


CFG = MPPIConfig(horizon=8, num_candidates=32, num_rounds=3, num_elites=8, replan_every=2)


def test_batched_episodes_equal_one_by_one():
    obs = starts(3)
    batched = run(MPPIPlanner(PointMass(), "maze-reach_top_left", CFG, seed=7), obs, 6)
    for e in range(3):
        single = run(MPPIPlanner(PointMass(), "maze-reach_top_left", CFG, seed=7 + e), obs[e:e + 1], 6)
        # equal up to float32 rounding: reductions over a batch of 3 may vectorise differently than over 1
        np.testing.assert_allclose(batched[e:e + 1], single, rtol=0, atol=1e-6)
        if e > 0:
            assert not np.allclose(batched[e:e + 1], batched[:1])  # rows are not copies of each other


def test_deterministic_under_a_seed_and_reset_restarts():
    obs = starts(2)
    p = MPPIPlanner(PointMass(), "maze-loop", CFG, seed=1)
    a1 = run(p, obs, 5)
    p.reset()
    a2 = run(p, obs, 5)
    a3 = run(MPPIPlanner(PointMass(), "maze-loop", CFG, seed=1), obs, 5)
    a4 = run(MPPIPlanner(PointMass(), "maze-loop", CFG, seed=2), obs, 5)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(a1, a3)
    assert not np.array_equal(a1, a4)


def test_warm_start_shift_and_replanning_cadence():
    p = MPPIPlanner(PointMass(), "maze-reach_top_left", CFG.replace(replan_every=3), seed=0)
    seen, plans = [], []
    real = p.plan

    def spy(obs, mean):
        seen.append(mean.clone())
        plans.append(real(obs, mean))
        return plans[-1]

    p.plan = spy
    acts = run(p, starts(2), 7)
    assert len(seen) == 3 and p.stats["plans"] == 3  # steps 0, 3, 6
    lat = p.latency_summary()  # one record per planning call, in the GPI planners' format
    assert lat["planning_steps"] == 3 and lat["episodes_per_step"] == 2
    assert 0 <= lat["cpu_median_s"] <= lat["cpu_max_s"] and lat["wall_mean_s"] > 0
    assert abs(lat["cpu_mean_s"] * 3 - p.stats["plan_cpu_s"]) < 1e-9
    assert torch.equal(seen[0], torch.zeros(2, 8, 2))
    assert torch.equal(seen[1][:, :5], plans[0][:, 3:]) and torch.equal(seen[1][:, 5:], torch.zeros(2, 3, 2))
    np.testing.assert_array_equal(acts[:, :3], plans[0][:, :3].numpy())  # executes the planned means
    p.reset()
    run(p, starts(2), 1)
    assert torch.equal(seen[-1], torch.zeros(2, 8, 2))  # reset cleared the warm start
    assert p.latency_summary()["planning_steps"] == 1  # and the latency record


def test_mppi_with_an_exact_model_reaches_the_goal():
    # maze-reach_top_left: the goal is in the start room, so the analytic free-space model is exact
    # until a wall; MPPI must beat the uniform random policy on the same start states by a wide margin.
    cfg = MPPIConfig(horizon=16, num_candidates=32, num_rounds=2, num_elites=8, replan_every=4)
    info = {}
    r = evaluate_mppi(PointMass(), "maze-reach_top_left", episodes=1, seed=1000, cfg=cfg, progress=False,
                      info=info)
    rand = evaluate_return(RandomPolicy(2, seed=0), "maze-reach_top_left", episodes=1, seed=1000)
    assert r.shape == (1,) and info["plans"] == 250
    assert r[0] > 700 and r[0] > rand[0] + 300, (r, rand)


def test_planner_runs_on_a_dynamics_model():
    m = DynamicsModel(4, 2, dyn_preset("tiny"))
    p = MPPIPlanner(m, "maze-square", CFG, seed=0)
    a = p(torch.as_tensor(starts(2)))
    assert isinstance(a, torch.Tensor) and a.shape == (2, 2)
    p.reset()
    single = p(starts(2)[0])  # one observation (obs_dim,) -> one action (action_dim,)
    assert single.shape == (2,) and np.abs(single).max() <= 1.0


def test_presets_and_bad_input():
    paper = preset("paper")
    assert (paper.num_candidates, paper.num_rounds, paper.num_elites) == (256, 10, 64)
    assert paper.horizon_for("maze") == 128 and paper.horizon_for("walker") == 32
    assert set(PRESETS) == {"paper", "cpu", "tiny"}
    with pytest.raises(TdflowError, match="unknown MPPI preset"):
        preset("fast")
    with pytest.raises(TdflowError, match="num_elites"):
        MPPIConfig(num_candidates=8, num_elites=9)
    with pytest.raises(TdflowError, match="temperature"):
        MPPIConfig(temperature=0.0)
    with pytest.raises(TdflowError, match="gamma"):
        MPPIConfig(gamma=1.0)
    with pytest.raises(TdflowError, match="exceeds the walker horizon"):
        MPPIConfig(replan_every=40).horizon_for("walker")
    with pytest.raises(TdflowError, match="quadruped"):
        MPPIPlanner(PointMass(), "quadruped-run", CFG)
    with pytest.raises(TdflowError, match="obs_dim is 1, env has 4"):
        MPPIPlanner(Integrator(), "maze-loop", CFG)
    with pytest.raises(TdflowError, match="model has no 'obs_dim'"):
        MPPIPlanner(object(), "maze-loop", CFG)
    p = MPPIPlanner(PointMass(), "maze-loop", CFG)
    p(starts(2))
    with pytest.raises(TdflowError, match="call reset"):
        p(starts(3))
    with pytest.raises(TdflowError, match=r"expected obs of shape \(N, 4\)"):
        p(np.zeros((2, 3)))
    with pytest.raises(TdflowError, match="plans for 'maze-loop', not 'maze-square'"):
        evaluate_return(p, "maze-square", episodes=1)
