"""One metric logger for every training loop: CSV always, TensorBoard by default, Weights & Biases when asked.

GHM training (the Trainer), TD3, FB, the RND explorer and the one-step dynamics model all write their curves
through :class:`Logger`, as rows ``step, train/<name>, ...`` in ``<dir>/metrics.csv`` (docs/logging.md).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tdflow.cliargs import out_dir
from tdflow.errors import TdflowError

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

WANDB_ENV_VAR = "TDFLOW_WANDB_PROJECT"
"""Asks for W&B in every logger with a folder when set to a project name (also how ``--wandb`` reaches a run)."""

CSV_NAME = "metrics.csv"


def _import_wandb(project: str) -> Any:
    try:
        return importlib.import_module("wandb")
    except ImportError:
        raise TdflowError(f"W&B logging was asked for (project {project!r}) but the wandb package is not "
                          "installed: pip install 'tdflow[wandb]', or drop --wandb / "
                          f"{WANDB_ENV_VAR}") from None


class Logger:
    """Rows of scalars to ``<dir>/metrics.csv``, a TensorBoard event file in ``<dir>`` and, when asked, a W&B run.

    Every metric name gets the ``prefix`` (``train/``); the CSV's first column is ``step``. A row with a metric
    the earlier rows lacked widens the CSV (the file is rewritten once with the new column; earlier rows leave
    it empty), so a loop whose metrics appear late (an actor updated every other step) loses nothing.

    ``start(step)`` opens the log for a run that begins at ``step``: rows a crashed or interrupted earlier
    run wrote after that step are dropped from the CSV (TensorBoard purges them through ``purge_step``), so a
    resumed run's curve has each step once, and a run that starts over (step 0) starts a fresh CSV.

    Args:
        log_dir: the folder; ``None`` logs nothing (unless ``wandb`` is given: then W&B only).
        tensorboard: also write a TensorBoard event file.
        wandb: a W&B project name to log to as well; ``None`` reads ``$TDFLOW_WANDB_PROJECT`` when a folder is
            given. The wandb package must then be installed (else a one-line TdflowError, before any
            training). ``WANDB_MODE=offline`` keeps the run on disk (under ``<dir>/wandb``) for a later
            ``wandb sync``.
        name: the W&B run name (default: the folder's name). config: the run's settings, for W&B.
    """

    def __init__(self, log_dir: str | os.PathLike | None, tensorboard: bool = True, wandb: str | None = None,
                 name: str | None = None, config: Mapping[str, Any] | None = None, prefix: str = "train/"):
        self.dir = Path(log_dir) if log_dir is not None else None
        self.tensorboard = tensorboard
        self.prefix = prefix
        if wandb is None and self.dir is not None:
            wandb = os.environ.get(WANDB_ENV_VAR) or None
        self.wandb_project = wandb
        self.name = name if name is not None else (self.dir.name if self.dir is not None else None)
        self.config = dict(config) if config is not None else None
        self._wandb_module = _import_wandb(wandb) if wandb else None
        self._wandb_run: Any = None
        self._file: Any = None
        self._csv: csv.DictWriter[str] | None = None
        self._writer: SummaryWriter | None = None
        self._fields: list[str] | None = None
        self._start: int | None = None

    @property
    def enabled(self) -> bool:
        return self.dir is not None or self._wandb_module is not None

    def start(self, step: int = 0) -> None:
        if not self.enabled or self._start is not None:
            return
        self._start = step
        if self.dir is not None:
            self.dir.mkdir(parents=True, exist_ok=True)
            path = self.dir / CSV_NAME
            if path.is_file():
                kept: list[str] = []
                if step > 0:
                    with open(path, newline="") as f:
                        lines = f.read().splitlines(keepends=True)
                    # A CSV from an earlier run: keep its header and its rows up to ``step``.
                    kept = lines[:1] + [ln for ln in lines[1:] if ln.split(",", 1)[0].isdigit()
                                        and int(ln.split(",", 1)[0]) <= step]
                tmp = path.with_name(f".{CSV_NAME}.tmp")
                tmp.write_text("".join(kept))
                tmp.replace(path)
            if self.tensorboard:
                # start-up cost: tensorboard loads slowly and only logging with --tensorboard needs it
                from torch.utils.tensorboard import SummaryWriter

                # purge_step: TensorBoard discards earlier files' events at steps >= it.
                self._writer = SummaryWriter(str(self.dir), purge_step=step + 1)
        if self._wandb_module is not None:
            kw: dict[str, Any] = dict(project=self.wandb_project, name=self.name, config=self.config,
                                      reinit="create_new")
            if self.dir is not None:
                kw["dir"] = str(self.dir)
            self._wandb_run = self._wandb_module.init(**kw)

    def log(self, step: int, metrics: Mapping[str, Any]) -> None:
        """One row: ``metrics`` (numbers or 0-d tensors) at ``step``."""
        if not self.enabled:
            return
        self.start(0)  # no-op once started
        values = {f"{self.prefix}{k}": float(v) for k, v in metrics.items()}
        if self.dir is not None:
            self._write_csv({"step": int(step), **values})
        if self._writer is not None:
            for k, v in values.items():
                self._writer.add_scalar(k, v, step)
        if self._wandb_run is not None:
            self._wandb_run.log(values, step=int(step))

    def _write_csv(self, row: dict[str, float | int]) -> None:
        assert self.dir is not None
        path = self.dir / CSV_NAME
        if self._fields is None:
            self._fields = _header(path)  # a resumed run's kept rows come with their header
            if not self._fields:
                self._fields = list(row)
                with open(path, "w", newline="") as f:
                    csv.writer(f).writerow(self._fields)
        new = [k for k in row if k not in self._fields]
        if new:
            self._widen(path, new)
        if self._csv is None:
            # Kept open across log() calls; close() closes it.
            self._file = open(path, "a", newline="")  # noqa: SIM115
            self._csv = csv.DictWriter(self._file, fieldnames=self._fields, extrasaction="ignore")
        self._csv.writerow(row)
        self._file.flush()

    def _widen(self, path: Path, new: list[str]) -> None:
        """Rewrite the CSV with the columns ``new`` added (earlier rows leave them empty)."""
        assert self._fields is not None
        if self._file is not None and not self._file.closed:
            self._file.close()
        self._csv = None
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        self._fields = self._fields + new
        tmp = path.with_name(f".{CSV_NAME}.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._fields)
            w.writeheader()
            w.writerows(rows)
        tmp.replace(path)

    def close(self) -> None:
        if self._file is not None and not self._file.closed:
            self._file.close()
        self._csv = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._wandb_run is not None:
            self._wandb_run.finish()
            self._wandb_run = None

    def __enter__(self) -> Logger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _header(path: Path) -> list[str]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return next(csv.reader(f), [])


def make_logger(log_dir: str | os.PathLike | None = None, logger: Logger | None = None, **kwargs: Any) -> Logger:
    """The logger a training loop writes through: ``logger`` if given, else ``Logger(log_dir, **kwargs)``."""
    return logger if logger is not None else Logger(log_dir, **kwargs)


def add_logging_arguments(parser: argparse.ArgumentParser, default: str) -> None:
    """``--log-dir`` and ``--wandb`` for a training command (``default``: where its logs go without --log-dir)."""
    parser.add_argument("--log-dir", type=out_dir, default=None,
                        help=f"training curves: metrics.csv and a TensorBoard event file (default {default})")
    parser.add_argument("--wandb", default=None, metavar="PROJECT",
                        help=f"also log to this Weights & Biases project (needs the wandb extra; "
                        f"WANDB_MODE=offline keeps the run on disk; default ${WANDB_ENV_VAR} if set)")


def log_dir_beside(out_file: str | os.PathLike) -> Path:
    """Where a command that writes one model file puts its curves by default: ``<folder>/logs/<file stem>``."""
    p = Path(out_file)
    return p.parent / "logs" / p.stem
