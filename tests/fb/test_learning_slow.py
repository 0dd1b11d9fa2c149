"""Slow: FB's zero-shot policy pi_{w_r} beats a random policy on a maze task, from simulator data only."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.mark.slow
def test_fb_zero_shot_beats_random_on_a_maze_task(walk) -> None:
    """The DMC domains' cpu sizes (about 10 CPU-minutes; the maze's own cpu preset is ~4x that) on 100 sticky
    random-walk episodes; w_r from the data's rewards."""
    from tdflow.envs import reward_fn
    from tdflow.fb import get_fb_preset, train_fb
    from tdflow.policies import RandomPolicy, evaluate_return

    data = walk(episodes=100, seed=1)
    small = {k: v for k, v in get_fb_preset("walker", "cpu").to_dict().items()
             if k in ("steps", "batch_size", "forward_hidden", "forward_feature", "actor_hidden", "actor_feature")}
    fb = train_fb(data, "maze", preset="cpu", seed=0, progress=False, **small)
    gaps = {}
    for task in ("maze-reach_top_left", "maze-loop"):
        r = np.asarray(reward_fn(task)(data.next_obs.double().numpy()), np.float32)  # ctrl = 0, as ExORL
        w = fb.infer_z(data.next_obs, r)
        fb_ret = evaluate_return(fb.policy(w), task, episodes=5, seed=2000)
        rnd = evaluate_return(RandomPolicy(2, seed=0), task, episodes=5, seed=2000)
        gaps[task] = float(fb_ret.mean() - rnd.mean())
    assert max(gaps.values()) > 100.0, f"FB pi_w_r - random returns: {gaps}"
