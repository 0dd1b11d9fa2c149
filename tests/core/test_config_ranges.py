"""One declaration of a config field's type and range (``configbase.ranged``) and one checker of it
(``configbase.check_fields``), for every config of the project.

``RANGES`` pins every field's range as it is declared (a range that changes must change here too); the tests
then walk every field of every config: a value just outside its range is refused with one line naming the
config, the field and the value, the boundary is accepted where the interval is closed, and a bool is refused
where an int is expected. The frozen configs (TD3, FB, RND, dynamics, planners) check at construction; the
GHM training configs (``TrainConfig``, ``NetConfig``, the methods' configs) when ``tdflow.train`` starts.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any

import numpy as np
import pytest

from tdflow import validation
from tdflow.config import TrainConfig
from tdflow.configbase import RANGE_KEY, FrozenConfig, Range, check_fields, ranged
from tdflow.data.rnd import RNDConfig
from tdflow.errors import TdflowError
from tdflow.fb.config import FBConfig
from tdflow.methods.diffusion import DiffusionConfig
from tdflow.methods.flow import FlowConfig
from tdflow.methods.gan import GANConfig
from tdflow.methods.vae import VAEConfig
from tdflow.models.vector_field import NetConfig
from tdflow.planning.dynamics import DynamicsConfig
from tdflow.planning.gpi import CandidateConfig, GPIConfig
from tdflow.planning.mppi import MPPIConfig
from tdflow.planning.switching import SwitchingConfig
from tdflow.policies.td3 import TD3Config

FROZEN: tuple[type, ...] = (TD3Config, FBConfig, RNDConfig, DynamicsConfig, CandidateConfig, GPIConfig,
                            SwitchingConfig, MPPIConfig)
"""Checked at construction (and so by ``replace`` / ``from_dict``)."""
AT_TRAIN: tuple[type, ...] = (TrainConfig, NetConfig, FlowConfig, DiffusionConfig, GANConfig, VAEConfig)
"""Checked by ``tdflow.train`` (``validation``) before any work; ``DiffusionConfig`` also at construction."""
ALL = FROZEN + AT_TRAIN

_UNIT_OPEN_CLOSED = "(0, 1]"
_GAMMA = "(0, 1)"
_POS = ">0"
_NONNEG = ">=0"
_INT1 = "int>=1"
_CAND = "int>=1|None"

# Every field's range, as declared: "int>=k", "int in [a, b]", an interval of floats, ">0" / ">=0" (floats),
# "any" (any finite float), "one of ..." / "str" (strings), "bool", "widths" (non-empty positive ints),
# "pair [a, b)" (two floats in the interval), "other" (the config's own rule: a union, a nested config);
# "|None": None is allowed too.
RANGES: dict[type, dict[str, str]] = {
    TD3Config: dict(steps=_INT1, batch_size=_INT1, hidden="widths", lr_actor=_UNIT_OPEN_CLOSED,
                    lr_critic=_UNIT_OPEN_CLOSED, gamma=_GAMMA, tau=_UNIT_OPEN_CLOSED, policy_noise=_NONNEG,
                    noise_clip=_NONNEG, policy_delay=_INT1, alpha_bc=_NONNEG, min_weight="[0, 1]",
                    nstep=_INT1, critic_layer_norm="bool", actor_ema="(0, 1]|None", normalize_obs="bool"),
    FBConfig: dict(z_dim=_INT1, steps=_INT1, batch_size="int>=2", gamma=_GAMMA, lr_f=_UNIT_OPEN_CLOSED,
                   lr_b=_UNIT_OPEN_CLOSED, lr_actor=_UNIT_OPEN_CLOSED, adam_betas="pair [0, 1)", adam_eps=_NONNEG,
                   tau=_UNIT_OPEN_CLOSED, ortho_coef=_NONNEG, goal_prob="[0, 1]", policy_noise=_NONNEG,
                   noise_clip=_NONNEG, policy_update_freq=_INT1, num_forward=_INT1,
                   actor_reduction="one of min, mean", target_reduction="one of min, mean", forward_hidden=_INT1,
                   forward_feature=_INT1, backward_hidden="widths", actor_hidden=_INT1, actor_feature=_INT1,
                   reward_samples=_INT1, normalize_obs="bool", model_ema="(0, 1]|None", model_ema_start="int>=0",
                   bf16="other"),
    RNDConfig: dict(feature_dim=_INT1, hidden_dim=_INT1, rnd_hidden_dim=_INT1, rnd_rep_dim=_INT1,
                    lr=_UNIT_OPEN_CLOSED, gamma=_GAMMA, tau=_UNIT_OPEN_CLOSED, nstep=_INT1, batch_size=_INT1,
                    update_every_steps=_INT1, num_seed_frames="int>=0", stddev=_NONNEG, stddev_clip=_NONNEG,
                    rnd_scale=_NONNEG, obs_clip=_POS, replay_size=_INT1, bf16="bool"),
    DynamicsConfig: dict(steps=_INT1, batch_size=_INT1, hidden="widths", ensemble=_INT1, lr="(0, 1)",
                         weight_decay=_NONNEG, adam_eps=_NONNEG, lr_decay="bool"),
    CandidateConfig: dict(num_candidates=_INT1, candidates="one of random, local, train", local_scale=_POS,
                          redraw="bool", replan_every=_INT1, episodes=_INT1, ode_steps=_CAND, chunk=_CAND,
                          reward_samples=_INT1),
    MPPIConfig: dict(horizon=_CAND, num_candidates=_INT1, num_rounds=_INT1, num_elites=_INT1, temperature=_POS,
                     gamma=_GAMMA, init_std=_POS, min_std=_POS, max_std=_POS, replan_every=_INT1,
                     include_mean="bool"),
    TrainConfig: dict(steps=_INT1, batch_size=_INT1, lr=_NONNEG, weight_decay=_NONNEG, adam_betas="pair [0, 1)",
                      adam_eps=_POS, ema="(0, 1]|None", ema_final="(0, 1]|None", amp="str", compile="bool",
                      normalize="bool", lr_schedule="one of constant, cosine", lr_warmup="[0, 1)",
                      lr_final="[0, 1]", sample_ema="(0, 1]|None", horizon_warmup="[0, 1]", gamma_start=_GAMMA,
                      log_every=_INT1, checkpoint_every="int>=0", net="other"),
    NetConfig: dict(widths="widths", cond_widths="widths", time_freq_dim=_INT1, time_widths="widths",
                    x_fourier="int>=0", x_fourier_scale=_POS),
    FlowConfig: dict(path="str", train_ode_steps=_INT1, eval_ode_steps=_INT1, time_power=_POS),
    DiffusionConfig: dict(beta_min=_POS, beta_max=_POS, num_levels=_INT1, schedule="one of linear, cosine",
                          prediction="one of eps, v, x0", ddim_steps=_INT1, spacing="one of uniform, log-snr",
                          solver_order="int in [1, 2]", bootstrap="one of level, grid", bootstrap_steps=_INT1,
                          pf_ode_steps=_INT1, pf_ode_spacing="one of uniform, log-snr", clip_x0=">0|None",
                          loss_weight="one of none, min-snr", min_snr_gamma=_POS),
    GANConfig: dict(penalty_start=_NONNEG, penalty_end=_NONNEG, beta2_start="[0, 1)", beta2_end="[0, 1)"),
    VAEConfig: dict(beta=_NONNEG, min_log_std="any"),
}
RANGES[GPIConfig] = {**RANGES[CandidateConfig], "num_samples": _INT1, "common_noise": "bool"}
RANGES[SwitchingConfig] = {**RANGES[CandidateConfig], "num_outer": _INT1, "num_inner": _INT1}

# Companion values where a boundary value alone would break a rule across fields.
COMPANIONS: dict[tuple[type, str], dict[str, Any]] = {
    (MPPIConfig, "num_candidates"): dict(num_elites=1),
    (DiffusionConfig, "ddim_steps"): dict(spacing="uniform"),
}


def _range(f: dataclasses.Field) -> Range:
    return f.metadata.get(RANGE_KEY, Range())


def _base(hint: Any) -> tuple[Any, bool]:
    """The hint without ``None`` and whether ``None`` is allowed."""
    args = typing.get_args(hint)
    if type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else hint), True
    return hint, False


def _num(x: float) -> str:
    return "inf" if x == math.inf else f"{x:g}"


def describe(cls: type, f: dataclasses.Field) -> str:
    hint, optional = _base(typing.get_type_hints(cls)[f.name])
    r = _range(f)
    tail = "|None" if optional else ""
    if hint is bool:
        return "bool" + tail
    if hint is int:
        lo = 1 if r.lo is None else int(r.lo)
        return (f"int>={lo}" if r.hi is None else f"int in [{lo}, {int(r.hi)}]") + tail
    if hint is float:
        lo, hi = -math.inf if r.lo is None else r.lo, math.inf if r.hi is None else r.hi
        if hi == math.inf:
            return ("any" if lo == -math.inf else f"{'>' if r.lo_open else '>='}{_num(lo)}") + tail
        return f"{'(' if r.lo_open else '['}{_num(lo)}, {_num(hi)}{')' if r.hi_open else ']'}" + tail
    if hint is str:
        return (f"one of {', '.join(r.choices)}" if r.choices else "str") + tail
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if args == (int, ...):
            return "widths" + tail
        if args == (float, float):
            return f"pair {'(' if r.lo_open else '['}{_num(r.lo)}, {_num(r.hi)}{')' if r.hi_open else ']'}"
    return "other"


def _fields(classes: tuple[type, ...]) -> list[tuple[type, dataclasses.Field]]:
    return [(c, f) for c in classes for f in dataclasses.fields(c)]


def _id(p: Any) -> str:
    return f"{p[0].__name__}.{p[1].name}" if isinstance(p, tuple) else str(p)


def check(cls: type, **values: Any) -> Any:
    """Build ``cls`` with ``values`` and run the check that guards it (construction for the frozen configs,
    :func:`check_fields` for the others)."""
    if cls in FROZEN:
        return cls(**values)
    cfg = dataclasses.replace(cls(), **values)
    check_fields(cfg)
    return cfg


@dataclasses.dataclass
class Element:
    """A tuple whose element ``index`` (``bad``) is out of range: the message names the element."""

    index: int
    bad: float
    value: tuple[float, ...]


def outside(cls: type, f: dataclasses.Field) -> list[Any]:
    """Values just outside the field's declared range (and of the wrong type)."""
    hint, optional = _base(typing.get_type_hints(cls)[f.name])
    r = _range(f)
    out: list[Any] = [] if optional else [None]
    if hint is bool:
        return [*out, 1, 0, "true"]
    if hint is int:
        lo = 1 if r.lo is None else int(r.lo)
        out += [lo - 1, float(lo), True, str(lo)]
        return out + ([] if r.hi is None else [int(r.hi) + 1])
    if hint is float:
        out += [math.nan, math.inf, -math.inf, True, "1"]
        if r.lo is not None:
            out.append(r.lo if r.lo_open else math.nextafter(r.lo, -math.inf))
        if r.hi is not None:
            out.append(r.hi if r.hi_open else math.nextafter(r.hi, math.inf))
        return out
    if hint is str:
        return out + [3] + (["no-such-choice"] if r.choices else [])
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if args == (int, ...):
            return out + [(), (0,), (4, -1), (1.5,), (True,), "64"]
        good = tuple(getattr(cls(), f.name))
        out += [good[:1], (*good, good[0]), 0.5]
        for i in range(len(good)):
            for bad in (math.nan, r.lo if r.lo_open else math.nextafter(r.lo, -math.inf),
                        r.hi if r.hi_open else math.nextafter(r.hi, math.inf)):
                out.append(Element(i, bad, tuple(bad if j == i else v for j, v in enumerate(good))))
        return out
    return out


def boundary(cls: type, f: dataclasses.Field) -> list[Any]:
    """Values on the closed ends of the field's range (and each choice of a string field)."""
    hint, optional = _base(typing.get_type_hints(cls)[f.name])
    r = _range(f)
    out: list[Any] = [None] if optional else []
    if hint is bool:
        return [*out, True, False]
    if hint is int:
        out += [1 if r.lo is None else int(r.lo), np.int64(1 if r.lo is None else int(r.lo)) + 1]
        return out + ([] if r.hi is None else [int(r.hi)])
    if hint is float:
        out += [x for x, is_open in ((r.lo, r.lo_open), (r.hi, r.hi_open)) if x is not None and not is_open]
        return out + ([-1e6, 0.0, 1e6] if r.lo is None and r.hi is None else [])
    if hint is str:
        return out + (list(r.choices) if r.choices else ["anything"])
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if args == (int, ...):
            return out + [(1,), [2, 2]]
        ends = [x for x, is_open in ((r.lo, r.lo_open), (r.hi, r.hi_open)) if x is not None and not is_open]
        return out + [(e, e) for e in ends]
    return out


# ---------------------------------------------------------------------------------------------- the table


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_every_field_has_the_pinned_range(cls):
    assert {f.name: describe(cls, f) for f in dataclasses.fields(cls)} == RANGES[cls]


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_defaults_and_presets_pass(cls):
    check_fields(cls())


# ---------------------------------------------------------------------------------------------- every field


@pytest.mark.parametrize("cf", _fields(ALL), ids=_id)
def test_a_value_just_outside_the_range_is_refused_naming_config_field_and_value(cf):
    cls, f = cf
    values = outside(cls, f)
    if describe(cls, f) == "other":
        pytest.skip("checked by the config's own rule (below)")
    assert values
    for v in values:
        name, got = f"{cls.__name__}.{f.name}", v
        if isinstance(v, Element):
            name, got, v = f"{name}[{v.index}]", v.bad, v.value
        with pytest.raises(TdflowError) as e:
            check(cls, **{f.name: v})
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith(f"{name} must ") and msg.endswith(f", got {got!r}"), (v, msg)


@pytest.mark.parametrize("cf", _fields(ALL), ids=_id)
def test_the_closed_ends_of_the_range_are_accepted(cf):
    cls, f = cf
    for v in boundary(cls, f):
        cfg = check(cls, **{f.name: v, **COMPANIONS.get((cls, f.name), {})})
        got = getattr(cfg, f.name)
        assert got == (tuple(v) if isinstance(v, list) and cls in FROZEN else v)


@pytest.mark.parametrize("cf", [(c, f) for c, f in _fields(ALL) if describe(c, f).startswith("int")], ids=_id)
def test_bools_are_refused_where_ints_are_expected(cf):
    cls, f = cf
    for v in (True, False):
        with pytest.raises(TdflowError, match=rf"{cls.__name__}\.{f.name} must be an integer"):
            check(cls, **{f.name: v})


# ---------------------------------------------------------------------------------------------- when and how


def test_frozen_configs_check_at_construction_and_the_training_configs_at_the_door():
    with pytest.raises(TdflowError, match=r"^TD3Config\.tau must lie in \(0, 1\], got 2\.0$"):
        TD3Config(tau=2.0)
    with pytest.raises(TdflowError, match="GPIConfig.num_samples"):
        GPIConfig().replace(num_samples=0)
    with pytest.raises(TdflowError, match="MPPIConfig.gamma"):
        MPPIConfig.from_dict({**MPPIConfig().to_dict(), "gamma": 1.0})
    # built out of range on purpose: refused only when training would start
    bad = TrainConfig(steps=0, net=NetConfig(widths=(0,)))
    with pytest.raises(TdflowError, match=r"^TrainConfig\.steps must be an integer >= 1, got 0$"):
        validation.validate_train_config(bad)
    with pytest.raises(TdflowError, match=r"^NetConfig\.widths must be a non-empty tuple"):
        validation.validate_train_config(dataclasses.replace(bad, steps=1))
    with pytest.raises(TdflowError, match=r"^GANConfig\.beta2_end must lie in \[0, 1\), got 1\.0$"):
        validation.validate_method_config(GANConfig(beta2_end=1.0))


def test_rules_across_fields_stay_with_their_config():
    with pytest.raises(TdflowError, match="time_freq_dim must be a positive even integer, got 7"):
        validation.validate_net_config(NetConfig(time_freq_dim=7))
    with pytest.raises(TdflowError, match="beta_min must be below beta_max"):
        validation.validate_method_config(DiffusionConfig(beta_min=20.0, beta_max=0.1))
    with pytest.raises(TdflowError, match="ddim_steps must be >= 2 with log-snr spacing"):
        DiffusionConfig(ddim_steps=1)
    with pytest.raises(TdflowError, match="hidden must be equal positive widths"):
        DynamicsConfig(hidden=(64, 32))
    with pytest.raises(TdflowError, match="num_elites"):
        MPPIConfig(num_candidates=8, num_elites=9)
    with pytest.raises(TdflowError, match="min_std <= max_std"):
        MPPIConfig(min_std=0.5, max_std=0.4, init_std=0.45)
    with pytest.raises(TdflowError, match=r"init_std must lie in \[min_std, max_std\]"):
        MPPIConfig(init_std=2.0)
    for bad in ("fast", 1, None):
        with pytest.raises(TdflowError, match=r"FBConfig\.bf16"):
            FBConfig(bf16=bad)
    with pytest.raises(TdflowError, match=r"^TrainConfig\.net must be a NetConfig, got dict$"):
        validation.validate_train_config(dataclasses.replace(TrainConfig(), net={}))


def test_tuple_fields_are_stored_as_tuples_of_python_numbers():
    cfg = TD3Config(hidden=[np.int64(64), 32])
    assert cfg.hidden == (64, 32) and all(type(h) is int for h in cfg.hidden)
    assert FBConfig(adam_betas=[np.float32(0.5), 0.9]).adam_betas == (0.5, 0.9)
    assert hash(cfg) == hash(TD3Config(hidden=(64, 32)))


def test_validation_reexports_the_generic_checkers():
    from tdflow import configbase

    for name in ("check_int", "check_number", "check_bool", "check_widths"):
        assert getattr(validation, name) is getattr(configbase, name)


# ---------------------------------------------------------------------------------------------- a new config


@dataclasses.dataclass(frozen=True)
class _Plain:
    """A config of no base: the same checker, run by hand (as ``validation`` does for the training configs)."""

    n: int = ranged(3, lo=0, hi=5)
    rate: float = ranged(0.5, lo=0.0, hi=1.0, lo_open=True)
    mode: str = ranged("a", choices=("a", "b"))
    limit: float | None = None
    width: tuple[int, ...] = (8,)
    flag: bool = False
    count: int = 1
    """No declaration: the default range of an int (>= 1)."""


@dataclasses.dataclass(frozen=True)
class _Frozen(FrozenConfig):
    k: int = ranged(2, lo=2)
    scale: float = ranged(1.0, lo=0.0, lo_open=True)


@pytest.mark.parametrize(("field", "value", "match"), [
    ("n", -1, r"_Plain\.n must be an integer in \[0, 5\], got -1"),
    ("n", 6, r"_Plain\.n must be an integer in \[0, 5\], got 6"),
    ("n", True, r"_Plain\.n must be an integer in \[0, 5\], got True"),
    ("rate", 0.0, r"_Plain\.rate must lie in \(0, 1\], got 0\.0"),
    ("rate", "0.5", r"_Plain\.rate must lie in \(0, 1\], got '0\.5'"),
    ("mode", "c", r"_Plain\.mode must be one of a, b, got 'c'"),
    ("limit", math.inf, r"_Plain\.limit must be a finite number, got inf"),
    ("width", (8, 0), r"_Plain\.width must be a non-empty tuple of positive integers, got \(8, 0\)"),
    ("flag", 0, r"_Plain\.flag must be True or False, got 0"),
    ("count", 0, r"_Plain\.count must be an integer >= 1, got 0"),
])
def test_a_new_dataclass_declaring_ranges_gets_the_checks(field, value, match):
    cfg = _Plain(**{field: value})  # a plain dataclass: built, then checked
    with pytest.raises(TdflowError, match=f"^{match}$"):
        check_fields(cfg)
    check_fields(_Plain(n=0, rate=1.0, mode="b", limit=None))
    check_fields(_Plain(n=5, limit=-3.0))


def test_a_new_frozen_config_is_checked_at_construction():
    assert _Frozen(k=2, scale=1e-9).k == 2
    with pytest.raises(TdflowError, match=r"^_Frozen\.k must be an integer >= 2, got 1$"):
        _Frozen(k=1)
    with pytest.raises(TdflowError, match=r"^_Frozen\.scale must be a finite number > 0, got 0$"):
        _Frozen().replace(scale=0)
