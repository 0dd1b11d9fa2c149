"""ExORL format: file names, write/read round trip, and the loader's (s, a, s') alignment."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import tdflow
from tdflow.data import exorl, load
from tdflow.errors import TdflowError


def test_episode_name_round_trip() -> None:
    assert exorl.episode_name(42, 1000) == "episode_000042_1000.npz"
    assert exorl.parse_episode_name("/x/episode_000042_1000.npz") == (42, 1000)
    assert exorl.parse_episode_name("episode_1234567_5.npz") == (1234567, 5)
    for bad in ("episode_42_1000.npz", "episode_000042.npz", "ep_000001_10.npz", "episode_000001_10.npy"):
        with pytest.raises(TdflowError, match="not an ExORL episode name"):
            exorl.parse_episode_name(bad)


def test_collector_files_follow_exorl(maze_dir: Path) -> None:
    files = exorl.list_episodes(maze_dir / "buffer")
    assert [f.name for f in files] == ["episode_000000_60.npz", "episode_000001_60.npz",
                                       "episode_000002_60.npz", "episode_000003_30.npz"]
    with np.load(files[0]) as z:
        assert sorted(z.files) == sorted(exorl.KEYS)
        assert z["observation"].dtype == np.float32 and z["observation"].shape == (61, 4)
        assert z["action"].dtype == np.float32 and z["action"].shape == (61, 2)
        assert z["reward"].dtype == np.float32 and z["reward"].shape == (61, 1)
        assert z["discount"].dtype == np.float32 and z["discount"].shape == (61, 1)
        assert z["physics"].dtype == np.float64 and z["physics"].shape == (61, 4)
        # Row 0 is the reset step: zero action, reward 0, discount 1.
        assert np.all(z["action"][0] == 0) and z["reward"][0, 0] == 0 and z["discount"][0, 0] == 1
        assert np.all(z["discount"] == 1)  # time-outs only, no termination
        # The maze physics state is (x, y, vx, vy), i.e. the observation in float64.
        np.testing.assert_allclose(z["physics"], z["observation"], rtol=1e-6, atol=1e-7)
        # Start in the top-left room (worlds.md §3.1).
        x, y = z["observation"][0, :2]
        assert -0.29 <= x <= -0.15 and 0.15 <= y <= 0.29


def test_write_read_identical(maze_dir: Path, tmp_path: Path) -> None:
    src = exorl.list_episodes(maze_dir / "buffer")[1]
    ep = exorl.read_episode(src)
    path = exorl.write_episode(tmp_path, 7, ep)
    assert path.name == "episode_000007_60.npz"
    back = exorl.read_episode(path)
    for k in exorl.KEYS:
        a, b = getattr(ep, k), getattr(back, k)
        assert a.dtype == b.dtype and np.array_equal(a, b), k


def test_loader_alignment(maze_dir: Path) -> None:
    ds = load(maze_dir / "buffer")
    files = exorl.list_episodes(maze_dir / "buffer")
    assert len(ds) == 210 and ds.num_episodes == 4 and ds.domain == "maze"
    lo = 0
    for f in files:
        ep = exorl.read_episode(f)
        index, length = exorl.parse_episode_name(f)
        sl = slice(lo, lo + length)
        # transition k = (observation[k-1], action[k], reward[k], observation[k])
        np.testing.assert_array_equal(ds.obs[sl], ep.observation[:-1])
        np.testing.assert_array_equal(ds.action[sl], ep.action[1:])
        np.testing.assert_array_equal(ds.next_obs[sl], ep.observation[1:])
        np.testing.assert_array_equal(ds.reward[sl], ep.reward[1:, 0])
        np.testing.assert_array_equal(ds.physics[sl], ep.physics[:-1])
        np.testing.assert_array_equal(ds.next_physics[sl], ep.physics[1:])
        assert np.all(ds.episode[sl] == index)
        np.testing.assert_array_equal(ds.step[sl], np.arange(1, length + 1))
        lo += length
    # No cross-episode transition: s' of t equals s of t+1 exactly when both are in one episode.
    same_ep = ds.episode[1:] == ds.episode[:-1]
    chained = np.all(ds.next_obs[:-1] == ds.obs[1:], axis=1)
    assert np.array_equal(chained[same_ep], np.ones(same_ep.sum(), bool))
    assert not chained[~same_ep].any()


def test_loader_accepts_parent_folder_and_transitions(maze_dir: Path) -> None:
    ds = load(maze_dir)  # the parent, with buffer/ inside, as ExORL's datasets/DOMAIN/ALGO
    assert ds.folder == maze_dir / "buffer"
    tr = ds.transitions()
    assert isinstance(tr, tdflow.Transitions) and len(tr) == 210
    np.testing.assert_array_equal(tr.obs.numpy(), np.asarray(ds.obs))  # maze GHM state = observation
    np.testing.assert_array_equal(tr.next_obs.numpy(), np.asarray(ds.next_obs))
    np.testing.assert_array_equal(tr.action.numpy(), np.asarray(ds.action))


def test_metadata(maze_dir: Path) -> None:
    meta = json.loads((maze_dir / "metadata.json").read_text())
    assert meta["algo"] == "random" and meta["domain"] == "maze" and meta["steps"] == 210
    assert meta["seed"] == 0 and meta["num_episodes"] == 4 and meta["format"] == "exorl"
    import dm_control  # noqa: F401
    import mujoco
    import torch

    v = meta["versions"]
    assert v["mujoco"] == mujoco.__version__ and v["dm_control"] == "1.0.52"
    assert v["torch"].split("+")[0] == torch.__version__.split("+")[0] and v["tdflow"] == tdflow.__version__


def test_sampler(maze_dir: Path) -> None:
    ds = load(maze_dir, task="maze-loop")
    rng = np.random.default_rng(0)
    b = ds.sample(64, rng)
    assert b.obs.shape == (64, 4) and b.action.shape == (64, 2) and b.reward.shape == (64,)
    np.testing.assert_array_equal(b.obs, ds.obs[b.index])
    np.testing.assert_array_equal(b.next_state, ds.next_state[b.index])
    np.testing.assert_array_equal(b.reward, ds.reward[b.index])
    # Uniform: over many draws every transition is hit about equally often.
    counts = np.bincount(np.concatenate([ds.sample(1000, rng).index for _ in range(40)]), minlength=len(ds))
    assert counts.min() > 0.5 * counts.mean() and counts.max() < 1.6 * counts.mean()
