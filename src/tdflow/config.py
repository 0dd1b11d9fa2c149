"""Typed, frozen training configuration and the named presets.

``tdflow.train(..., preset=NAME, **overrides)`` starts from a preset and replaces fields by name; a
field can belong to :class:`TrainConfig`, to :class:`~tdflow.models.vector_field.NetConfig`, or to the
method's own config (e.g. ``path="cosine"`` for the flow methods, ``beta=0.5`` for the VAE).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from tdflow.configbase import ranged
from tdflow.errors import TdflowError
from tdflow.models.vector_field import NetConfig

LR_SCHEDULES: tuple[str, ...] = ("constant", "cosine")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings shared by every method (Algorithm 1, Table 5). Each field's range is declared
    at the field (``configbase.ranged``) and checked when ``tdflow.train`` starts (``validation``), not here."""

    steps: int = ranged(20_000)
    batch_size: int = ranged(256)
    lr: float = ranged(3e-4, lo=0.0)
    """0 freezes the online weights (a test of the averages uses it)."""
    weight_decay: float = ranged(1e-3, lo=0.0)
    adam_betas: tuple[float, float] = ranged((0.9, 0.999), lo=0.0, hi=1.0, hi_open=True)
    adam_eps: float = ranged(1e-4, lo=0.0, lo_open=True)
    ema: float | None = ranged(None, lo=0.0, hi=1.0, lo_open=True)
    """Target-network rate ``1 - zeta``. ``None`` = :func:`auto_ema` (tied to ``steps`` and ``gamma``)."""
    ema_final: float | None = ranged(None, lo=0.0, hi=1.0, lo_open=True)
    """Target-rate decay: the rate falls geometrically from ``ema`` at the first step to ``ema_final`` at the
    last (:func:`ema_factor`); ``None`` keeps it constant. Fast early turnovers, precise late fits."""
    amp: str = "auto"
    """``"none"`` (fp32), ``"bf16"`` (autocast of the forward passes; master weights stay fp32) or ``"auto"``:
    bf16 where the hardware runs it faster (CUDA with bf16 support; a CPU whose bf16 matmuls beat fp32 by
    >= 1.2x in a start-up probe), else fp32. ``tdflow.train`` resolves it (``training.precision``) and saves
    the resolved value as ``meta["amp_resolved"]``; see docs/performance.md."""
    compile: bool = False
    """``torch.compile`` the networks the training losses call (online and target, ``dynamic=False``; the
    GAN's targets only); the GHM returned by ``tdflow.train`` stays uncompiled. Fuses each block's
    elementwise chain (LayerNorm, FiLM, mish). A one-off compilation (~30-50 s on this CPU); on CPU it
    needs a C++ compiler, else training falls back to eager with a warning. See docs/performance.md."""
    normalize: bool = True
    """Standardise states per dimension with the data's mean/std (§9 item 17); undone on output."""
    lr_schedule: str = ranged("constant", choices=LR_SCHEDULES)
    """``"constant"`` or ``"cosine"``: after ``lr_warmup`` the rate decays as a half cosine from ``lr`` to
    ``lr_final * lr`` at the last step (see docs/methods.md for what it measured)."""
    lr_warmup: float = ranged(0.0, lo=0.0, hi=1.0, hi_open=True)
    """Fraction of the steps over which the rate rises linearly from ``lr / (warm-up steps)`` to ``lr``."""
    lr_final: float = ranged(0.0, lo=0.0, hi=1.0)
    """With ``lr_schedule="cosine"``: the last step's rate as a fraction of ``lr``."""
    sample_ema: float | None = ranged(None, lo=0.0, hi=1.0, lo_open=True)
    """Rate of a Polyak average of the online weights, kept beside the target network and used by the
    returned GHM for sampling and densities (``None``: the online weights themselves). The TD target keeps
    its own rate ``ema``; this average never feeds back into training."""
    horizon_warmup: float = ranged(0.0, lo=0.0, hi=1.0)
    """Horizon curriculum: over this fraction of the steps the training discount ``gamma_t`` grows so that
    the effective horizon ``1/(1-gamma_t)`` rises linearly from ``1/(1-gamma_start)`` to ``1/(1-gamma)``
    (0 = off, train at ``gamma`` throughout). gamma-models burn in faster at a short horizon."""
    gamma_start: float = ranged(0.9, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    log_every: int = ranged(200)
    checkpoint_every: int = ranged(0, lo=0)
    """Save a checkpoint every N steps (0 = only at the end) when a checkpoint path is given."""
    net: NetConfig = field(default_factory=NetConfig)


def lr_factor(schedule: str, step: int, steps: int, warmup: float, final: float) -> float:
    """Multiplier of ``TrainConfig.lr`` at ``step`` (0-based) of ``steps``: linear warm-up over the first
    ``warmup * steps`` steps, then constant or a half-cosine decay to ``final``."""
    n_warm = int(round(warmup * steps))
    if step < n_warm:
        return (step + 1) / n_warm
    if schedule == "constant":
        return 1.0
    q = (step - n_warm) / max(1, steps - 1 - n_warm)
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, q)))


def ema_at(ema: float, ema_final: float | None, step: int, steps: int) -> float:
    """Target rate at ``step`` (0-based) of ``steps``: ``ema`` throughout, or with ``ema_final`` the geometric
    interpolation ``ema * (ema_final / ema) ** (step / (steps - 1))`` (equal ratios per step, so the number of
    target turnovers ``sum(rate)`` is spread evenly in log-rate)."""
    if ema_final is None or steps <= 1:
        return ema
    q = min(1.0, step / (steps - 1))
    return float(ema * (ema_final / ema) ** q)


def auto_ema(gamma: float, steps: int, turnovers_per_horizon: float = 6.0,
             lo: float = 1e-3, hi: float = 0.05) -> float:
    """Target rate such that the target network turns over ``turnovers_per_horizon`` times per unit of
    effective horizon ``1/(1-gamma)``: ``ema = k / ((1-gamma) steps)``, clipped to ``[lo, hi]``.

    Why: the Bellman iteration contracts by ``gamma`` per target turnover, and one turnover takes about
    ``1/ema`` steps, so the number of iterations that a run performs is ``steps * ema``; reaching a fixed
    accuracy needs a number of turnovers proportional to the horizon. The paper's 3M steps x 1e-3 =
    3,000 turnovers at gamma = 0.99 is 30 per horizon unit; short CPU runs cannot afford that many
    steps, so they take fewer, faster turnovers (see docs/methods.md for the measurement).
    """
    return float(min(hi, max(lo, turnovers_per_horizon / ((1.0 - gamma) * steps))))


SMALL_NET = NetConfig(widths=(128, 128, 128), cond_widths=(128, 128), time_freq_dim=64, time_widths=(64, 64))
TINY_NET = NetConfig(widths=(64, 64), cond_widths=(64,), time_freq_dim=32, time_widths=(32,))

PRESETS: dict[str, TrainConfig] = {
    # The paper's single-policy settings (Table 5): for a GPU.
    "paper": TrainConfig(steps=3_000_000, batch_size=1024, lr=1e-4, weight_decay=1e-3, ema=1e-3),
    # Multi-policy (policy-conditioned) settings of Table 5.
    "paper-multi": TrainConfig(steps=8_000_000, batch_size=1024, lr=1e-4, weight_decay=1e-2, ema=1e-4,
                               net=NetConfig(widths=(1024,) * 3, cond_widths=(1024,) * 3)),
    # Same algorithm scaled for 2 CPU cores: minutes, not days.
    "cpu": TrainConfig(steps=20_000, batch_size=256, lr=3e-4, net=SMALL_NET),
    # For unit and smoke tests only.
    "tiny": TrainConfig(steps=200, batch_size=64, lr=1e-3, net=TINY_NET, log_every=50),
}


def get_preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise TdflowError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return PRESETS[name]


def field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def apply_overrides(train: TrainConfig, method_cfg: Any, overrides: dict[str, Any]) -> tuple[TrainConfig, Any]:
    """Route each override to the train, net or method config that has a field of that name."""
    t_fields, n_fields = field_names(TrainConfig) - {"net"}, field_names(NetConfig)
    m_fields = field_names(type(method_cfg)) if dataclasses.is_dataclass(method_cfg) else set()
    t_kw: dict[str, Any] = {}
    n_kw: dict[str, Any] = {}
    m_kw: dict[str, Any] = {}
    for k, v in overrides.items():
        if k in m_fields:
            m_kw[k] = v
        elif k in t_fields:
            t_kw[k] = v
        elif k in n_fields:
            n_kw[k] = tuple(v) if isinstance(v, list) else v
        else:
            valid = ", ".join(sorted(t_fields | n_fields | m_fields))
            raise TdflowError(f"unknown override {k!r}; valid names: {valid}")
    if n_kw:
        t_kw["net"] = dataclasses.replace(train.net, **n_kw)
    return dataclasses.replace(train, **t_kw), dataclasses.replace(method_cfg, **m_kw) if m_kw else method_cfg
