"""The cheetah is built without MuJoCo's deprecated ``settotalmass`` attribute, into the very same model."""

from __future__ import annotations

import logging
import os

os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from dm_control.suite import cheetah  # noqa: E402

from tdflow import envs  # noqa: E402
from tdflow.envs import dmc  # noqa: E402


class _DropTotalMass(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "settotalmass" not in record.getMessage()


@pytest.fixture()
def quiet_reference():  # type: ignore[no-untyped-def]
    """The suite's own way of building the cheetah, with its deprecation notice filtered out."""
    f = _DropTotalMass()
    logging.getLogger("absl").addFilter(f)
    yield
    logging.getLogger("absl").removeFilter(f)


def _same_model(a: mujoco.MjModel, b: mujoco.MjModel) -> None:
    arrays = [n for n in dir(a) if not n.startswith("_") and isinstance(getattr(a, n, None), np.ndarray)]
    assert len(arrays) > 100
    for name in arrays:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for group in ("stat", "opt"):
        x, y = getattr(a, group), getattr(b, group)
        for f in dir(x):
            if not f.startswith("_") and not callable(getattr(x, f)):
                np.testing.assert_array_equal(np.asarray(getattr(x, f)), np.asarray(getattr(y, f)),
                                              err_msg=f"{group}.{f}")


def test_the_model_equals_the_one_compiled_with_settotalmass(quiet_reference: None) -> None:
    xml, assets = cheetah.get_model_and_assets()
    assert b'settotalmass="14"' in xml  # the suite's XML still asks for it
    reference = mujoco.MjModel.from_xml_string(xml, assets)
    _same_model(dmc.cheetah_model(), reference)
    _same_model(envs.make("cheetah-run").physics.model.ptr, reference)
    _same_model(envs.make("cheetah-flip").physics.model.ptr, reference)
    assert dmc.without_total_mass(b"<compiler/>") == (b"<compiler/>", None)


def test_cheetah_run_steps_as_the_suite_does(quiet_reference: None) -> None:
    from dm_control import suite

    ours, theirs = envs.make("cheetah-run", seed=3), suite.load("cheetah", "run", task_kwargs={"random": 3})
    ts = theirs.reset()
    np.testing.assert_array_equal(ours.reset(), np.concatenate([v.ravel() for v in ts.observation.values()])
                                  .astype(np.float32))
    for a in np.random.default_rng(0).uniform(-1, 1, (60, 6)):
        obs, reward, _ = ours.step(a)
        ts = theirs.step(a)
        np.testing.assert_array_equal(ours.get_state(), theirs.physics.get_state())
        assert reward == ts.reward


def test_no_deprecation_notice_when_building_cheetah_tasks(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        for name in envs.task_names():
            if name.startswith("cheetah-"):
                envs.make(name)
        dmc.Kinematics("cheetah")
    assert not [r for r in caplog.records if "settotalmass" in r.getMessage()]
