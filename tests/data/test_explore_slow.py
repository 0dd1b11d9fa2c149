"""Slow: the cpu-preset RND explorer leaves the start room and reaches all four maze rooms."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tdflow.data.collect import CollectConfig, collect
from tdflow.data.coverage import dataset_coverage


@pytest.mark.slow
def test_rnd_cpu_preset_reaches_all_rooms(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    collect(CollectConfig("maze", "rnd", 80_000, tmp_path, seed=0, preset="cpu", sim_steps=0), progress=False)
    fractions, _ = dataset_coverage(tmp_path, None, progress=False)
    # Uniform random actions stay in the start room (test_coverage); RND must get everywhere.
    assert fractions["top_left"] > 0.9, fractions
    assert min(fractions.values()) > 0.1, fractions
