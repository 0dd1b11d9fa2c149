"""Batched rewards on GHM states against the simulator's own rewards (real MuJoCo rollouts)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdflow.envs import reward_fn, task_names
from tdflow.envs.cli import check_task, rollout
from tdflow.envs.registry import ghm_state
from tdflow.errors import TdflowError


@pytest.mark.parametrize("name", task_names())
def test_batched_reward_matches_simulator(name):
    res = check_task(name, steps=150, episode_steps=50, seed=1)
    if name.startswith("maze-"):
        assert res["gap32"] <= 1e-5
    else:
        assert res["gap32"] <= 1e-5  # float32 observation rounding only
    assert res["gap64"] <= 1e-9  # float64 observations: the reconstruction is exact up to round-off


def test_maze_check_visits_rewarding_states():
    # The check is only meaningful if the rewards are not all 0 on the visited states.
    for name in ("maze-loop", "maze-square", "maze-reach_bottom_right", "maze-reach_bottom_left_long"):
        data = rollout(name, steps=600, episode_steps=50, seed=0)
        assert np.abs(data["reward"]).max() > 0.05, name


@pytest.mark.parametrize("name", ["walker-spin", "cheetah-flip", "quadruped-jump"])
def test_dmc_reward_accepts_torch_and_leading_dims(name):
    data = rollout(name, steps=12, episode_steps=12, seed=2)
    s = ghm_state(name.split("-")[0], data["obs"], data["physics"])
    f = reward_fn(name)
    ref = f(s)
    out = f(torch.tensor(s, dtype=torch.float32).reshape(3, 4, -1))
    assert isinstance(out, torch.Tensor) and out.shape == (3, 4) and out.dtype == torch.float32
    np.testing.assert_allclose(out.reshape(-1).numpy(), ref, atol=1e-5)
    with pytest.raises(TdflowError):
        f(s[:, :-1])


def test_cheetah_v_is_the_com_velocity_not_qvel0():
    data = rollout("cheetah-walk", steps=100, episode_steps=100, seed=0)
    s = ghm_state("cheetah", data["obs64"], None)
    r = reward_fn("cheetah-walk")(s)
    np.testing.assert_allclose(r, data["reward"], atol=1e-12)
    assert np.abs(np.clip(s[:, 8] / 2, 0, 1) - data["reward"]).max() > 1e-3


def test_variants_rejected_outside_the_maze():
    with pytest.raises(TdflowError):
        reward_fn("walker-run", variant="exorl")
    with pytest.raises(TdflowError):
        reward_fn("walker-sprint")


# Closed forms of spec §4–6, evaluated on the simulator's own quantities after each step: an independent
# check of the custom tasks' rewards (the suite tasks are dm_control's own code).
CLOSED_FORMS = {
    "walker-spin": lambda p: np.clip(p.named.data.subtree_angmom["torso"][1] / 10, 0, 1),
    "walker-flip": lambda p: (3 * _standing(p.torso_height()) + (1 + p.torso_upright()) / 2) / 4
    * (5 * np.clip(p.named.data.subtree_angmom["torso"][1] / 5, 0, 1) + 1) / 6,
    "cheetah-run_backward": lambda p: np.clip(-p.speed() / 10, 0, 1),
    "cheetah-walk": lambda p: np.clip(p.speed() / 2, 0, 1),
    "cheetah-walk_backward": lambda p: np.clip(-p.speed() / 2, 0, 1),
    "cheetah-flip": lambda p: np.clip(p.named.data.subtree_angmom["torso"][1] / 5, 0, 1),
    "cheetah-flip_backward": lambda p: np.clip(-p.named.data.subtree_angmom["torso"][1] / 5, 0, 1),
    "quadruped-stand": lambda p: (1 + p.torso_upright()) / 2,
    "quadruped-jump": lambda p: (1 + p.torso_upright()) / 2
    * np.clip(0.5 + 0.5 * p.named.data.subtree_com["torso"][2], 0, 1),
}


def _standing(h):
    return 1.0 if h >= 1.2 else 0.1 ** (((1.2 - h) / 0.6) ** 2)


@pytest.mark.parametrize("name", sorted(CLOSED_FORMS))
def test_custom_task_rewards_are_the_spec_closed_forms(name):
    from tdflow.envs import make

    env = make(name, seed=4)
    rng = np.random.default_rng(4)
    env.reset()
    rewards, expected = [], []
    for _ in range(150):
        _, r, _ = env.step(rng.uniform(-1, 1, env.spec.action_dim))
        rewards.append(r)
        expected.append(float(CLOSED_FORMS[name](env.physics)))
    np.testing.assert_allclose(rewards, expected, rtol=0, atol=1e-12)
    assert np.ptp(rewards) > 0.01  # the rollout exercises the reward, not one constant value
