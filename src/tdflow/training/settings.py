"""The check every command's ``--set FIELD=VALUE`` goes through: the one ``tdflow.train`` makes at its door.

``check_settings(preset, method, overrides)`` routes each override to the train, network or method config with
:func:`tdflow.config.apply_overrides` (an unknown field is one line naming the valid ones) and checks the result
with :mod:`tdflow.validation` and the precision check (a value out of range is one line naming the field), before
any work is done.
"""

from __future__ import annotations

from typing import Any

from tdflow.config import TrainConfig, apply_overrides, get_preset
from tdflow.methods import get_method
from tdflow.training.precision import check_amp
from tdflow.validation import validate_method_config, validate_train_config


def check_settings(preset: str, method: str, overrides: dict[str, Any]) -> tuple[TrainConfig, Any]:
    """The train and method configs of ``method`` under GHM ``preset`` and ``overrides``, checked."""
    cfg, mcfg = apply_overrides(get_preset(preset), get_method(method).config_cls(), dict(overrides))
    validate_train_config(cfg)
    validate_method_config(mcfg)
    check_amp(cfg.amp)
    return cfg, mcfg
