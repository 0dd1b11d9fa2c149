"""FB hyper-parameters (frozen dataclass) and the named presets per domain.

``paper`` is the spec's Table 8 (Farebrother et al. 2025, App. C.4, "mostly from Pirotta et al. 2024")
for the optimisation settings; the network widths, which that paper does not give, are the FB networks
of Touati et al. 2023 / Pirotta et al. 2024 as we read them (see ``docs/fb.md``). ``cpu`` is the same
algorithm sized from measured step costs to train on one core of the project machine: DMC in ~10 minutes
(24k steps, 128-wide F and pi, batch 256), the point mazes in about 90 minutes (72k steps, 256 wide, batch
512, the model an average of the last 24k steps). ``tiny`` is for the tests.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from tdflow.configbase import FrozenConfig, ranged
from tdflow.envs.ogbench import DOMAINS as OGBENCH_DOMAINS
from tdflow.errors import TdflowError

REDUCTIONS = ("min", "mean")


@dataclass(frozen=True)
class FBConfig(FrozenConfig):
    """Forward-Backward pre-training settings (Table 8 names in the comments)."""

    z_dim: int = ranged(100)  # embedding dim d; z lives on the sphere of radius sqrt(d)
    steps: int = ranged(3_000_000)  # gradient steps
    batch_size: int = ranged(1024, lo=2)  # >= 2: the loss needs off-diagonal pairs
    gamma: float = ranged(0.98, lo=0.0, hi=1.0, lo_open=True, hi_open=True)  # discount gamma (FB)
    lr_f: float = ranged(1e-4, lo=0.0, hi=1.0, lo_open=True)  # Adam LR of the forward ensemble
    lr_b: float = ranged(1e-4, lo=0.0, hi=1.0, lo_open=True)  # Adam LR of the backward net
    lr_actor: float = ranged(1e-4, lo=0.0, hi=1.0, lo_open=True)  # Adam LR of pi
    adam_betas: tuple[float, float] = ranged((0.9, 0.999), lo=0.0, hi=1.0, hi_open=True)
    adam_eps: float = ranged(1e-8, lo=0.0)
    tau: float = ranged(0.01, lo=0.0, hi=1.0, lo_open=True)  # target EMA rate, 1 - 0.99
    ortho_coef: float = ranged(1.0, lo=0.0)  # orthonormality loss coefficient
    # embedding-prior goal prob.: fraction of training z = B(s) of dataset states
    goal_prob: float = ranged(0.0, lo=0.0, hi=1.0)
    policy_noise: float = ranged(0.2, lo=0.0)  # TD3 target policy noise std
    noise_clip: float = ranged(0.3, lo=0.0)  # TD3 target policy clipping
    policy_update_freq: int = ranged(1)  # actor step every this many FB steps
    num_forward: int = ranged(2)  # forward heads in the ensemble
    # ensemble reduction of F^T z for the actor ("min" = mean - std for 2 heads)
    actor_reduction: str = ranged("min", choices=REDUCTIONS)
    # reduction of the target M-bar (FB-CPR line: no target pessimism)
    target_reduction: str = ranged("mean", choices=REDUCTIONS)
    forward_hidden: int = ranged(1024)  # F: width of the two input branches and of the trunk
    forward_feature: int = ranged(512)  # F: output width of each input branch (phi(s, a), phi(s, z))
    backward_hidden: tuple[int, ...] = (256, 256)  # B: hidden widths
    actor_hidden: int = ranged(1024)
    actor_feature: int = ranged(512)
    reward_samples: int = ranged(250_000)  # reward-labelled samples for w_r (capped by the dataset size)
    normalize_obs: bool = True
    # Polyak rate of a running average of F, B and pi that the trained model is made of (None: the last online
    # networks). Offline FB's returns swing from one checkpoint to the next; the average smooths over ~1/rate steps.
    model_ema: float | None = ranged(None, lo=0.0, hi=1.0, lo_open=True, added=True)
    # the step the averages start at (copies of the online nets then; 0: from the initial nets), as SWA averages
    # only the later part of training (Izmailov et al. 2018)
    model_ema_start: int = ranged(0, lo=0, added=True)
    # bf16 autocast of the network forward passes: True, False or "auto" (bf16 where the hardware runs it
    # faster: training.precision.resolve_amp, as for TrainConfig.amp; the model's meta["amp_resolved"] says)
    bf16: bool | str = "auto"

    def __post_init__(self) -> None:
        super().__post_init__()
        # a value set across two types (the generic check only sees "a bool or a str")
        if self.bf16 not in (True, False, "auto") or not isinstance(self.bf16, (bool, str)):
            raise TdflowError(f"FBConfig.bf16 must be true, false or 'auto', got {self.bf16!r}")


# Table 8 per domain. The maze learning rates (F 1e-4, B 1e-6, pi 1e-6) are as the spec's table
# reads; they look like an extraction slip but are kept, since the brief asks for Table 8 exactly.
_PAPER: dict[str, FBConfig] = {
    "walker": FBConfig(z_dim=100, batch_size=2048, steps=3_000_000, gamma=0.98),
    "cheetah": FBConfig(z_dim=50, batch_size=1024, steps=3_000_000, gamma=0.98),
    "quadruped": FBConfig(z_dim=50, batch_size=2048, steps=3_000_000, gamma=0.98),
    "maze": FBConfig(z_dim=100, batch_size=1024, steps=5_000_000, gamma=0.99, lr_b=1e-6, lr_actor=1e-6,
                     goal_prob=0.5),
}
# OGBench's point mazes have no Table 8 entry. They are 2-D point masses in a maze, like the built-in maze, so
# they start from the maze's values (d 100, batch 1024, 5M steps, gamma 0.99, half of the training z goal
# embeddings) with one change: every net at the other domains' LR 1e-4 (the maze's B / pi 1e-6 look like an
# extraction slip and have no reason to carry over). Nothing was tuned on OGBench. cpu and tiny scale them as
# every domain's (below).
_PAPER.update({d: _PAPER["maze"].replace(lr_b=1e-4, lr_actor=1e-4) for d in OGBENCH_DOMAINS})

# cpu: the same losses, z prior, noise, EMA, ortho coefficient, gamma and d per domain; smaller nets and
# batch, 24k steps and LR 1e-3 for every net (the maze's 1e-6 cannot move B or pi in 1e4 steps). Sized
# from step costs measured on one core of the project machine and chosen on validation episodes
# (env seeds 5000..) among the runs in docs/fb.md, "Measured".
_CPU_SCALE: dict[str, Any] = dict(steps=24_000, batch_size=256, forward_hidden=128, forward_feature=64,
                                  backward_hidden=(256, 256), actor_hidden=128, actor_feature=64,
                                  lr_f=1e-3, lr_b=1e-3, lr_actor=1e-3)
_CPU: dict[str, FBConfig] = {d: c.replace(**_CPU_SCALE) for d, c in _PAPER.items()}
# The point mazes at cpu: twice the batch, F and pi twice as wide (256 -> 128), 72k steps, and the model a running
# average (rate 2e-4) of the networks from step 48k on. Chosen on the maze's validation episodes (env seeds 5000..):
# the 128-wide nets at batch 256 level off near 270 by 96-144k steps; these reach ~360 at 48k on both seeds, for
# ~2,000 CPU-s per 24k steps (docs/fb.md, "The maze's cpu preset"), and 442 / 400 at 72k with the average, where
# the last online nets at 72k gave 397 / 355 ("Averaged networks"). The OGBench point mazes take the maze's values,
# as at every preset.
_CPU_MAZE: dict[str, Any] = dict(steps=72_000, batch_size=512, forward_hidden=256, forward_feature=128,
                                 actor_hidden=256, actor_feature=128, model_ema=2e-4, model_ema_start=48_000)
_CPU.update({d: _CPU[d].replace(**_CPU_MAZE) for d in ("maze", *OGBENCH_DOMAINS)})

# tiny: seconds, for tests (same algorithm, d = 16).
_TINY_SCALE: dict[str, Any] = dict(z_dim=16, steps=200, batch_size=64, forward_hidden=32, forward_feature=16,
                                   backward_hidden=(32,), actor_hidden=32, actor_feature=16, lr_f=1e-3,
                                   lr_b=1e-3, lr_actor=1e-3, reward_samples=10_000)
_TINY: dict[str, FBConfig] = {d: c.replace(**_TINY_SCALE) for d, c in _PAPER.items()}

PRESETS: dict[str, dict[str, FBConfig]] = {"paper": _PAPER, "cpu": _CPU, "tiny": _TINY}
FB_DOMAINS: tuple[str, ...] = tuple(_PAPER)  # the domains FB trains on: every preset has each of them


def get_fb_preset(domain: str, name: str = "cpu", **overrides: Any) -> FBConfig:
    """The named preset of ``domain`` (maze, walker, cheetah, quadruped, ogbench-pointmaze-medium,
    ogbench-pointmaze-large) with ``overrides`` applied."""
    if name not in PRESETS:
        raise TdflowError(f"unknown FB preset {name!r}; choose from {', '.join(PRESETS)}")
    if domain not in PRESETS[name]:
        raise TdflowError(f"FB preset {name!r}: unknown domain {domain!r}; "
                          f"choose from {', '.join(PRESETS[name])}")
    return PRESETS[name][domain].replace(**overrides)


def parse_fb_set(items: list[str], flag: str = "--set") -> dict[str, Any]:
    """``["lr_f=3e-4", "backward_hidden=128,128", "bf16=auto"]`` -> FBConfig overrides, each value parsed as its
    field's type (a tuple field from a comma list). An unknown field or an unparsable value is one line naming
    ``flag``; ranges are checked where the overrides meet the config (``get_fb_preset``)."""
    types = {f.name: f.type for f in dataclasses.fields(FBConfig)}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in types:
            raise TdflowError(f"{flag} {item!r}: expected FIELD=VALUE with FIELD one of "
                              f"{', '.join(sorted(types))}")
        t = str(types[key])
        try:
            if "tuple" in t:
                out[key] = tuple(float(v) if "float" in t else int(v) for v in value.split(","))
            elif t == "bool":
                out[key] = value.lower() in ("1", "true", "yes")
            elif t == "bool | str":  # bf16: true, false or auto (anything else: FBConfig's one-line error)
                low = value.lower()
                out[key] = True if low in ("1", "true", "yes") else False if low in ("0", "false", "no") \
                    else low
            elif t == "float | None":  # model_ema: a rate, or none (off)
                out[key] = None if value.lower() == "none" else float(value)
            elif t == "int":
                out[key] = int(value)
            elif t == "float":
                out[key] = float(value)
            else:
                out[key] = value
        except ValueError:
            raise TdflowError(f"{flag} {item!r}: cannot parse {value!r} as {t}") from None
    return out
