"""Every data format into one Transitions: URLB names, flat .npz / .parquet, Minari; load_any's dispatch; bad input."""

from __future__ import annotations

import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import tdflow
from tdflow.data import detect_format, exorl, load, load_any, read_data, save_npz, save_parquet
from tdflow.data.formats import read_minari, read_parquet
from tdflow.errors import TdflowError

from .helpers import raises


def _data(n: int = 50, seed: int = 0) -> tuple[tdflow.Transitions, np.ndarray, np.ndarray]:
    g = np.random.default_rng(seed)
    obs = g.normal(size=(n, 3)).astype(np.float32)
    act = g.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    t = tdflow.Transitions(obs, act, obs + 0.1 * np.pad(act, ((0, 0), (0, 1))))
    return t, g.normal(size=n).astype(np.float32), g.random(n) < 0.1


def _same(a: tdflow.Transitions, b: tdflow.Transitions) -> None:
    for k in ("obs", "action", "next_obs"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k


# ---------------------------------------------------------------------------------------------- URLB
def _urlb_copy(maze_dir: Path, dst: Path, drop_physics: bool) -> Path:
    """The maze episodes renamed as URLB's replay storage names them (optionally without physics)."""
    dst.mkdir()
    for f in exorl.list_episodes(maze_dir / "buffer"):
        index, length = exorl.parse_episode_name(f)
        target = dst / f"20240102T0304{index:02d}_{index}_{length}.npz"
        if drop_physics:
            with np.load(f) as z:
                np.savez_compressed(target, **{k: z[k] for k in z.files if k != "physics"})
        else:
            shutil.copyfile(f, target)
    return dst


def test_urlb_names_parse() -> None:
    assert exorl.parse_episode_name("20220105T133728_17_1000.npz") == (17, 1000)
    assert exorl.is_urlb_name("20220105T133728_17_1000.npz")
    assert not exorl.is_urlb_name("episode_000017_1000.npz")
    for bad in ("2022010T133728_1_10.npz", "20220105T133728_1.npz", "20220105T133728_x_10.npz"):
        raises("not an ExORL episode name", exorl.parse_episode_name, bad)


@pytest.mark.parametrize("drop_physics", [False, True])
def test_urlb_folder_loads_like_exorl(maze_dir: Path, tmp_path: Path, drop_physics: bool) -> None:
    urlb = _urlb_copy(maze_dir, tmp_path / "urlb", drop_physics)
    ref, ds = load(maze_dir / "buffer", task="maze-loop"), load(urlb, task="maze-loop", progress=False)
    assert ds.domain == "maze" and len(ds) == len(ref) == 210 and ds.num_episodes == 4
    for k in ("obs", "action", "next_obs", "reward", "state", "next_state", "episode", "step"):
        np.testing.assert_array_equal(getattr(ds, k), getattr(ref, k), err_msg=k)
    assert ds.physics.shape == ((210, 0) if drop_physics else (210, 4))
    assert detect_format(urlb) == "urlb" and detect_format(maze_dir) == "exorl"
    _same(load_any(urlb), ref.transitions())


def test_exorl_names_still_need_physics_and_quadruped_urlb_is_refused(maze_copy: Path, tmp_path: Path) -> None:
    f = exorl.list_episodes(maze_copy)[0]
    with np.load(f) as z:
        np.savez_compressed(f, **{k: z[k] for k in z.files if k != "physics"})
    raises(rf"{f.name}: missing key 'physics'", load, maze_copy)
    quad = tmp_path / "quad"
    quad.mkdir()
    rows = 11
    np.savez_compressed(quad / "20240101T000000_0_10.npz", observation=np.zeros((rows, 78), np.float32),
                        action=np.zeros((rows, 12), np.float32), reward=np.zeros((rows, 1), np.float32),
                        discount=np.ones((rows, 1), np.float32))
    raises("hold no physics, and quadruped GHM states need it", load, quad, progress=False)


# ---------------------------------------------------------------------------------------------- npz
def test_npz_round_trip_with_and_without_extras(tmp_path: Path) -> None:
    t, r, term = _data()
    back = read_data(save_npz(tmp_path / "a.npz", t, r, term))
    assert back.format == "npz" and len(back) == 50 and back.domain is None
    _same(back.transitions, t)
    np.testing.assert_array_equal(back.reward, r)
    np.testing.assert_array_equal(back.terminal, term)
    bare = read_data(save_npz(tmp_path / "b.npz", t))
    assert bare.reward is None and bare.terminal is None
    _same(load_any(tmp_path / "b.npz"), t)
    assert "50 transitions, state_dim 3, action_dim 2" in back.summary()


def test_npz_d4rl_names_and_terminal_as_numbers(tmp_path: Path) -> None:
    t, r, _ = _data()
    np.savez(tmp_path / "d4rl.npz", observations=t.obs.numpy(), actions=t.action.numpy(),
             next_observations=t.next_obs.numpy(), rewards=r[:, None], terminals=np.zeros(50, np.float32))
    d = read_data(tmp_path / "d4rl.npz")
    _same(d.transitions, t)
    assert d.reward.shape == (50,) and d.terminal.dtype == bool and not d.terminal.any()


def _npz(tmp_path: Path, **arrays: np.ndarray) -> Path:
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    return path


def test_npz_bad_input(tmp_path: Path) -> None:
    t, r, _ = _data()
    o, a, n = t.obs.numpy(), t.action.numpy(), t.next_obs.numpy()
    raises(r"bad.npz: missing array 'next_obs' or 'next_observations' \(has action, obs\)", read_data,
           _npz(tmp_path, obs=o, action=a))
    raises(r"bad.npz: Transitions.obs: expected a 2-D array", read_data, _npz(tmp_path, obs=o[:, 0], action=a,
                                                                                 next_obs=n))
    raises(r"bad.npz: Transitions.action: has 49 rows but obs has 50", read_data,
           _npz(tmp_path, obs=o, action=a[:-1], next_obs=n))
    raises(r"bad.npz: Transitions.next_obs: dim 2 differs", read_data,
           _npz(tmp_path, obs=o, action=a, next_obs=n[:, :2]))
    nan = o.copy()
    nan[7, 1] = np.nan
    raises(r"bad.npz: Transitions.obs: contains NaN or inf \(first at row 7\)", read_data,
           _npz(tmp_path, obs=nan, action=a, next_obs=n))
    bad_r = r.copy()
    bad_r[3] = np.inf
    raises(r"bad.npz: reward contains NaN or inf \(first at row 3\)", read_data,
           _npz(tmp_path, obs=o, action=a, next_obs=n, reward=bad_r))
    raises(r"bad.npz: reward must have shape \(50,\) or \(50, 1\)", read_data,
           _npz(tmp_path, obs=o, action=a, next_obs=n, reward=r[:10]))
    raises(r"bad.npz: terminal must hold booleans or 0/1", read_data,
           _npz(tmp_path, obs=o, action=a, next_obs=n, terminal=np.full(50, 2.0)))
    raises(r"bad.npz: two arrays for obs: 'obs' and 'observations'", read_data,
           _npz(tmp_path, obs=o, observations=o, action=a, next_obs=n))
    raises(r"bad.npz: not a readable .npz", read_data,
           _npz(tmp_path, obs=np.array([object()], dtype=object), action=a, next_obs=n))
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not a zip")
    raises(r"junk.npz: not a readable .npz", read_data, tmp_path / "junk.npz")


def test_single_episode_file_and_unknown_paths(maze_dir: Path, tmp_path: Path) -> None:
    episode = exorl.list_episodes(maze_dir / "buffer")[0]
    raises("is one ExORL/URLB episode; pass the folder", load_any, episode)
    renamed = tmp_path / "ep.npz"
    shutil.copyfile(episode, renamed)
    raises("holds one ExORL episode", load_any, renamed)
    (tmp_path / "x.csv").write_text("obs\n1\n")
    raises(r"x.csv: unknown data file type '.csv'", load_any, tmp_path / "x.csv")
    raises(r"nope: no such file or folder", load_any, tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    raises(r"empty: no data found", load_any, tmp_path / "empty")
    raises(r"unknown data format 'csv'", load_any, tmp_path / "x.csv", format="csv")
    raises(r"task= and domain= apply to ExORL / URLB folders", load_any, tmp_path / "x.csv", format="npz",
           task="maze-loop")


# ---------------------------------------------------------------------------------------------- parquet
def _pyarrow():  # type: ignore[no-untyped-def]
    return pytest.importorskip("pyarrow")


def test_parquet_round_trip(tmp_path: Path) -> None:
    _pyarrow()
    t, r, term = _data()
    d = read_data(save_parquet(tmp_path / "a.parquet", t, r, term))
    assert d.format == "parquet"
    _same(d.transitions, t)
    np.testing.assert_array_equal(d.reward, r)
    np.testing.assert_array_equal(d.terminal, term)
    _same(load_any(save_parquet(tmp_path / "b.pq", t)), t)


def test_parquet_numbered_and_variable_list_columns(tmp_path: Path) -> None:
    pa = _pyarrow()
    import pyarrow.parquet as pq

    t, r, _ = _data()
    o, a, n = t.obs.numpy(), t.action.numpy(), t.next_obs.numpy()
    cols = {f"obs_{i}": o[:, i] for i in range(3)} | {f"next_obs_{i}": n[:, i] for i in range(3)}
    cols |= {"actions": pa.array(list(a)), "reward": r}  # a variable-size list column, D4RL's name
    pq.write_table(pa.table(cols), tmp_path / "cols.parquet")
    d = read_parquet(tmp_path / "cols.parquet")
    _same(d.transitions, t)
    np.testing.assert_array_equal(d.reward, r)
    # a scalar action column is one action dimension
    pq.write_table(pa.table({"obs": pa.array(list(o)), "action": a[:, 0], "next_obs": pa.array(list(n))}),
                   tmp_path / "scalar.parquet")
    assert read_parquet(tmp_path / "scalar.parquet").transitions.action_dim == 1


def test_parquet_bad_input(tmp_path: Path) -> None:
    pa = _pyarrow()
    import pyarrow.parquet as pq

    t, r, _ = _data(4)
    o, a, n = (x.numpy().tolist() for x in (t.obs, t.action, t.next_obs))

    def write(**cols: object) -> Path:
        pq.write_table(pa.table(cols), tmp_path / "bad.parquet")
        return tmp_path / "bad.parquet"

    raises(r"bad.parquet: missing array 'action' or 'actions'", read_data, write(obs=o, next_obs=n))
    raises(r"bad.parquet: column 'obs' has rows of different lengths \(3 in row 0, 2 in row 1\)", read_data,
           write(obs=[o[0], o[1][:2], o[2], o[3]], action=a, next_obs=n))
    raises(r"bad.parquet: column 'obs' has 1 missing \(null\) rows", read_data,
           write(obs=[o[0], None, o[2], o[3]], action=a, next_obs=n))
    nan = [row[:] for row in n]
    nan[2][0] = float("nan")
    raises(r"bad.parquet: Transitions.next_obs: contains NaN or inf \(first at row 2\)", read_data,
           write(obs=o, action=a, next_obs=nan))
    raises(r"bad.parquet: column 'reward' must hold one number per row", read_data,
           write(obs=o, action=a, next_obs=n, reward=[[1.0]] * 4))
    raises(r"bad.parquet: columns obs_0 .. obs_<d-1> must be numbered from 0 without gaps", read_data,
           write(obs_0=[1.0] * 4, obs_2=[1.0] * 4, action=a, next_obs=n))
    (tmp_path / "junk.parquet").write_bytes(b"PAR1 garbage")
    raises(r"junk.parquet: not a readable parquet file", read_data, tmp_path / "junk.parquet")


def test_missing_optional_packages_name_their_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "a.parquet").write_bytes(b"")
    for mod in ("pyarrow", "pyarrow.parquet", "pyarrow.compute", "minari", "gymnasium"):
        monkeypatch.setitem(sys.modules, mod, None)  # `import mod` now raises ImportError
    raises(r"reading .parquet files needs the optional package 'pyarrow': pip install 'tdflow\[parquet\]'",
           load_any, tmp_path / "a.parquet")
    raises(r"needs the optional package 'pyarrow'", save_parquet, tmp_path / "b.parquet", _data()[0])
    mdir = tmp_path / "mds" / "data"
    mdir.mkdir(parents=True)
    (mdir / "metadata.json").write_text('{"dataset_id": "x/y-v0", "minari_version": "0.5.4"}')
    assert detect_format(tmp_path / "mds") == "minari"
    raises(r"reading Minari datasets needs the optional package 'minari': pip install 'tdflow\[minari\]'",
           load_any, tmp_path / "mds")
    monkeypatch.delitem(sys.modules, "tdflow.gym", raising=False)
    with pytest.raises(TdflowError, match=r"tdflow.gym needs the optional package 'gymnasium': pip install "
                                          r"'tdflow\[gym\]'"):
        import tdflow.gym  # noqa: F401


# ---------------------------------------------------------------------------------------------- minari
def test_minari_round_trip_from_the_gym_maze(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    minari = pytest.importorskip("minari")
    pytest.importorskip("gymnasium")
    from minari.data_collector.episode_buffer import EpisodeBuffer

    import tdflow.gym

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    env = tdflow.gym.make("maze-loop")
    buffers, want = [], []
    for ep in range(2):
        o, _ = env.reset(seed=ep)
        obs, acts = [o], []
        for _ in range(20):
            a = env.action_space.sample()
            o, _, _, _, _ = env.step(a)
            obs.append(o)
            acts.append(a)
        want.append((np.array(obs[:-1]), np.array(acts), np.array(obs[1:])))
        buffers.append(EpisodeBuffer(id=ep, observations=np.array(obs), actions=np.array(acts),
                                     rewards=[0.5] * 20, terminations=[False] * 19 + [ep == 1],
                                     truncations=[False] * 19 + [ep == 0], infos={}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minari's "no author / description" notes
        minari.create_dataset_from_buffers("tdflow/maze-test-v0", buffers, observation_space=env.observation_space,
                                           action_space=env.action_space, data_format="arrow")
    root = tmp_path / "tdflow" / "maze-test-v0"
    assert detect_format(root) == "minari" and detect_format(root / "data") == "minari"
    d = read_minari(root)
    assert d.format == "minari" and len(d) == 40
    for k, name in enumerate(("obs", "action", "next_obs")):
        np.testing.assert_allclose(getattr(d.transitions, name).numpy(), np.concatenate([w[k] for w in want]))
    np.testing.assert_array_equal(d.reward, np.full(40, 0.5, np.float32))
    assert d.terminal.sum() == 1 and d.terminal[-1]  # a truncation is not a termination
    raises("not a Minari dataset folder", read_minari, tmp_path / "tdflow")
