"""Monte-Carlo ground truth on the real maze simulator (tdflow.envs), its cache and its errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tdflow import envs
from tdflow.cli import main as tdflow_main
from tdflow.errors import TdflowError
from tdflow.eval.geometric import truncated_geometric_pmf
from tdflow.eval.ground_truth import GroundTruth, ground_truth
from tdflow.eval.value import value_from_samples, value_standard_error

TASK, GAMMA, H, S, N = "maze-loop", 0.95, 300, 4, 2048


class Push:
    """Deterministic constant push towards +x; counts its calls."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self.calls += 1
        return np.tile(np.array([1.0, 0.0], np.float32), (obs.shape[0], 1))


@pytest.fixture(scope="module")
def gt(tmp_path_factory: pytest.TempPathFactory) -> GroundTruth:
    return ground_truth(TASK, Push(), GAMMA, seed=3, policy_id="push+x", num_starts=S, horizon=H,
                        num_samples=N, cache_dir=tmp_path_factory.mktemp("cache"), progress=False)


def test_shapes_and_protocol(gt: GroundTruth) -> None:
    ds = envs.make(TASK).spec.state_dim
    assert gt.samples.shape == (S, N, ds) and gt.trajectory is not None
    assert gt.trajectory.shape == (S, H + 1, ds) and gt.rewards.shape == (S, H)
    assert gt.offsets.min() >= 1 and gt.offsets.max() <= H  # m^π starts at S_1
    np.testing.assert_array_equal(gt.samples, np.take_along_axis(gt.trajectory, gt.offsets[..., None], 1))
    np.testing.assert_array_equal(gt.start_states, gt.trajectory[:, 0])
    # Starts come from the maze's initial distribution (top-left room, at rest) and are distinct.
    x, y = gt.start_obs[:, 0], gt.start_obs[:, 1]
    assert ((x >= -0.29) & (x <= -0.15) & (y >= 0.15) & (y <= 0.29)).all()
    assert len({tuple(p) for p in gt.start_physics}) == S
    np.testing.assert_array_equal(gt.start_actions, np.tile([1.0, 0.0], (S, 1)))
    # The +x push moves the ball right (it ends against a wall to the right of where it started).
    assert (gt.trajectory[:, -1, 0] > gt.trajectory[:, 0, 0] + 0.1).all()


def test_rewards_and_return_convention(gt: GroundTruth) -> None:
    # loop is action-free, so reward_fn on the rollout states equals the simulator's r(s_{k+1}, a_k)
    # up to the float32 rounding of observations.
    np.testing.assert_allclose(gt.rewards, gt.sim_rewards, atol=1e-5)
    assert gt.rewards.max() > 0.1  # a non-trivial reward signal along the rollout
    r = envs.reward_fn(TASK)
    np.testing.assert_allclose(gt.rewards[:, 0], r(gt.trajectory[:, 1]), rtol=1e-12)  # r(S_1) first
    np.testing.assert_allclose(gt.returns, gt.rewards @ GAMMA ** np.arange(H))


def test_rollout_is_reproducible_from_physics(gt: GroundTruth) -> None:
    env = envs.make(TASK, seed=123)
    obs = env.reset_to(gt.start_physics[1])
    np.testing.assert_array_equal(obs, gt.start_obs[1])
    for _ in range(50):
        obs, _, _ = env.step(np.array([1.0, 0.0]))
    np.testing.assert_array_equal(obs, gt.trajectory[1, 50].astype(np.float32))


def test_value_from_gt_samples_agrees_with_mc(gt: GroundTruth) -> None:
    r = envs.reward_fn(TASK)
    v = value_from_samples(gt.samples, r, GAMMA)
    se = value_standard_error(gt.samples, r, GAMMA)
    # Exact expectation of the estimator under the truncated geometric law; algebraically it is
    # V_MC / (1 − γ^H), and (1 − γ^H) = 1 − 2e-7 here.
    expect = gt.rewards @ truncated_geometric_pmf(GAMMA, H) / (1 - GAMMA)
    np.testing.assert_allclose(expect, gt.returns / (1 - GAMMA**H), rtol=1e-10)
    assert (se > 0).all()
    assert (np.abs(v - gt.returns) < 4 * se).all(), (v, gt.returns, se)


def test_cache_reuse_and_key_separation(tmp_path: Path) -> None:
    kw = dict(seed=1, policy_id="push+x", num_starts=2, horizon=20, num_samples=16, cache_dir=tmp_path,
              progress=False)
    p = Push()
    a = ground_truth(TASK, p, 0.9, **kw)  # type: ignore[arg-type]
    assert p.calls == 20
    b = ground_truth(TASK, p, 0.9, **kw)  # type: ignore[arg-type]
    assert p.calls == 20  # loaded, not recomputed
    np.testing.assert_array_equal(a.samples, b.samples)
    assert b.key == a.key
    ground_truth(TASK, p, 0.8, **kw)  # type: ignore[arg-type]
    ground_truth(TASK, p, 0.9, **{**kw, "policy_id": "other"})  # type: ignore[arg-type]
    assert p.calls == 60
    assert len(list(tmp_path.glob("*.npz"))) == 3 and len(list(tmp_path.glob("*.json"))) == 3
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temporaries
    # Explicit load of the same file.
    c = GroundTruth.load(tmp_path / a.key.filename())
    np.testing.assert_array_equal(c.returns, a.returns)


def test_corrupt_and_missing_cache_files(tmp_path: Path) -> None:
    kw = dict(seed=0, policy_id="push+x", num_starts=2, horizon=10, num_samples=8, cache_dir=tmp_path,
              progress=False)
    gt = ground_truth(TASK, Push(), 0.9, **kw)  # type: ignore[arg-type]
    stem = tmp_path / gt.key.filename()
    npz = Path(f"{stem}.npz")
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    npz.write_bytes(bytes(data))
    with pytest.raises(TdflowError, match="checksum") as e:
        ground_truth(TASK, Push(), 0.9, **kw)  # type: ignore[arg-type]
    assert str(npz) in str(e.value) and "\n" not in str(e.value)
    Path(f"{stem}.json").write_text("{not json")
    with pytest.raises(TdflowError, match="sidecar .* is corrupt"):
        GroundTruth.load(npz)
    npz.unlink()
    with pytest.raises(TdflowError, match="does not exist"):
        GroundTruth.load(stem)
    with pytest.raises(TdflowError, match="does not exist"):
        GroundTruth.load(tmp_path / "nothing.npz")


def test_sidecar_key_is_checked(tmp_path: Path) -> None:
    kw = dict(seed=0, policy_id="push+x", num_starts=1, horizon=5, num_samples=4, cache_dir=tmp_path,
              progress=False)
    gt = ground_truth(TASK, Push(), 0.9, **kw)  # type: ignore[arg-type]
    meta = Path(f"{tmp_path / gt.key.filename()}.json")
    side = json.loads(meta.read_text())
    side["key"]["gamma"] = 0.5
    meta.write_text(json.dumps(side))
    with pytest.raises(TdflowError, match="holds key"):
        ground_truth(TASK, Push(), 0.9, **kw)  # type: ignore[arg-type]


def test_bad_inputs(tmp_path: Path) -> None:
    kw = dict(num_starts=2, horizon=5, num_samples=4, cache_dir=None, progress=False)
    for g in (0.0, 1.0, -0.5, 2):
        with pytest.raises(TdflowError, match="gamma"):
            ground_truth(TASK, Push(), g, **kw)  # type: ignore[arg-type]
    with pytest.raises(TdflowError, match="unknown task 'maze-lop'"):
        ground_truth("maze-lop", Push(), 0.9, **kw)  # type: ignore[arg-type]
    with pytest.raises(TdflowError, match="num_starts must be a positive integer, got 0"):
        ground_truth(TASK, Push(), 0.9, **{**kw, "num_starts": 0})  # type: ignore[arg-type]
    with pytest.raises(TdflowError, match="num_samples must be a positive integer, got -3"):
        ground_truth(TASK, Push(), 0.9, **{**kw, "num_samples": -3})  # type: ignore[arg-type]
    with pytest.raises(TdflowError, match="horizon 1001 exceeds the episode length 1000"):
        ground_truth(TASK, Push(), 0.9, **{**kw, "horizon": 1001})  # type: ignore[arg-type]
    with pytest.raises(TdflowError, match=r"shape \(2, 3\) at step 0, expected \(2, 2\)"):
        ground_truth(TASK, lambda o: np.zeros((o.shape[0], 3)), 0.9, policy_id="bad", **kw)  # type: ignore[arg-type]

    def nan_later(o: np.ndarray) -> np.ndarray:
        nan_later.k += 1  # type: ignore[attr-defined]
        return np.full((o.shape[0], 2), np.nan if nan_later.k > 2 else 0.0)  # type: ignore[attr-defined]

    nan_later.k = 0  # type: ignore[attr-defined]
    with pytest.raises(TdflowError, match="policy 'nan' returned NaN or inf actions at step 2"):
        ground_truth(TASK, nan_later, 0.9, policy_id="nan", **kw)  # type: ignore[arg-type]


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["ground-truth", TASK, "--gamma", "0.9", "--policy", "const:1,0", "--cache", str(tmp_path),
            "--num-starts", "2", "--horizon", "10", "--num-samples", "8"]
    assert tdflow_main(args) == 0
    out = capsys.readouterr().out
    assert "maze-loop policy=const:1.0,0.0 gamma=0.9 starts=2" in out and "V_MC" in out
    assert len(list(tmp_path.glob("*.npz"))) == 1
    assert tdflow_main(args[:-8] + ["--policy", "const:1", "--cache", str(tmp_path)]) == 2
    assert "needs 2 finite action values" in capsys.readouterr().err
    assert tdflow_main(["ground-truth", TASK, "--gamma", "0.9", "--policy", str(tmp_path / "nope.pt")]) == 2
    assert "no such policy file" in capsys.readouterr().err


def test_control_cost_convention_on_reach_task() -> None:
    # reward_fn sees ctrl = 0 (small_control = 1); the simulator saw a = (1, 0), i.e.
    # small_control = 1 − mean(min(a², 1))/5 = 0.9. So sim_rewards = 0.9 · rewards exactly.
    gt = ground_truth("maze-reach_top_right", Push(), 0.9, policy_id="push+x", num_starts=2, horizon=400,
                      num_samples=8, cache_dir=None, progress=False)
    assert gt.rewards.max() > 0.1  # the ball passes near the top-right goal
    np.testing.assert_allclose(gt.sim_rewards, 0.9 * gt.rewards, atol=1e-5)
