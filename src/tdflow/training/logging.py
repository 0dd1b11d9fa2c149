"""Metric logging to CSV and TensorBoard, with ``train/`` prefixes."""

from __future__ import annotations

import csv
import os
from pathlib import Path


class Logger:
    """Append rows of scalars to ``<dir>/metrics.csv`` and to a TensorBoard event file in ``<dir>``."""

    def __init__(self, log_dir: str | os.PathLike | None, tensorboard: bool = True):
        self.dir = Path(log_dir) if log_dir is not None else None
        self._csv = None
        self._writer = None
        self._fields: list[str] | None = None
        if self.dir is not None:
            self.dir.mkdir(parents=True, exist_ok=True)
            if tensorboard:
                from torch.utils.tensorboard import SummaryWriter

                self._writer = SummaryWriter(str(self.dir))

    def log(self, step: int, metrics: dict[str, float]) -> None:
        if self.dir is None:
            return
        row = {"step": step, **{f"train/{k}": float(v) for k, v in metrics.items()}}
        if self._csv is None:
            self._fields = list(row)
            self._file = open(self.dir / "metrics.csv", "a", newline="")
            self._csv = csv.DictWriter(self._file, fieldnames=self._fields, extrasaction="ignore")
            if self._file.tell() == 0:
                self._csv.writeheader()
        self._csv.writerow(row)
        self._file.flush()
        if self._writer is not None:
            for k, v in row.items():
                if k != "step":
                    self._writer.add_scalar(k, v, step)

    def close(self) -> None:
        if self._csv is not None:
            self._file.close()
        if self._writer is not None:
            self._writer.close()
