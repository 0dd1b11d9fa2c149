"""The switching-policy value (Thakoor et al. 2022) on a tabular MDP, exactly and by Monte Carlo.

States are encoded as a 1-D float coordinate (the state index), an embedding ``z`` as a 1-D float
(the policy index). The successor measures are the closed form
``m^π_γ(·|s, a) = (1 − γ) P(·|s, a) (I − γ P_π)^{-1}``; the reference value is computed
independently on the augmented (state × mode) Markov chain of the switching policy.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.planning.switching import SwitchingGPIPlanner, monte_carlo, switching_preset, switching_q

from .standin_fb import StandInFB

S, A = 6, 3
GAMMA, BETA = 0.9, 0.6


def _mdp(seed=0):
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.full(S, 0.5), size=(S, A))  # P[s, a, s']
    r = rng.uniform(0, 1, S)
    pols = rng.integers(0, A, size=(3, S))  # three deterministic policies
    return p, r, pols


def _successor(p, pol, g):
    """``M[s, a, x] = m^π_g(x | s, a)``."""
    p_pi = p[np.arange(S), pol]  # (S, S)
    return (1 - g) * np.einsum("sax,xy->say", p, np.linalg.inv(np.eye(S) - g * p_pi))


def _switching_value_chain(p, r, pol1, pol2, gamma, beta):
    """``Q^sw(s, π1(s))`` from the augmented chain on (state, mode): mode 0 follows π1, mode 1 π2."""
    p1, p2 = p[np.arange(S), pol1], p[np.arange(S), pol2]
    aug = np.zeros((2 * S, 2 * S))
    aug[:S, :S], aug[:S, S:] = beta * p1, (1 - beta) * p1  # the switch coin is tossed on arrival
    aug[S:, S:] = p2
    r_aug = np.concatenate([r, r])
    v = np.linalg.solve(np.eye(2 * S) - gamma * aug, aug @ r_aug)  # value at (x, mode) before acting
    cont = beta * v[:S] + (1 - beta) * v[S:]  # on arriving at y: stay in mode 0 w.p. beta
    return p1 @ (r + gamma * cont)


def _exact_draw(measures):
    """Draw = every state with weight m(x | s, π_z(s)); ``measures[k]`` is policy k's ``M`` array."""
    def draw(x, z):
        s, k = x[:, 0].long().numpy(), z[:, 0].long().numpy()
        w = np.stack([measures[ki][si] for si, ki in zip(s, k)])  # (N, S) over x
        pts = torch.arange(S, dtype=torch.float64)[:, None, None].expand(S, len(s), 1)
        return pts, torch.as_tensor(w.T)
    return draw


def _exact_measures(p, pols, g):
    return [_successor(p, pol, g)[np.arange(S), pol] for pol in pols]  # m(·| s, π(s)): (S, S) each


def _inputs(pols):
    obs = torch.arange(S, dtype=torch.float64)[:, None]
    z = torch.arange(len(pols), dtype=torch.float64)[None, :, None].expand(S, len(pols), 1)
    return obs, z


def test_switching_value_is_exact_on_a_tabular_mdp():
    p, r, pols = _mdp()
    reward = lambda x: torch.as_tensor(r)[x[..., 0].long()]  # noqa: E731
    obs, z = _inputs(pols)
    q = switching_q(obs, z, z, _exact_draw(_exact_measures(p, pols, GAMMA * BETA)),
                    _exact_draw(_exact_measures(p, pols, GAMMA)), reward, GAMMA, BETA).numpy()
    assert q.shape == (S, 3, 3)
    for i, pol1 in enumerate(pols):
        for j, pol2 in enumerate(pols):
            ref = _switching_value_chain(p, r, pol1, pol2, GAMMA, BETA)
            np.testing.assert_allclose(q[:, i, j], ref, rtol=0, atol=1e-10)
        # the diagonal never switches: it is Q^{π}(s, π(s)) = (1 - γ)^{-1} E_{m_γ}[r]
        q_pi = _successor(p, pol1, GAMMA)[np.arange(S), pol1] @ r / (1 - GAMMA)
        np.testing.assert_allclose(q[:, i, i], q_pi, rtol=0, atol=1e-10)
    # the test has power: off-diagonal switching values are far from the first policy's own value
    assert np.abs(q[:, 0, 1] - q[:, 0, 0]).max() > 0.1


def test_beta_limits():
    """β = 1 is the first policy; β = 0 is one step of π1's first action then π2 for ever."""
    p, r, pols = _mdp(1)
    reward = lambda x: torch.as_tensor(r)[x[..., 0].long()]  # noqa: E731
    obs, z = _inputs(pols)
    gam = _exact_draw(_exact_measures(p, pols, GAMMA))
    q1 = switching_q(obs, z, z, gam, gam, reward, GAMMA, 1.0).numpy()
    for i, pol in enumerate(pols):
        ref = _successor(p, pol, GAMMA)[np.arange(S), pol] @ r / (1 - GAMMA)
        np.testing.assert_allclose(q1[:, i, 1], ref, atol=1e-10)
    one_step = [p[np.arange(S), pol] for pol in pols]  # m_0 = P(·|s, a)
    q0 = switching_q(obs, z, z, _exact_draw(one_step), gam, reward, GAMMA, 0.0).numpy()
    v2 = _successor(p, pols[2], GAMMA)[np.arange(S), pols[2]] @ r / (1 - GAMMA)
    np.testing.assert_allclose(q0[:, 0, 2], one_step[0] @ (r + GAMMA * v2), atol=1e-10)


def test_switching_value_by_monte_carlo():
    """Sampled successor measures: replicate estimates agree with the exact value within 5 standard errors."""
    p, r, pols = _mdp()
    reward = lambda x: torch.as_tensor(r)[x[..., 0].long()]  # noqa: E731
    obs, z = _inputs(pols)
    gen = torch.Generator().manual_seed(0)

    def sampler(measures):
        def sample(x, zz, n):
            s, k = x[:, 0].long().numpy(), zz[:, 0].long().numpy()
            probs = torch.as_tensor(np.stack([measures[ki][si] for si, ki in zip(s, k)]))
            return torch.multinomial(probs, n, replacement=True, generator=gen).T[..., None].double()
        return sample

    sw, gm = sampler(_exact_measures(p, pols, GAMMA * BETA)), sampler(_exact_measures(p, pols, GAMMA))
    reps = torch.stack([switching_q(obs, z, z, monte_carlo(sw, 400), monte_carlo(gm, 16), reward, GAMMA, BETA)
                        for _ in range(20)]).numpy()
    exact = np.stack([[_switching_value_chain(p, r, a, b, GAMMA, BETA) for b in pols] for a in pols])
    exact = exact.transpose(2, 0, 1)  # (S, K1, K2)
    se = reps.std(0, ddof=1) / np.sqrt(len(reps))
    assert np.all(se > 0)
    assert np.abs(reps.mean(0) - exact).max() < 0.05  # absolute: values are O(5)
    assert np.all(np.abs(reps.mean(0) - exact) < 5 * se)


def test_switching_q_checks_its_inputs():
    obs, z = torch.zeros(2, 1), torch.zeros(2, 3, 1)
    draw = monte_carlo(lambda x, zz, n: x[None].expand(n, -1, -1), 2)
    with pytest.raises(TdflowError, match="beta"):
        switching_q(obs, z, z, draw, draw, lambda x: x[..., 0], 0.9, 1.5)
    with pytest.raises(TdflowError, match="batch"):
        switching_q(obs, z, torch.zeros(3, 3, 1), draw, draw, lambda x: x[..., 0], 0.9, 0.5)
    with pytest.raises(TdflowError, match="gamma"):
        switching_q(obs, z, z, draw, draw, lambda x: x[..., 0], 1.0, 0.5)


class _ShiftGHM:
    """Deterministic policy-conditioned 'GHM': every sample is ``obs + scale * z[:, :4]``."""

    def __init__(self, gamma, z_dim, scale):
        self.gamma, self.state_dim, self.action_dim, self.scale = gamma, 4, 2, scale
        self.meta = {"z_dim": z_dim, "domain": "maze"}
        self.calls = 0

    def sample(self, obs, action, n, z=None, generator=None, num_steps=None, chunk=65_536, noise=None):
        self.calls += 1
        x = torch.as_tensor(obs, dtype=torch.float32) + self.scale * z[:, :4]
        return x[None].expand(n, -1, -1).clone()


def test_switching_planner_scores_all_pairs_and_acts_with_z1():
    fb = StandInFB(z_dim=8)
    w_r = fb.sample_z_uniform(1, torch.Generator().manual_seed(3))[0]
    cfg = switching_preset("tiny", num_candidates=5, num_outer=3, num_inner=2, candidates="random")
    g_sw, g_g = _ShiftGHM(0.95, 8, 0.1), _ShiftGHM(0.99, 8, 0.3)
    reward = lambda x: x[..., 0]  # noqa: E731
    planner = SwitchingGPIPlanner(g_g, g_sw, fb, "maze-loop", w_r, cfg, seed=2, reward=reward)
    assert planner.beta == pytest.approx(0.95 / 0.99)
    obs = torch.tensor([[0.1, 0.2, 0.0, 0.0], [-0.2, 0.1, 0.1, 0.0]])
    a = planner(obs)
    z = planner.last_candidates  # (E, K, dz)
    # by hand: X = s + 0.1 z1 (deterministic), V^{z2}(X) = (X_0 + 0.3 z2_0) / (1 - γ)
    x0 = obs[:, None, 0] + 0.1 * z[:, :, 0]  # (E, K)
    v = (x0[:, :, None] + 0.3 * z[:, None, :, 0]) / (1 - 0.99)
    q = (x0[:, :, None] + (1 - planner.beta) * 0.99 * v) / (1 - 0.95)
    best = q.amax(2).argmax(1)
    torch.testing.assert_close(planner.last_values, q.amax(2), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(a, fb.act(obs, z[torch.arange(2), best]))
    assert (g_sw.calls, g_g.calls) == (1, 1)  # one batched call per GHM and planning step
    assert planner.pairs[0].shape == (2, 2) and np.array_equal(planner.pairs[0][:, 0], best.numpy())


def test_switching_planner_rejects_bad_discounts():
    fb = StandInFB(z_dim=8)
    w_r = torch.ones(8)
    with pytest.raises(TdflowError, match="below"):
        SwitchingGPIPlanner(_ShiftGHM(0.95, 8, 0.1), _ShiftGHM(0.99, 8, 0.1), fb, "maze-loop", w_r,
                            switching_preset("tiny"))
    with pytest.raises(TdflowError, match="z of width"):
        SwitchingGPIPlanner(_ShiftGHM(0.99, 8, 0.1), _ShiftGHM(0.95, 6, 0.1), fb, "maze-loop", w_r,
                            switching_preset("tiny"))
