"""Type and range checks of the training settings, run by ``tdflow.train`` before any work starts.

Each check raises :class:`~tdflow.errors.TdflowError` with one line naming the field and the value. The
checks look at types strictly: ``steps=2.5``, ``steps="10"`` or ``steps=True`` are refused rather than coerced
(numpy integers and floats are accepted, since they come out of arrays and sweeps).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from typing import Any

from tdflow.config import LR_SCHEDULES, TrainConfig
from tdflow.errors import TdflowError
from tdflow.models.vector_field import NetConfig
from tdflow.training.checkpoint import check_dir_target, check_file_target


def check_int(name: str, value: Any, minimum: int = 1) -> int:
    """``value`` as an int if it is an integer (not a bool) ``>= minimum``, else raise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TdflowError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise TdflowError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_number(name: str, value: Any, lo: float = -math.inf, hi: float = math.inf, *,
                 lo_open: bool = False, hi_open: bool = False) -> float:
    """``value`` as a float if it is a finite real number (not a bool, not a string) in the interval
    ``lo .. hi`` (each end open or closed), else raise."""
    if hi == math.inf:
        what = "be a finite number" + ("" if lo == -math.inf else f" {'>' if lo_open else '>='} {lo:g}")
    else:
        what = f"lie in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TdflowError(f"{name} must {what}, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise TdflowError(f"{name} must {what}, got {value!r}")
    if v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
        raise TdflowError(f"{name} must {what}, got {value!r}")
    return v


def check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise TdflowError(f"{name} must be True or False, got {value!r}")
    return value


def check_widths(name: str, value: Any) -> tuple[int, ...]:
    """A non-empty tuple (or list) of positive ints."""
    if not isinstance(value, (tuple, list)) or len(value) == 0:
        raise TdflowError(f"{name} must be a non-empty tuple of positive integers, got {value!r}")
    for w in value:
        if isinstance(w, bool) or not isinstance(w, numbers.Integral) or w < 1:
            raise TdflowError(f"{name} must be a non-empty tuple of positive integers, got {value!r}")
    return tuple(int(w) for w in value)


def validate_net_config(net: Any) -> None:
    if not isinstance(net, NetConfig):
        raise TdflowError(f"net must be a NetConfig, got {type(net).__name__}")
    for name in ("widths", "cond_widths", "time_widths"):
        check_widths(name, getattr(net, name))
    tf = check_int("time_freq_dim", net.time_freq_dim)
    if tf % 2:
        raise TdflowError(f"time_freq_dim must be a positive even integer, got {net.time_freq_dim!r}")
    check_int("x_fourier", net.x_fourier, minimum=0)
    check_number("x_fourier_scale", net.x_fourier_scale, 0.0, lo_open=True)


def validate_train_config(cfg: TrainConfig) -> None:
    """Every field of ``cfg`` (and its ``net``) in range; ``amp`` is checked by ``training.precision``."""
    check_int("steps", cfg.steps)
    check_int("batch_size", cfg.batch_size)
    check_number("lr", cfg.lr, 0.0)  # 0 freezes the online weights (a test of the averages uses it)
    check_number("weight_decay", cfg.weight_decay, 0.0)
    if not isinstance(cfg.adam_betas, (tuple, list)) or len(cfg.adam_betas) != 2:
        raise TdflowError(f"adam_betas must be a pair of numbers that lie in [0, 1), got {cfg.adam_betas!r}")
    for i, b in enumerate(cfg.adam_betas):
        check_number(f"adam_betas[{i}]", b, 0.0, 1.0, hi_open=True)
    check_number("adam_eps", cfg.adam_eps, 0.0, lo_open=True)
    if cfg.ema is not None:
        check_number("ema", cfg.ema, 0.0, 1.0, lo_open=True)
    if cfg.ema_final is not None:
        check_number("ema_final", cfg.ema_final, 0.0, 1.0, lo_open=True)
    if cfg.sample_ema is not None:
        check_number("sample_ema", cfg.sample_ema, 0.0, 1.0, lo_open=True)
    check_bool("compile", cfg.compile)
    check_bool("normalize", cfg.normalize)
    if not isinstance(cfg.lr_schedule, str) or cfg.lr_schedule not in LR_SCHEDULES:
        raise TdflowError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {cfg.lr_schedule!r}")
    check_number("lr_warmup", cfg.lr_warmup, 0.0, 1.0, hi_open=True)
    check_number("lr_final", cfg.lr_final, 0.0, 1.0)
    check_number("horizon_warmup", cfg.horizon_warmup, 0.0, 1.0)
    check_number("gamma_start", cfg.gamma_start, 0.0, 1.0, lo_open=True, hi_open=True)
    check_int("log_every", cfg.log_every)
    check_int("checkpoint_every", cfg.checkpoint_every, minimum=0)
    validate_net_config(cfg.net)


# Ranges beyond "a positive int / a finite float" for the fields of the methods' configs, by field name.
_METHOD_RANGES: dict[str, dict[str, Any]] = {
    "beta_min": {"lo": 0.0, "lo_open": True},
    "beta_max": {"lo": 0.0, "lo_open": True},
    "clip_x0": {"lo": 0.0, "lo_open": True},
    "time_power": {"lo": 0.0, "lo_open": True},
    "penalty_start": {"lo": 0.0},
    "penalty_end": {"lo": 0.0},
    "beta2_start": {"lo": 0.0, "hi": 1.0, "hi_open": True},
    "beta2_end": {"lo": 0.0, "hi": 1.0, "hi_open": True},
    "beta": {"lo": 0.0},
}


def validate_method_config(mcfg: Any) -> None:
    """Generic checks of a method's config dataclass: every ``int`` field is a positive integer (ODE, DDIM and
    likelihood steps, noise levels), every ``float`` field a finite number (in ``_METHOD_RANGES`` where
    listed; ``None`` where the field allows it), every ``str`` field a string."""
    if not dataclasses.is_dataclass(mcfg):
        return
    hints = typing.get_type_hints(type(mcfg))
    for f in dataclasses.fields(mcfg):
        value, hint = getattr(mcfg, f.name), hints.get(f.name)
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            continue
        base = next((a for a in args if a is not type(None)), hint) if args else hint
        if base is int:
            check_int(f.name, value)
        elif base is float:
            check_number(f.name, value, **_METHOD_RANGES.get(f.name, {}))
        elif base is str and not isinstance(value, str):
            raise TdflowError(f"{f.name} must be a string, got {value!r}")
    lo, hi = getattr(mcfg, "beta_min", None), getattr(mcfg, "beta_max", None)
    if lo is not None and hi is not None and not lo < hi:
        raise TdflowError(f"beta_min must be below beta_max, got {lo!r} and {hi!r}")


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
