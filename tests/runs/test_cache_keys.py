"""Cache keys that hash a config survive the addition of a field (``ranged(..., added=True)``)."""

import dataclasses
import json

from tdflow.configbase import FrozenConfig, cache_key_dict, ranged
from tdflow.experiments.presets import PolicySpec
from tdflow.policies import preset
from tdflow.runs.cache import policy_path


@dataclasses.dataclass(frozen=True)
class _Cfg(FrozenConfig):
    lr: float = ranged(0.1, lo=0.0)
    extra: int = ranged(1, added=True)


def test_an_added_field_at_its_default_is_left_out_of_the_key():
    assert cache_key_dict(_Cfg()) == {"lr": 0.1}
    assert cache_key_dict(_Cfg(extra=3)) == {"lr": 0.1, "extra": 3}
    assert cache_key_dict(_Cfg(lr=0.2)) == {"lr": 0.2}  # the old fields are always in it


def test_td3_policy_keys_are_those_from_before_the_soft_clipping_and_n_step_fields(tmp_path):
    # The tags the TD3 presets' policies were cached under before TD3Config had min_weight and nstep: the
    # hash of the other fields. A policy cache built then is found again.
    data = tmp_path / "maze-data"
    data.mkdir()
    (data / "metadata.json").write_text(json.dumps({"domain": "maze"}))
    for name, tag in (("cpu", "df125ccc"), ("paper", "155d6f28")):
        assert f"__{name}-default-{tag}__s0__" in policy_path(tmp_path, "maze-loop", PolicySpec(name), data).name
    # A non-default value is part of the key: an n-step policy is never mistaken for a one-step one.
    other = dict(cache_key_dict(preset("cpu", nstep=5)))
    assert other["nstep"] == 5 and "min_weight" not in other
