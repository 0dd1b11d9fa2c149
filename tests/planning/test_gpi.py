"""GHM-GPI (eq. 15), its candidates and the FB / FB-GPI baselines, on stand-ins and a tiny real GHM."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import tdflow
from tdflow.errors import TdflowError
from tdflow.planning.baselines import FBGPIPlanner, FBZeroShot, fb_values
from tdflow.planning.candidates import CANDIDATE_KINDS, draw_candidates, project_w_r
from tdflow.planning.gpi import GPIConfig, GPIPlanner, ghm_values, gpi_preset

from .standin_fb import StandInFB

Z = 8


class ShiftGHM:
    """Deterministic policy-conditioned 'GHM': samples ``obs + scale * z[:, :4]`` (plus optional noise)."""

    def __init__(self, gamma=0.99, z_dim=Z, scale=0.1, noise=0.0, domain="maze"):
        self.gamma, self.state_dim, self.action_dim, self.scale, self.noise = gamma, 4, 2, scale, noise
        self.meta = {"z_dim": z_dim, "domain": domain}
        self.calls, self.rows = 0, []

        self.method = self  # the noise width, as GHM.method.noise_dim gives it

    def noise_dim(self, state_dim):
        return state_dim

    def sample(self, obs, action, n, z=None, generator=None, num_steps=None, chunk=65_536, noise=None):
        self.calls += 1
        self.rows.append(obs.shape[0] * n)
        x = torch.as_tensor(obs, dtype=torch.float32) + self.scale * z[:, :4]
        x = x[None].expand(n, -1, -1).clone()
        if self.noise:
            x = x + self.noise * (torch.randn(x.shape, generator=generator) if noise is None else noise)
        return x


def reward_x0(x):
    return x[..., 0]


def _fb_and_w(seed=0):
    fb = StandInFB(z_dim=Z, seed=seed)
    return fb, fb.sample_z_uniform(1, torch.Generator().manual_seed(seed + 100))[0] * 0.3  # off the sphere


OBS = torch.tensor([[0.1, 0.2, 0.0, 0.0], [-0.2, 0.1, 0.1, 0.0], [0.0, -0.25, 0.0, 0.2]])


# ---------------------------------------------------------------------------------------------- candidates


@pytest.mark.parametrize("kind", CANDIDATE_KINDS)
def test_candidates_on_sphere_with_w_r_first(kind):
    fb, w = _fb_and_w()
    w_r = project_w_r(fb, w)
    pool = torch.rand(50, 4) * 0.6 - 0.3
    z = draw_candidates(kind, fb, w_r, 64, torch.Generator().manual_seed(1), pool)
    assert z.shape == (64, Z)
    torch.testing.assert_close(z.norm(dim=1), torch.full((64,), math.sqrt(Z)))
    torch.testing.assert_close(z[0], w_r)
    assert torch.allclose(w_r / w_r.norm(), w / w.norm(), atol=1e-6)  # projection keeps the direction
    assert not torch.allclose(z[1], z[2])


def test_local_candidates_sit_near_w_r():
    fb = StandInFB(z_dim=100)
    w_r = project_w_r(fb, fb.sample_z_uniform(1, torch.Generator().manual_seed(0))[0])
    z = draw_candidates("local", fb, w_r, 400, torch.Generator().manual_seed(2), local_scale=1.0)
    cos = (z[1:] @ w_r) / 100.0
    # sigma = 1: E||noise||^2 = d/3, so cos ~ 1/sqrt(1 + 1/3) = 0.866 whatever d
    assert abs(float(cos.mean()) - 1 / math.sqrt(4 / 3)) < 0.01
    far = draw_candidates("random", fb, w_r, 400, torch.Generator().manual_seed(2))
    assert float((far[1:] @ w_r / 100).abs().mean()) < 0.2
    small = draw_candidates("local", fb, w_r, 50, torch.Generator().manual_seed(2), local_scale=0.05)
    assert float((small[1:] @ w_r / 100).min()) > 0.99


def test_train_candidates_use_the_obs_pool():
    fb, w = _fb_and_w()
    pool = torch.rand(5, 4) * 0.6 - 0.3
    z = draw_candidates("train", fb, project_w_r(fb, w), 200, torch.Generator().manual_seed(0), pool)
    goals = fb.backward_rep(pool)
    # exact difference, not cdist (its matmul form loses ~1e-3 to cancellation on equal vectors)
    is_goal = (z[1:, None] - goals[None]).abs().amax(-1).amin(1) < 1e-5
    assert 0.3 < float(is_goal.float().mean()) < 0.7  # the stand-in's prior is half goals B(s)


def test_candidate_errors():
    fb, w = _fb_and_w()
    with pytest.raises(TdflowError, match="unknown candidate distribution"):
        draw_candidates("gauss", fb, project_w_r(fb, w), 4, torch.Generator())
    with pytest.raises(TdflowError, match="w_r must have shape"):
        project_w_r(fb, torch.ones(Z + 1))
    with pytest.raises(TdflowError, match="non-zero"):
        project_w_r(fb, torch.zeros(Z))
    with pytest.raises(TdflowError, match="unknown field"):
        gpi_preset("cpu", candidate="random")
    with pytest.raises(TdflowError, match="unknown planner preset"):
        gpi_preset("huge")
    with pytest.raises(TdflowError, match="num_samples"):
        GPIConfig(num_samples=0)
    with pytest.raises(TdflowError, match="candidate distribution"):
        GPIConfig(candidates="uniform")


# ---------------------------------------------------------------------------------------------- GPI


def test_ghm_values_formula_and_one_batched_call():
    fb, _ = _fb_and_w()
    ghm = ShiftGHM()
    z = fb.sample_z_uniform(3 * 5, torch.Generator().manual_seed(0)).view(3, 5, Z)
    v = ghm_values(ghm, fb.act, reward_x0, OBS, z, num_samples=7)
    torch.testing.assert_close(v, (OBS[:, None, 0] + 0.1 * z[..., 0]) / (1 - 0.99))
    assert ghm.calls == 1 and ghm.rows == [3 * 5 * 7]
    ghm2 = ShiftGHM()
    v2 = ghm_values(ghm2, fb.act, reward_x0, OBS, z, num_samples=7, chunk=30)  # 4 conditions per call
    torch.testing.assert_close(v2, v)
    assert ghm2.calls == 4 and max(ghm2.rows) <= 30


def test_common_noise_shares_the_samples_noise_across_a_states_candidates():
    fb, _ = _fb_and_w()
    z = fb.sample_z_uniform(3 * 5, torch.Generator().manual_seed(0)).view(3, 5, Z)
    exact = (OBS[:, None, 0] + 0.1 * z[..., 0]) / (1 - 0.99)

    def values(common, chunk=65_536, seed=1):
        return ghm_values(ShiftGHM(noise=1.0), fb.act, reward_x0, OBS, z, 6, torch.Generator().manual_seed(seed),
                          chunk, common_noise=common)

    # With common noise every candidate of a state is off by the same amount, so the ranking is exact.
    offset = values(True) - exact
    torch.testing.assert_close(offset, offset[:, :1].expand(3, 5))
    assert offset.abs().min() > 0  # still noisy values, only the noise is shared
    assert torch.equal(values(True).argsort(1), exact.argsort(1))
    torch.testing.assert_close(values(True, chunk=12), values(True))  # chunking keeps the noise rows aligned
    off = values(False) - exact
    assert not torch.allclose(off, off[:, :1].expand(3, 5))
    # Averaged over draws the values are the same estimator (unbiased either way).
    many = torch.stack([values(True, seed=s) - exact for s in range(300)]).mean(0)
    assert many.abs().max() < 4 * 1.0 / math.sqrt(6 * 300) / (1 - 0.99)


def test_gpi_picks_the_argmax_candidate():
    fb, w = _fb_and_w()
    cfg = gpi_preset("tiny", num_candidates=16, num_samples=3, candidates="random")
    planner = GPIPlanner(ShiftGHM(), fb, "maze-loop", w, cfg, seed=0, reward=reward_x0)
    a = planner(OBS.numpy())  # numpy in, numpy out
    assert isinstance(a, np.ndarray) and a.shape == (3, 2)
    z = planner.last_candidates
    best = z[..., 0].argmax(1)  # value = (s_0 + 0.1 z_0) / (1 - γ): the largest z_0 wins
    assert np.array_equal(planner.choices[0], best.numpy())
    np.testing.assert_allclose(a, fb.act(OBS, z[torch.arange(3), best]).numpy(), atol=1e-6)
    assert planner.latency_summary()["planning_steps"] == 1


def test_w_r_wins_when_it_is_the_best():
    fb, w = _fb_and_w()
    w_r = project_w_r(fb, w)
    ghm = ShiftGHM(scale=0.0)  # every candidate gets the same value ...
    planner = GPIPlanner(ghm, fb, "maze-loop", w, gpi_preset("tiny", num_candidates=8), reward=reward_x0)
    planner(OBS)
    assert np.all(planner.choices[0] == 0)  # ... and ties go to the first, w_r
    torch.testing.assert_close(planner.z_star, w_r.expand(3, Z))


def test_batched_episodes_equal_one_by_one():
    """Episode e of a planner seeded s is episode 0 of a planner seeded s + e (deterministic GHM)."""
    fb, w = _fb_and_w()
    cfg = gpi_preset("tiny", num_candidates=6, num_samples=2, candidates="train", replan_every=2)
    pool = torch.rand(30, 4) * 0.6 - 0.3
    obs_seq = [OBS + 0.01 * k for k in range(5)]
    batched = GPIPlanner(ShiftGHM(), fb, "maze-loop", w, cfg, seed=4, obs_pool=pool, reward=reward_x0)
    acts = torch.stack([batched(o) for o in obs_seq])
    for e in range(3):
        single = GPIPlanner(ShiftGHM(), fb, "maze-loop", w, cfg, seed=4 + e, obs_pool=pool, reward=reward_x0)
        acts_e = torch.stack([single(o[e:e + 1]) for o in obs_seq])
        torch.testing.assert_close(acts_e[:, 0], acts[:, e])


def test_redraw_every_planning_step_or_once_per_episode():
    fb, w = _fb_and_w()
    for redraw in (True, False):
        cfg = gpi_preset("tiny", num_candidates=5, candidates="random", redraw=redraw)
        planner = GPIPlanner(ShiftGHM(), fb, "maze-loop", w, cfg, reward=reward_x0)
        planner(OBS)
        z0 = planner.last_candidates.clone()
        planner(OBS)
        z1 = planner.last_candidates.clone()
        torch.testing.assert_close(z0[:, 0], z1[:, 0])  # w_r stays
        assert torch.equal(z0, z1) is (not redraw)
        planner.reset()  # a new set of episodes starts from the same streams
        planner(OBS)
        torch.testing.assert_close(planner.last_candidates, z0)


def test_replan_every_k_holds_z_star():
    fb, w = _fb_and_w()
    cfg = gpi_preset("tiny", num_candidates=8, num_samples=2, candidates="random", replan_every=3)
    ghm = ShiftGHM()
    planner = GPIPlanner(ghm, fb, "maze-loop", w, cfg, reward=reward_x0)
    z_stars = []
    for k in range(7):
        planner(OBS + 0.01 * k)
        z_stars.append(planner.z_star.clone())
    assert ghm.calls == 3 and len(planner.latency) == 3  # steps 0, 3, 6
    assert torch.equal(z_stars[0], z_stars[2]) and not torch.equal(z_stars[2], z_stars[3])
    with pytest.raises(TdflowError, match="lockstep"):
        planner(OBS[:2])


def test_noisy_gpi_is_seeded():
    fb, w = _fb_and_w()
    cfg = gpi_preset("tiny", num_candidates=8, num_samples=2, candidates="local")
    def run(seed):
        return GPIPlanner(ShiftGHM(noise=1.0), fb, "maze-loop", w, cfg, seed=seed, reward=reward_x0)(OBS)

    torch.testing.assert_close(run(1), run(1))
    assert not torch.equal(run(1), run(2))


# ---------------------------------------------------------------------------------------------- baselines


def test_fb_gpi_scores_with_fb_q_value():
    fb, w = _fb_and_w()
    cfg = gpi_preset("tiny", num_candidates=10, candidates="random")
    planner = FBGPIPlanner(fb, "maze-loop", w, cfg, seed=3)
    a = planner(OBS)
    z, w_r = planner.last_candidates, project_w_r(fb, w)
    def one(e, k):  # one candidate in one state, unbatched
        s, zk = OBS[e:e + 1], z[e, k:k + 1]
        return fb.q_value(s, fb.act(s, zk), zk, w_r[None])[0]

    ref = torch.stack([torch.stack([one(e, k) for k in range(10)]) for e in range(3)])
    torch.testing.assert_close(planner.last_values, ref)
    torch.testing.assert_close(fb_values(fb, OBS, z, w_r), ref)
    best = ref.argmax(1)
    torch.testing.assert_close(a, fb.act(OBS, z[torch.arange(3), best]))
    # same seed, same candidates as the GHM planner
    ghm_planner = GPIPlanner(ShiftGHM(), fb, "maze-loop", w, cfg, seed=3, reward=reward_x0)
    ghm_planner(OBS)
    torch.testing.assert_close(ghm_planner.last_candidates, z)


def test_fb_zero_shot_follows_w_r():
    fb, w = _fb_and_w()
    pol = FBZeroShot(fb, "maze-loop", w)
    torch.testing.assert_close(pol(OBS), fb.act(OBS, project_w_r(fb, w).expand(3, Z)))
    torch.testing.assert_close(pol(OBS), fb.policy(w)(OBS))


# ---------------------------------------------------------------------------------------------- bad input


def test_incompatible_models_are_refused():
    fb, w = _fb_and_w()
    cfg = gpi_preset("tiny")
    with pytest.raises(TdflowError, match="quadruped"):
        GPIPlanner(ShiftGHM(), fb, "quadruped-run", w, cfg)
    with pytest.raises(TdflowError, match="domain 'maze'"):
        GPIPlanner(ShiftGHM(), fb, "walker-run", w, cfg)
    with pytest.raises(TdflowError, match="trained on domain"):
        GPIPlanner(ShiftGHM(domain="walker"), fb, "maze-loop", w, cfg)
    with pytest.raises(TdflowError, match="z of width"):
        GPIPlanner(ShiftGHM(z_dim=Z + 1), fb, "maze-loop", w, cfg)
    with pytest.raises(TdflowError, match="not policy-conditioned"):
        GPIPlanner(ShiftGHM(z_dim=0), fb, "maze-loop", w, cfg)
    with pytest.raises(TdflowError, match="obs/action dims"):
        GPIPlanner(ShiftGHM(), StandInFB(obs_dim=5, z_dim=Z), "maze-loop", torch.ones(Z), cfg)
    planner = GPIPlanner(ShiftGHM(), fb, "maze-loop", w, cfg)
    with pytest.raises(TdflowError, match="maximises the reward of 'maze-loop'"):
        planner.check_compatible(task="maze-square", obs_dim=4, action_dim=2)
    with pytest.raises(TdflowError, match="GPIConfig"):
        GPIPlanner(ShiftGHM(), fb, "maze-loop", w, "cpu")


# ---------------------------------------------------------------------------------------------- real GHM


def _maze_transitions(n=400, seed=0):
    env, rng = tdflow.envs.make("maze-loop", seed=seed), np.random.default_rng(seed)
    obs, act, nxt = [], [], []
    o = env.reset()
    for _ in range(n):
        a = rng.uniform(-1, 1, 2)
        o2, _, last = env.step(a)
        obs.append(o), act.append(a), nxt.append(o2)
        o = env.reset() if last else o2
    f = lambda x: torch.as_tensor(np.array(x), dtype=torch.float32)  # noqa: E731
    return tdflow.Transitions(obs=f(obs), action=f(act), next_obs=f(nxt))


def test_end_to_end_tiny_ghm_in_the_simulator():
    """A real policy-conditioned GHM (a few training steps) plans a few maze steps for 2 episodes."""
    import tdflow.envs

    fb = StandInFB(z_dim=Z)
    data = _maze_transitions()
    reward = torch.as_tensor(tdflow.envs.reward_fn("maze-reach_top_left")(data.next_obs.numpy()))
    ghm = tdflow.train(data, fb.act, method="td2-cfm", gamma=0.99, steps=5, preset="tiny", progress=False,
                       device="cpu", z_sampler=lambda n, g: fb.sample_z(n, g, data.next_obs))
    w_r = fb.infer_z(data.next_obs, reward)
    cfg = gpi_preset("tiny", num_candidates=6, num_samples=4, candidates="train")
    planner = GPIPlanner(ghm, fb, "maze-reach_top_left", w_r, cfg, seed=0, obs_pool=data.next_obs)
    envs = [tdflow.envs.make("maze-reach_top_left", seed=i) for i in range(2)]
    planner.check_compatible(task="maze-reach_top_left", obs_dim=4, action_dim=2)
    obs = np.stack([e.reset() for e in envs])
    for _ in range(4):
        a = planner(obs)
        assert a.shape == (2, 2) and np.all(np.abs(a) <= 1)
        obs = np.stack([e.step(ai)[0] for e, ai in zip(envs, a)])
    lat = planner.latency_summary()
    assert lat["planning_steps"] == 4 and lat["cpu_mean_s"] > 0
    assert torch.isfinite(planner.last_values).all() and planner.last_values.shape == (2, 6)


def test_real_fb_interface_end_to_end():
    """The planners on a real (tiny, briefly trained) tdflow.fb model instead of the stand-in."""
    import tdflow.envs
    from tdflow.fb import train_fb
    from tdflow.planning.switching import SwitchingGPIPlanner, switching_preset

    data = _maze_transitions(300, seed=1)
    fb = train_fb(data, "maze", preset="tiny", steps=20, progress=False)
    reward = torch.as_tensor(tdflow.envs.reward_fn("maze-reach_top_left")(data.next_obs.numpy()))
    w_r = fb.infer_z(data.next_obs, reward)
    kw = dict(gamma=0.99, steps=3, preset="tiny", progress=False, device="cpu",
              z_sampler=lambda n, g: fb.sample_z(n, g, data.next_obs))
    g99 = tdflow.train(data, fb.act, method="td2-cfm", **kw)
    g95 = tdflow.train(data, fb.act, method="td2-cfm", **{**kw, "gamma": 0.95})
    task, pool = "maze-reach_top_left", data.next_obs
    planners = [GPIPlanner(g99, fb, task, w_r, gpi_preset("tiny", candidates="train"), obs_pool=pool),
                FBGPIPlanner(fb, task, w_r, gpi_preset("tiny", candidates="local"), obs_pool=pool),
                SwitchingGPIPlanner(g99, g95, fb, task, w_r, switching_preset("tiny"), obs_pool=pool),
                FBZeroShot(fb, task, w_r)]
    obs = np.stack([tdflow.envs.make(task, seed=i).reset() for i in range(2)])
    for p in planners:
        a = p(obs)
        assert a.shape == (2, 2) and np.isfinite(a).all()
    with pytest.raises(TdflowError):  # the maze prior needs the goal pool
        GPIPlanner(g99, fb, task, w_r, gpi_preset("tiny", candidates="train"))
