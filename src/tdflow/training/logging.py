"""Metric logging to CSV and TensorBoard, with ``train/`` prefixes."""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter


class Logger:
    """Rows of scalars to ``<dir>/metrics.csv`` and to a TensorBoard event file in ``<dir>``.

    ``start(step)`` opens the log for a run that begins at ``step``: rows a crashed or interrupted earlier
    run wrote after that step are dropped from the CSV (TensorBoard purges them through ``purge_step``), so a
    resumed run's curve has each step once, and a run that starts over (step 0) starts a fresh CSV.
    """

    def __init__(self, log_dir: str | os.PathLike | None, tensorboard: bool = True):
        self.dir = Path(log_dir) if log_dir is not None else None
        self.tensorboard = tensorboard
        self._csv: csv.DictWriter[str] | None = None
        self._writer: SummaryWriter | None = None
        self._fields: list[str] | None = None
        self._start: int | None = None

    def start(self, step: int = 0) -> None:
        if self.dir is None or self._start is not None:
            return
        self._start = step
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.dir / "metrics.csv"
        if path.is_file():
            kept: list[str] = []
            if step > 0:
                with open(path, newline="") as f:
                    lines = f.read().splitlines(keepends=True)
                # A CSV from an earlier run: keep its header and its rows up to ``step``.
                kept = lines[:1] + [ln for ln in lines[1:] if ln.split(",", 1)[0].isdigit()
                                    and int(ln.split(",", 1)[0]) <= step]
            tmp = path.with_name(".metrics.csv.tmp")
            tmp.write_text("".join(kept))
            tmp.replace(path)
        if self.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step: TensorBoard discards earlier files' events at steps >= it.
            self._writer = SummaryWriter(str(self.dir), purge_step=step + 1)

    def log(self, step: int, metrics: dict[str, float]) -> None:
        if self.dir is None:
            return
        self.start(0)  # no-op once started
        row = {"step": step, **{f"train/{k}": float(v) for k, v in metrics.items()}}
        if self._csv is None:
            self._fields = list(row)
            # Kept open across log() calls; close() closes it.
            self._file = open(self.dir / "metrics.csv", "a", newline="")  # noqa: SIM115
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
            self._csv = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None
