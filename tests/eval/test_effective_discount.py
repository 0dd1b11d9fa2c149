"""The effective-discount diagnostic on synthetic rollouts (no simulator): recovery of a known discount,
the unbiased case, the skip without trajectories, bad inputs and the wiring into evaluate()."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.eval.effective_discount import (
    _parabola_vertex,
    effective_discount,
    effective_discount_from_trajectories,
    horizon_grid,
)
from tdflow.eval.geometric import resample_trajectories
from tdflow.eval.ground_truth import GroundTruth, GroundTruthKey
from tdflow.eval.metrics import evaluate

from .standins import GaussianGHM, gaussian_ground_truth

S, H = 16, 1000


def drifting_walks(num_starts: int = S, horizon: int = H, ds: int = 2, seed: int = 0) -> np.ndarray:
    """``(S, H+1, ds)`` fixed random walks with a drift along x: the distance from the start grows with time,
    so successor measures of different discounts differ (a deterministic stand-in for rollouts)."""
    rng = np.random.default_rng(seed)
    drift = np.zeros(ds)
    drift[0] = 0.01
    steps = 0.02 * rng.normal(size=(num_starts, horizon, ds)) + drift
    traj = np.empty((num_starts, horizon + 1, ds))
    traj[:, 0] = rng.normal(size=(num_starts, ds))
    traj[:, 1:] = traj[:, :1] + np.cumsum(steps, axis=1)
    return traj.astype(np.float32)


def model_at(traj: np.ndarray, gamma: float, n: int = 512, seed: int = 123) -> np.ndarray:
    """A "model" that is exactly the Monte-Carlo successor measure at ``gamma`` (other draws than the
    diagnostic's own resampling)."""
    return resample_trajectories(traj, gamma, n, np.random.default_rng(seed))[0]


@pytest.fixture(scope="module")
def walks() -> np.ndarray:
    return drifting_walks()


def test_grid_spans_the_horizon_range_and_holds_gamma() -> None:
    g = horizon_grid(0.99)
    h = 1.0 / (1.0 - g)
    assert len(g) == 14 and 0.99 in g.tolist() and np.all(np.diff(g) > 0)
    assert h[0] == pytest.approx(25.0) and h[-1] == pytest.approx(150.0)
    ratios = np.diff(np.log(np.delete(h, np.flatnonzero(g == 0.99))))
    np.testing.assert_allclose(ratios, np.log(6.0) / 12)  # geometric in the horizon
    assert len(horizon_grid(0.99, (0.5, 2.0), 5)) == 5  # 1.0 is already a node of geomspace(0.5, 2, 5)
    short = horizon_grid(0.5)  # h = 2: horizons 0.5 .. 1 mean γ' <= 0 and are left out
    assert np.all(short > 0) and 0.5 in short.tolist() and len(short) < 14


def test_parabola_vertex() -> None:
    x = np.array([0.0, 1.0, 3.0])
    np.testing.assert_allclose(_parabola_vertex(x, 2.0 * (x - 1.7) ** 2 + 0.3), 1.7)
    assert _parabola_vertex(x, np.array([1.0, 1.0, 1.0])) == 1.0  # flat: the grid point itself
    assert _parabola_vertex(x, -(x - 1.0) ** 2) == 1.0  # concave: the grid point itself


@pytest.mark.parametrize("true_gamma, horizon_range", [(0.98, (0.25, 1.5)), (0.95, (0.1, 1.5))])
def test_recovers_a_known_discount(walks: np.ndarray, true_gamma: float, horizon_range: tuple[float, float]) -> None:
    # The ground truth is at γ = 0.99 (h = 100); the "model" is the same rollouts resampled at γ' < γ.
    res = effective_discount_from_trajectories(model_at(walks, true_gamma), walks, 0.99, horizon_range=horizon_range)
    true_h = 1.0 / (1.0 - true_gamma)
    assert not res["effective_gamma_at_edge"]
    assert abs(res["effective_horizon"] / true_h - 1.0) < 0.10
    assert res["effective_horizon_ratio"] == pytest.approx(res["effective_horizon"] / 100.0)
    assert res["effective_gamma"] == pytest.approx(1.0 - 1.0 / res["effective_horizon"])
    assert res["effective_horizon_ratio"] < 0.6  # pessimistic, and told apart from the unbiased 1.0
    curve = np.array(res["grid_emd"])
    assert curve.shape == (len(res["grid_gamma"]),) and curve[-1] > 2 * curve.min()
    assert res["num_starts"] == 16 and res["num_points"] == 256


def test_unbiased_model_gives_its_own_discount(walks: np.ndarray) -> None:
    res = effective_discount_from_trajectories(model_at(walks, 0.99), walks, 0.99)
    assert not res["effective_gamma_at_edge"]
    assert abs(res["effective_horizon_ratio"] - 1.0) < 0.10
    assert abs(res["effective_gamma"] - 0.99) < 0.001  # h within 10 %: γ within 0.1 / 110


def test_minimum_at_the_grid_edge_is_flagged(walks: np.ndarray) -> None:
    # γ' = 0.95 (h = 20) lies below the default grid's 0.25 h = 25: the estimate is the grid's end, flagged.
    res = effective_discount_from_trajectories(model_at(walks, 0.95), walks, 0.99, max_starts=4, num_points=64)
    assert res["effective_gamma_at_edge"]
    assert res["effective_horizon"] == pytest.approx(25.0) and res["effective_horizon_ratio"] == pytest.approx(0.25)
    assert res["num_starts"] == 4 and res["num_points"] == 64


def test_resampling_is_seeded(walks: np.ndarray) -> None:
    x = model_at(walks, 0.98)
    a = effective_discount_from_trajectories(x, walks, 0.99, max_starts=2, num_points=32)
    b = effective_discount_from_trajectories(x, walks, 0.99, max_starts=2, num_points=32)
    c = effective_discount_from_trajectories(x, walks, 0.99, max_starts=2, num_points=32, seed=1)
    assert a["grid_emd"] == b["grid_emd"] and a["grid_emd"] != c["grid_emd"]


def test_ground_truth_without_trajectory_is_skipped_with_a_reason() -> None:
    gt = gaussian_ground_truth(2, 20, 2, 0.5, 0.9)
    assert gt.trajectory is None
    res = effective_discount(gt.samples, gt)
    assert res["skipped"] and "trajectories" in res["skipped"]
    assert res["effective_gamma"] is None and res["effective_horizon_ratio"] is None
    # through evaluate(): the fields are None and a note says why
    out = evaluate(GaussianGHM(0.9, 0.5), gt, lambda s: s[:, 0], num_samples=20, metrics=("emd",), progress=False)
    assert out["effective_gamma"] is None and out["effective_gamma_at_edge"] is None
    assert any(n.startswith("effective discount skipped: ") for n in out["notes"])


@pytest.mark.parametrize("kwargs, match", [
    (dict(num_grid=0), "num_grid must be a positive integer"),
    (dict(num_grid=2), "at least 3 points"),
    (dict(horizon_range=(1.5, 0.25)), "horizon_range"),
    (dict(horizon_range=(1.2, 2.0)), "leaves out gamma"),
    (dict(horizon_range=(0.0, 1.5)), "horizon_range"),
    (dict(horizon_range="wide"), "two numbers"),
    (dict(max_starts=0), "max_starts"),
    (dict(num_points=-1), "num_points"),
])
def test_bad_grid_and_sizes_are_one_line_errors(walks: np.ndarray, kwargs: dict, match: str) -> None:
    with pytest.raises(TdflowError, match=match) as e:
        effective_discount_from_trajectories(walks[:, 1:3], walks, 0.99, **kwargs)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("gamma", [0.0, 1.0, 1.5, -0.1, "x"])
def test_gamma_outside_the_unit_interval_is_a_one_line_error(walks: np.ndarray, gamma: object) -> None:
    with pytest.raises(TdflowError, match="gamma") as e:
        effective_discount_from_trajectories(walks[:, 1:3], walks, gamma)  # type: ignore[arg-type]
    assert "\n" not in str(e.value)
    with pytest.raises(TdflowError, match="gamma"):
        horizon_grid(gamma)  # type: ignore[arg-type]


def test_shape_mismatch_is_a_one_line_error(walks: np.ndarray) -> None:
    with pytest.raises(TdflowError, match="disagree") as e:
        effective_discount_from_trajectories(walks[:3, 1:3], walks, 0.99)
    assert "\n" not in str(e.value)
    with pytest.raises(TdflowError, match="shapes"):
        effective_discount_from_trajectories(walks[0], walks, 0.99)
    with pytest.raises(TdflowError, match="NaN"):
        effective_discount_from_trajectories(np.full((S, 4, 2), np.nan), walks, 0.99)


class ResampledGHM:
    """A GHM stand-in whose samples are the rollouts resampled at ``true_gamma`` (it conditions on a start
    by looking its state up among the rollouts' first states)."""

    def __init__(self, gamma: float, true_gamma: float, traj: np.ndarray) -> None:
        self.gamma, self.true_gamma, self.traj = gamma, true_gamma, traj

    def sample(self, obs: torch.Tensor, action: torch.Tensor, num_samples: int, *,
               generator: torch.Generator | None = None) -> torch.Tensor:
        idx = [int(np.argmin(np.abs(self.traj[:, 0] - o).sum(-1))) for o in obs.numpy()]
        x, _ = resample_trajectories(self.traj[idx], self.true_gamma, num_samples, np.random.default_rng(7))
        return torch.as_tensor(x).permute(1, 0, 2)


def test_evaluate_reports_the_effective_discount(walks: np.ndarray) -> None:
    samples, offsets = resample_trajectories(walks, 0.99, 64, np.random.default_rng(0))
    key = GroundTruthKey(task="maze-loop", policy_id="walk", gamma=0.99, seed=0, num_starts=S, num_samples=64,
                         horizon=H)
    zeros = np.zeros((S, H))
    gt = GroundTruth(key=key, start_physics=walks[:, 0].astype(np.float64), start_obs=walks[:, 0],
                     start_states=walks[:, 0], start_actions=np.zeros((S, 2), np.float32), samples=samples,
                     offsets=offsets, rewards=zeros, sim_rewards=zeros, returns=np.zeros(S), trajectory=walks)
    model = ResampledGHM(0.99, 0.98, walks)
    res = evaluate(model, gt, lambda s: s[:, 0], num_samples=512, metrics=("mse_v",), progress=False)
    assert abs(res["effective_horizon"] / 50.0 - 1.0) < 0.10 and res["effective_gamma_at_edge"] is False
    assert res["effective_discount"]["grid_emd"] and not res["notes"]
    small = evaluate(model, gt, lambda s: s[:, 0], num_samples=64, metrics=("emd",), progress=False,
                     discount_kwargs=dict(max_starts=2, num_points=16, num_grid=5))
    assert small["effective_discount"]["num_starts"] == 2 and small["effective_discount"]["num_points"] == 16
    off = evaluate(model, gt, lambda s: s[:, 0], num_samples=64, metrics=("emd",), progress=False,
                   discount_diagnostic=False)
    assert "effective_gamma" not in off and "effective_discount" not in off
