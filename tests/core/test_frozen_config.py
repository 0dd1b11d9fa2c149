"""One config base (``tdflow.config.FrozenConfig``) for TD3, FB, the dynamics model and the planners: the same
unknown-field check, and a JSON round trip that gives back an equal config (tuples included)."""

import json

import pytest

from tdflow.configbase import FrozenConfig, pick_preset
from tdflow.data.rnd import RNDConfig
from tdflow.errors import TdflowError
from tdflow.fb.config import FBConfig
from tdflow.planning.dynamics import DynamicsConfig
from tdflow.planning.gpi import GPIConfig
from tdflow.planning.mppi import MPPIConfig
from tdflow.policies.td3 import TD3Config

CONFIGS = (TD3Config, FBConfig, DynamicsConfig, GPIConfig, MPPIConfig, RNDConfig)


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_round_trip_through_json_gives_an_equal_config(cls):
    cfg = cls()
    assert isinstance(cfg, FrozenConfig)
    back = cls.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and type(back) is cls


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_unknown_field_is_one_line_naming_the_config(cls):
    with pytest.raises(TdflowError, match=rf"^{cls.__name__}: unknown field\(s\) no_such_field; known: ") as e:
        cls().replace(no_such_field=1)
    assert "\n" not in str(e.value)
    with pytest.raises(TdflowError, match="unknown field"):
        cls.from_dict({**cls().to_dict(), "no_such_field": 1})


def test_replace_runs_the_config_checks():
    with pytest.raises(TdflowError, match="TD3Config.steps"):
        TD3Config().replace(steps=0)
    assert TD3Config().replace(hidden=[64, 64]).hidden == (64, 64)  # the config's own coercion still applies


def test_pick_preset_names_the_table_and_applies_overrides():
    table = {"cpu": TD3Config(steps=10), "paper": TD3Config()}
    assert pick_preset(table, "cpu", "TD3") is table["cpu"]
    assert pick_preset(table, "cpu", "TD3", steps=20).steps == 20
    with pytest.raises(TdflowError, match=r"^unknown TD3 preset 'gpu'; choose from cpu, paper$"):
        pick_preset(table, "gpu", "TD3")
