"""Slow: TD3+BC learns a maze reach task from simulator data well beyond a random policy."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.mark.slow
def test_td3_beats_random_on_reach_top_left(rollouts) -> None:
    from tdflow.policies import OfflineArrays, RandomPolicy, evaluate_return, preset, train_policy

    d = rollouts("maze-reach_top_left", episodes=30, seed=1)
    data = OfflineArrays.from_arrays(d["obs"], d["action"], d["reward"], d["next_obs"])
    pol, _ = train_policy(data, "maze-reach_top_left", preset("cpu", steps=8000), seed=0, progress=False)
    td3 = evaluate_return(pol, "maze-reach_top_left", episodes=10, seed=2000)
    rnd = evaluate_return(RandomPolicy(2, seed=0), "maze-reach_top_left", episodes=10, seed=2000)
    # the goal room is the start room: a good policy sits on the goal (reward ~1 per step)
    assert td3.mean() > rnd.mean() + 200.0
    assert np.isfinite(td3).all()
