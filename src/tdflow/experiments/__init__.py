"""tdflow.experiments: presets, the restartable parallel runner, the report and its figures.

    tdflow run table1 --preset cpu --domains maze --methods all --seeds 3 --out runs/table1
    tdflow report runs/table1

See ``docs/reproducing.md``.
"""

from tdflow.experiments.presets import EXPERIMENTS, PRESETS, ExperimentPreset, get_preset

__all__ = ["EXPERIMENTS", "PRESETS", "ExperimentPreset", "get_preset"]
