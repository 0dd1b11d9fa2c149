"""FB hyper-parameters (frozen dataclass) and the named presets per domain.

``paper`` is the spec's Table 8 (Farebrother et al. 2025, App. C.4, "mostly from Pirotta et al. 2024")
for the optimisation settings; the network widths, which that paper does not give, are the FB networks
of Touati et al. 2023 / Pirotta et al. 2024 as we read them (see ``docs/fb.md``). ``cpu`` is the same
algorithm sized from measured step costs to train the maze in about 5-10 minutes on one core of the
project machine. ``tiny`` is for the tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from tdflow.configbase import FrozenConfig
from tdflow.errors import TdflowError, check_gamma

REDUCTIONS = ("min", "mean")


@dataclass(frozen=True)
class FBConfig(FrozenConfig):
    """Forward-Backward pre-training settings (Table 8 names in the comments)."""

    z_dim: int = 100  # embedding dim d; z lives on the sphere of radius sqrt(d)
    steps: int = 3_000_000  # gradient steps
    batch_size: int = 1024
    gamma: float = 0.98  # discount gamma (FB)
    lr_f: float = 1e-4  # Adam LR of the forward ensemble
    lr_b: float = 1e-4  # Adam LR of the backward net
    lr_actor: float = 1e-4  # Adam LR of pi
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    tau: float = 0.01  # target EMA rate, 1 - 0.99
    ortho_coef: float = 1.0  # orthonormality loss coefficient
    goal_prob: float = 0.0  # embedding-prior goal prob.: fraction of training z = B(s) of dataset states
    policy_noise: float = 0.2  # TD3 target policy noise std
    noise_clip: float = 0.3  # TD3 target policy clipping
    policy_update_freq: int = 1  # actor step every this many FB steps
    num_forward: int = 2  # forward heads in the ensemble
    actor_reduction: str = "min"  # ensemble reduction of F^T z for the actor ("min" = mean - std for 2 heads)
    target_reduction: str = "mean"  # reduction of the target M-bar (FB-CPR line: no target pessimism)
    forward_hidden: int = 1024  # F: width of the two input branches and of the trunk
    forward_feature: int = 512  # F: output width of each input branch (phi(s, a), phi(s, z))
    backward_hidden: tuple[int, ...] = (256, 256)  # B: hidden widths
    actor_hidden: int = 1024
    actor_feature: int = 512
    reward_samples: int = 250_000  # reward-labelled samples for w_r (capped by the dataset size)
    normalize_obs: bool = True
    # bf16 autocast of the network forward passes: True, False or "auto" (bf16 where the hardware runs it
    # faster: training.precision.resolve_amp, as for TrainConfig.amp; the model's meta["amp_resolved"] says)
    bf16: bool | str = "auto"

    def __post_init__(self) -> None:
        check_gamma(self.gamma)
        for name in ("z_dim", "steps", "batch_size", "policy_update_freq", "num_forward", "forward_hidden",
                     "forward_feature", "actor_hidden", "actor_feature", "reward_samples"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise TdflowError(f"FBConfig.{name} must be a positive integer, got {v!r}")
        if self.batch_size < 2:
            raise TdflowError(f"FBConfig.batch_size must be >= 2 (the loss needs off-diagonal pairs), "
                              f"got {self.batch_size}")
        try:
            hidden = tuple(int(h) for h in self.backward_hidden)
        except (TypeError, ValueError):
            raise TdflowError(f"FBConfig.backward_hidden must be widths, got {self.backward_hidden!r}") \
                from None
        if not hidden or min(hidden) < 1:
            raise TdflowError(f"FBConfig.backward_hidden must be positive widths, "
                              f"got {self.backward_hidden!r}")
        object.__setattr__(self, "backward_hidden", hidden)
        object.__setattr__(self, "adam_betas", tuple(float(b) for b in self.adam_betas))
        for name in ("lr_f", "lr_b", "lr_actor", "tau"):
            v = getattr(self, name)
            if not 0.0 < float(v) <= 1.0:
                raise TdflowError(f"FBConfig.{name} must lie in (0, 1], got {v!r}")
        if not 0.0 <= float(self.goal_prob) <= 1.0:
            raise TdflowError(f"FBConfig.goal_prob must lie in [0, 1], got {self.goal_prob!r}")
        for name in ("policy_noise", "noise_clip", "ortho_coef"):
            if float(getattr(self, name)) < 0.0:
                raise TdflowError(f"FBConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.bf16 not in (True, False, "auto") or not isinstance(self.bf16, (bool, str)):
            raise TdflowError(f"FBConfig.bf16 must be true, false or 'auto', got {self.bf16!r}")
        for name in ("actor_reduction", "target_reduction"):
            if getattr(self, name) not in REDUCTIONS:
                raise TdflowError(f"FBConfig.{name} must be one of {', '.join(REDUCTIONS)}, "
                                  f"got {getattr(self, name)!r}")


# Table 8 per domain. The maze learning rates (F 1e-4, B 1e-6, pi 1e-6) are as the spec's table
# reads; they look like an extraction slip but are kept, since the brief asks for Table 8 exactly.
_PAPER: dict[str, FBConfig] = {
    "walker": FBConfig(z_dim=100, batch_size=2048, steps=3_000_000, gamma=0.98),
    "cheetah": FBConfig(z_dim=50, batch_size=1024, steps=3_000_000, gamma=0.98),
    "quadruped": FBConfig(z_dim=50, batch_size=2048, steps=3_000_000, gamma=0.98),
    "maze": FBConfig(z_dim=100, batch_size=1024, steps=5_000_000, gamma=0.99, lr_b=1e-6, lr_actor=1e-6,
                     goal_prob=0.5),
}

# cpu: the same losses, z prior, noise, EMA, ortho coefficient, gamma and d per domain; smaller nets and
# batch, 24k steps and LR 1e-3 for every net (the maze's 1e-6 cannot move B or pi in 1e4 steps). Sized
# from step costs measured on one core of the project machine and chosen on validation episodes
# (env seeds 5000..) among the runs in docs/fb.md, "Measured".
_CPU_SCALE: dict[str, Any] = dict(steps=24_000, batch_size=256, forward_hidden=128, forward_feature=64,
                                  backward_hidden=(256, 256), actor_hidden=128, actor_feature=64,
                                  lr_f=1e-3, lr_b=1e-3, lr_actor=1e-3)
_CPU: dict[str, FBConfig] = {d: c.replace(**_CPU_SCALE) for d, c in _PAPER.items()}

# tiny: seconds, for tests (same algorithm, d = 16).
_TINY_SCALE: dict[str, Any] = dict(z_dim=16, steps=200, batch_size=64, forward_hidden=32, forward_feature=16,
                                   backward_hidden=(32,), actor_hidden=32, actor_feature=16, lr_f=1e-3,
                                   lr_b=1e-3, lr_actor=1e-3, reward_samples=10_000)
_TINY: dict[str, FBConfig] = {d: c.replace(**_TINY_SCALE) for d, c in _PAPER.items()}

PRESETS: dict[str, dict[str, FBConfig]] = {"paper": _PAPER, "cpu": _CPU, "tiny": _TINY}


def get_fb_preset(domain: str, name: str = "cpu", **overrides: Any) -> FBConfig:
    """The named preset of ``domain`` (maze, walker, cheetah, quadruped) with ``overrides`` applied."""
    if name not in PRESETS:
        raise TdflowError(f"unknown FB preset {name!r}; choose from {', '.join(PRESETS)}")
    if domain not in PRESETS[name]:
        raise TdflowError(f"FB preset {name!r}: unknown domain {domain!r}; "
                          f"choose from {', '.join(PRESETS[name])}")
    return PRESETS[name][domain].replace(**overrides)
