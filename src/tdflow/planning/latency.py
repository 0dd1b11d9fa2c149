"""Per-planning-step latency records, summarised the same way for every planner (GPI, switching, MPPI).

A planner appends ``(wall_s, cpu_s)`` for each planning call (all ``E`` lockstep episodes together);
:func:`latency_summary` turns that list into the dict the study rows, ``tdflow plan`` and the reports read.
"""

from __future__ import annotations

import numpy as np


def latency_summary(latency: list[tuple[float, float]], episodes: int) -> dict[str, float]:
    """Mean / median / max wall and CPU seconds per planning call, with ``planning_steps`` and
    ``episodes_per_step`` (``E``); ``{"planning_steps": 0}`` when nothing was planned."""
    if not latency:
        return {"planning_steps": 0}
    lat = np.asarray(latency, dtype=float)
    return {"planning_steps": int(lat.shape[0]), "episodes_per_step": int(episodes),
            "wall_mean_s": float(lat[:, 0].mean()), "wall_median_s": float(np.median(lat[:, 0])),
            "wall_max_s": float(lat[:, 0].max()), "cpu_mean_s": float(lat[:, 1].mean()),
            "cpu_median_s": float(np.median(lat[:, 1])), "cpu_max_s": float(lat[:, 1].max())}
