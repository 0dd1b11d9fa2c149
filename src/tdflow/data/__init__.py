"""tdflow.data: offline datasets (ExORL / URLB episodes, flat .npz / .parquet, Minari) and reward-free collectors.

Public API::

    data = load_any("my_data.parquet")                 # tdflow.Transitions, whatever the format
    read_data(path)                                    # LoadedData: transitions, format, reward, terminal, domain
    ds = load("datasets/maze/rnd", task="maze-loop")   # OfflineDataset of ExORL / URLB episodes, memory-mapped
    ds.obs, ds.action, ds.next_obs, ds.state, ds.next_state, ds.reward, ds.transitions(), ds.sample(B, rng)
    read_episode(path), write_episode(folder, index, episode), make_episode(...)
    collect(CollectConfig("maze", "rnd", 200_000, Path("out")))
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "load": ("tdflow.data.dataset", "load"),
    "OfflineDataset": ("tdflow.data.dataset", "OfflineDataset"),
    "Batch": ("tdflow.data.dataset", "Batch"),
    "Episode": ("tdflow.data.exorl", "Episode"),
    "read_episode": ("tdflow.data.exorl", "read_episode"),
    "write_episode": ("tdflow.data.exorl", "write_episode"),
    "make_episode": ("tdflow.data.exorl", "make_episode"),
    "episode_name": ("tdflow.data.exorl", "episode_name"),
    "load_any": ("tdflow.data.formats", "load_any"),
    "read_data": ("tdflow.data.formats", "read_data"),
    "detect_format": ("tdflow.data.formats", "detect_format"),
    "LoadedData": ("tdflow.data.loaded", "LoadedData"),
    "save_npz": ("tdflow.data.formats", "save_npz"),
    "save_parquet": ("tdflow.data.formats", "save_parquet"),
    "collect": ("tdflow.data.collect", "collect"),
    "CollectConfig": ("tdflow.data.collect", "CollectConfig"),
    "room_coverage": ("tdflow.data.coverage", "room_coverage"),
}

__all__ = list(_LAZY)


def __getattr__(name: str) -> Any:
    # Lazy, so that reading episode files does not import torch or dm_control.
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'tdflow.data' has no attribute {name!r}")
