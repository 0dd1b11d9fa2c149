"""The OGBench generator (``tdflow collect``) and OGBench's dataset files, with the package's own loader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tdflow.cli import main
from tdflow.data import load, load_any, read_data
from tdflow.data.ogbench import save_ogbench
from tests.data.helpers import raises

ogbench = pytest.importorskip("ogbench")
MEDIUM = "ogbench-pointmaze-medium"


@pytest.fixture(scope="module")
def navigate(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ogb") / "navigate"
    assert main(["collect", MEDIUM, "--algo", "oracle-noisy", "--steps", "2500", "--out", str(out)]) == 0
    return out


def test_collect_writes_native_episodes(navigate: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ds = load(navigate, task=f"{MEDIUM}-task1")
    assert ds.domain == MEDIUM and len(ds) == 2500 and ds.num_episodes == 3  # 1000 + 1000 + 500
    np.testing.assert_array_equal(ds.state, ds.obs)  # the GHM state is the position
    # the noisy expert moves at full speed: most steps cover ~0.2
    step = np.linalg.norm(ds.next_obs - ds.obs, axis=1)
    assert np.median(step) > 0.15


def test_collect_explore_and_bad_algo(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "explore"
    assert main(["collect", MEDIUM, "--algo", "explore", "--steps", "300", "--out", str(out)]) == 0
    assert len(load(out)) == 300
    assert main(["collect", MEDIUM, "--algo", "rnd", "--steps", "10", "--out", str(tmp_path / "x")]) == 2
    assert "--algo rnd is not for domain ogbench-pointmaze-medium" in capsys.readouterr().err


def test_ogbench_file_loads_as_the_native_transitions(navigate: Path, tmp_path: Path) -> None:
    native = load(navigate).transitions()
    path = save_ogbench(tmp_path / "pointmaze-medium-navigate-v0.npz", navigate)
    got = read_data(path)
    assert got.format == "ogbench" and got.terminal is None
    for k in ("obs", "action", "next_obs"):
        assert torch.equal(getattr(got.transitions, k), getattr(native, k)), k
    # the package's own loader reads the same file into the same transitions
    theirs = ogbench.load_dataset(str(path), add_info=True)
    np.testing.assert_array_equal(theirs["observations"], native.obs.numpy())
    np.testing.assert_array_equal(theirs["actions"], native.action.numpy())
    np.testing.assert_array_equal(theirs["next_observations"], native.next_obs.numpy())
    # a file with next_observations (the package's regular layout, saved) is taken row by row
    flat = tmp_path / "regular.npz"
    np.savez(flat, **{k: theirs[k] for k in ("observations", "actions", "next_observations", "terminals", "qpos")})
    assert torch.equal(load_any(flat).next_obs, native.next_obs)


def _write(path: Path, **arrays: np.ndarray) -> Path:
    np.savez(path, **arrays)
    return path


def test_bad_ogbench_files(tmp_path: Path) -> None:
    n = 6
    good = dict(observations=np.zeros((n, 2), np.float32), actions=np.zeros((n, 2), np.float32),
                terminals=np.array([0, 0, 1, 0, 0, 1], np.float32), qpos=np.zeros((n, 2)), qvel=np.zeros((n, 2)))
    p = _write(tmp_path / "ok.npz", **good)
    assert len(load_any(p)) == 4
    bad = {"missing": ({k: v for k, v in good.items() if k != "actions"}, "missing array 'actions'"),
           "nan": ({**good, "observations": np.full((n, 2), np.nan, np.float32)}, "observations contains NaN"),
           "rows": ({**good, "actions": np.zeros((n - 1, 2), np.float32)}, "actions has 5 rows but observations has 6"),
           "values": ({**good, "terminals": np.array([0, 2, 1, 0, 0, 1])}, "terminals must hold 0/1"),
           "open": ({**good, "terminals": np.array([0, 0, 1, 0, 0, 0])}, "terminals must be 1 on the last row"),
           "qpos": ({**good, "qpos": np.zeros(n)}, "qpos must be 2-D")}
    for name, (arrays, match) in bad.items():
        f = _write(tmp_path / f"{name}.npz", **arrays)
        msg = raises(match, load_any, f, format="ogbench")
        assert str(f) in msg, name
    raises("no such file", load_any, tmp_path / "nofile.npz", format="ogbench")
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    raises("not a readable .npz", load_any, tmp_path / "broken.npz", format="ogbench")
