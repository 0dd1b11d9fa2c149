"""tdflow.eval: Monte-Carlo ground truth, the paper's metrics (EMD, NLL, MSE(V)) and the effective discount.

See ``docs/evaluation.md`` for the exact definitions and conventions::

    gt = ground_truth("maze-loop", policy, gamma=0.99, policy_id="td3-loop")   # cached on disk
    result = evaluate(ghm, gt)        # {"emd_sqeuclidean", "emd_euclidean", "nll", "mse_v", ...}
"""

from __future__ import annotations

from tdflow.eval.effective_discount import effective_discount
from tdflow.eval.emd import batched_emd, emd
from tdflow.eval.geometric import resample_trajectories, sample_offsets, truncated_geometric_pmf
from tdflow.eval.ground_truth import GroundTruth, GroundTruthKey, ground_truth
from tdflow.eval.metrics import evaluate, sample_model, spread_ratio
from tdflow.eval.nll import normalized_nll
from tdflow.eval.value import mse, value_from_samples

__all__ = [
    "GroundTruth", "GroundTruthKey", "batched_emd", "effective_discount", "emd", "evaluate", "ground_truth",
    "mse", "normalized_nll", "resample_trajectories", "sample_model", "sample_offsets", "spread_ratio",
    "truncated_geometric_pmf", "value_from_samples",
]
