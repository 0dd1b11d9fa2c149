"""tdflow.policies: the frozen deterministic evaluation policies (offline TD3(+BC)) and baselines.

Public API::

    policy = load_policy("policies/maze-loop_s0.safetensors", task="maze-loop")
    action = policy(obs)                 # (N, obs_dim) numpy or torch -> (N, action_dim), same kind
    returns = evaluate_return(policy, "maze-loop", episodes=10, seed=0)
    RandomPolicy(action_dim, seed), ZeroPolicy(action_dim)
    ScriptedMazePolicy("maze-loop")      # the scripted controller of a maze task (the yardstick of TD3)
    TD3Config, PRESETS, preset("cpu"), train_td3(OfflineArrays...), train_policy(...), load_offline(...)
"""

from __future__ import annotations

from tdflow.policies.base import Policy, PolicyLike, RandomPolicy, ZeroPolicy
from tdflow.policies.evaluate import evaluate_return, format_returns
from tdflow.policies.io import TD3Policy, load_policy
from tdflow.policies.scripted import ScriptedMazePolicy
from tdflow.policies.td3 import PRESETS, TD3, OfflineArrays, TD3Config, preset, train_td3
from tdflow.policies.train import load_offline, train_policy

__all__ = [
    "PRESETS", "TD3", "OfflineArrays", "Policy", "PolicyLike", "RandomPolicy", "ScriptedMazePolicy", "TD3Config",
    "TD3Policy", "ZeroPolicy", "evaluate_return", "format_returns", "load_offline", "load_policy", "preset",
    "train_policy", "train_td3",
]
