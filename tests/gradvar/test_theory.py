"""Theorems 2/7 on the exact linear-Gaussian world, at a small fixed TD²-CFM checkpoint (EMA target).

Margins (fixed before measuring): a difference counts only if it exceeds 3 of its own standard
errors, the s.e. of a paired difference coming from the spread of per-group differences (same
transitions and seeds for both methods). Across gammas the rows share seeds, so the two gap s.e.s are
added (not combined in quadrature), which is conservative whatever their correlation.
"""

from __future__ import annotations

import pytest
import torch

from tdflow.bench.gradvar import trained_setup
from tdflow.eval.gradvar import compare_methods, path_curvature
from tdflow.models.vector_field import NetConfig

SMALL = NetConfig(widths=(32, 32), cond_widths=(32,), time_freq_dim=16, time_widths=(16,))


@pytest.fixture(scope="module")
def rows():
    setup = trained_setup("linear", steps=300, train_gamma=0.9, seed=0, target="ema", net=SMALL)
    return compare_methods(["td-cfm", "td2-cfm"], setup.nets, setup.target, setup.batch_source, [0.5, 0.99],
                           num_batches=8, batch_size=128, seed=1)


def test_td2_cfm_has_lower_variance_at_gamma_099(rows):
    r = rows[1]
    assert r["gamma"] == 0.99
    gap, se = r["gap"]["sigma2"]["td-cfm"]
    assert r["td2-cfm"]["sigma2"] < r["td-cfm"]["sigma2"]
    assert gap > 3 * se, (gap, se)


def test_gap_grows_with_gamma(rows):
    (g_lo, se_lo), (g_hi, se_hi) = (r["gap"]["sigma2"]["td-cfm"] for r in rows)
    assert g_hi - g_lo > 3 * (se_lo + se_hi), (g_lo, se_lo, g_hi, se_hi)


def test_coupled_matches_td2_when_paths_are_straight():
    """Theorem 3: with straight, non-crossing target paths TD-CFM(C) has TD²-CFM's variance.

    A 5-step checkpoint is still nearly linear in x (FiLM starts at zero), so its ODE paths are almost
    straight; there the TD-CFM(C) excess must be under 5% of TD-CFM's, with 3-s.e. margins on both.
    """
    setup = trained_setup("linear", steps=5, train_gamma=0.9, seed=0, target="ema", net=SMALL)
    probe = setup.batch_source(2048, torch.Generator().manual_seed(0))
    assert path_curvature(setup.target, probe, torch.Generator().manual_seed(1)) < 0.05
    (row,) = compare_methods(["td-cfm", "td-cfm-c", "td2-cfm"], setup.nets, setup.target, setup.batch_source,
                             [0.99], num_batches=8, batch_size=64, seed=1)
    gap_c, se_c = row["gap"]["sigma2"]["td-cfm-c"]
    gap_td, se_td = row["gap"]["sigma2"]["td-cfm"]
    assert abs(gap_c) + 3 * se_c < 0.05 * (gap_td - 3 * se_td), (gap_c, se_c, gap_td, se_td)
