"""Type and range checks of the training settings, run by ``tdflow.train`` before any work starts.

The ranges are declared at the fields of :class:`~tdflow.config.TrainConfig`,
:class:`~tdflow.models.vector_field.NetConfig` and the methods' configs (``configbase.ranged``) and checked by
the one generic :func:`~tdflow.configbase.check_fields`; this module adds the few rules across fields. Each
check raises :class:`~tdflow.errors.TdflowError` with one line naming the config, the field and the value. The
checks look at types strictly: ``steps=2.5``, ``steps="10"`` or ``steps=True`` are refused rather than coerced
(numpy integers and floats are accepted, since they come out of arrays and sweeps). ``check_int``,
``check_number``, ``check_bool`` and ``check_widths`` live in :mod:`tdflow.configbase` and are re-exported here.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from tdflow.config import TrainConfig
from tdflow.configbase import check_bool, check_fields, check_int, check_number, check_widths
from tdflow.errors import TdflowError
from tdflow.models.vector_field import NetConfig
from tdflow.training.checkpoint import check_dir_target, check_file_target

__all__ = ["check_bool", "check_int", "check_number", "check_widths", "validate_checkpoint_target",
           "validate_log_dir", "validate_method_config", "validate_net_config", "validate_train_config"]


def validate_net_config(net: Any) -> None:
    """The ranges declared at :class:`NetConfig`'s fields, and an even ``time_freq_dim`` (sines and cosines)."""
    if not isinstance(net, NetConfig):
        raise TdflowError(f"net must be a NetConfig, got {type(net).__name__}")
    check_fields(net)
    if net.time_freq_dim % 2:
        raise TdflowError(f"NetConfig.time_freq_dim must be a positive even integer, got {net.time_freq_dim!r}")


def validate_train_config(cfg: TrainConfig) -> None:
    """The ranges declared at :class:`TrainConfig`'s fields (and its ``net``'s); ``amp`` is checked by
    ``training.precision``."""
    check_fields(cfg)
    validate_net_config(cfg.net)


def validate_method_config(mcfg: Any) -> None:
    """The ranges declared at a method's config dataclass (:func:`~tdflow.configbase.check_fields`: every
    ``int`` field a positive integer unless declared otherwise, every ``float`` field a finite number, every
    ``str`` field a string, ``None`` where the field allows it), and ``beta_min < beta_max`` where it has both."""
    if not dataclasses.is_dataclass(mcfg) or isinstance(mcfg, type):
        return
    check_fields(mcfg)
    lo, hi = getattr(mcfg, "beta_min", None), getattr(mcfg, "beta_max", None)
    if lo is not None and hi is not None and not lo < hi:
        raise TdflowError(f"{type(mcfg).__name__}: beta_min must be below beta_max, got {lo!r} and {hi!r}")


def validate_checkpoint_target(checkpoint: Any, cfg: TrainConfig) -> None:
    """Refuse, before training, a checkpoint setting that could only fail after it: ``checkpoint_every``
    without a path, a path that is a folder, or a path under a file."""
    if checkpoint is None:
        if cfg.checkpoint_every:
            raise TdflowError(f"checkpoint_every={cfg.checkpoint_every} needs a checkpoint path "
                              f"(pass checkpoint=...)")
        return
    check_file_target(checkpoint, "checkpoint")


def validate_log_dir(log_dir: Any) -> None:
    """Refuse, before training, a ``log_dir`` that is a file or lies under one."""
    if log_dir is not None:
        check_dir_target(log_dir, "log_dir")
