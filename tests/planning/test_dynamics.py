"""The one-step dynamics model: learning a known system, rollouts, errors, io and bad input."""

import numpy as np
import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.planning.dynamics import (
    PRESETS,
    DynamicsConfig,
    DynamicsModel,
    load_dynamics,
    one_step_error,
    open_loop_error,
    preset,
    train_dynamics,
    trajectory_windows,
)
from tdflow.types import Transitions

# A known linear system s' = s + A s + B a (+ offset), states 3-D, actions 2-D.
A = np.array([[-0.10, 0.20, 0.00], [0.00, -0.05, 0.10], [0.05, 0.00, -0.20]])
B = np.array([[0.30, 0.00], [0.00, -0.20], [0.10, 0.10]])
C = np.array([0.01, -0.02, 0.03])


def linear_data(n, seed):
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, 3)) * np.array([1.0, 2.0, 0.5])
    a = rng.uniform(-1, 1, size=(n, 2))
    return Transitions(s, a, s + s @ A.T + a @ B.T + C)


@pytest.fixture(scope="module")
def linear_model():
    return train_dynamics(linear_data(4000, 0), preset="tiny", seed=0, steps=600, progress=False)


def test_learns_known_linear_system(linear_model):
    test = linear_data(2000, 1)
    pred = linear_model.predict(test.obs, test.action).double().numpy()
    exact = test.next_obs.double().numpy()  # the closed-form next state
    delta = exact - test.obs.double().numpy()
    rel = np.sqrt(((pred - exact) ** 2).mean(0) / delta.var(0))
    assert rel.max() < 0.1, rel  # within 10 % of each dimension's change std
    err = one_step_error(linear_model, test)
    assert err["nmse"] < 0.01 and err["nmse_zero"] > 0.5
    # the same check fails for an untrained model of the same shape
    fresh = DynamicsModel(3, 2, preset("tiny"))
    fresh.set_statistics(test.obs, test.action, test.next_obs)
    assert one_step_error(fresh, test)["nmse"] > 0.1


def test_statistics_standardise_inputs_and_targets(linear_model):
    d = linear_data(4000, 0)
    x = linear_model.inputs(d.obs, d.action)
    assert torch.allclose(x.mean(0), torch.zeros(5), atol=1e-4)
    assert torch.allclose(x.std(0), torch.ones(5), atol=1e-3)
    y = (d.next_obs - d.obs - linear_model.delta_mean) / linear_model.delta_std
    assert torch.allclose(y.std(0), torch.ones(3), atol=1e-3)


def test_rollout_is_repeated_predict(linear_model):
    g = torch.Generator().manual_seed(0)
    s0, acts = torch.randn(5, 3, generator=g), torch.rand(5, 7, 2, generator=g) * 2 - 1
    states = linear_model.rollout(s0, acts)
    assert states.shape == (5, 7, 3) and not states.requires_grad
    s = s0
    for h in range(7):
        s = linear_model.predict(s, acts[:, h])
        assert torch.equal(states[:, h], s)


def test_open_loop_error_and_windows(linear_model):
    # two episodes of 6 and 5 transitions, rows in episode order
    rng = np.random.default_rng(0)
    obs, act, nxt, ep = [], [], [], []
    for e, n in ((0, 6), (1, 5)):
        s = rng.normal(size=3)
        for _ in range(n):
            a = rng.uniform(-1, 1, 2)
            s2 = s + A @ s + B @ a + C
            obs.append(s), act.append(a), nxt.append(s2), ep.append(e)
            s = s2
    obs, act, nxt = np.array(obs), np.array(act), np.array(nxt)
    states, actions = trajectory_windows(obs, act, nxt, np.array(ep), horizon=4, num=50, seed=0)
    assert states.shape == (50, 5, 3) and actions.shape == (50, 4, 2)
    # every window is a true trajectory of the system (so it never crosses the episode boundary)
    want = states[:, :-1] + states[:, :-1] @ A.T + actions @ B.T + C
    np.testing.assert_allclose(states[:, 1:], want, rtol=1e-5, atol=1e-5)
    rmse = open_loop_error(linear_model, states, actions)
    assert rmse.shape == (4, 3) and float(rmse.max()) < 0.2
    with pytest.raises(TdflowError, match="no episode has 7"):
        trajectory_windows(obs, act, nxt, np.array(ep), horizon=7, num=3)
    with pytest.raises(TdflowError, match="open_loop_error"):
        open_loop_error(linear_model, states[:, :-1], actions)


def test_ensemble_predicts_members_mean():
    d = linear_data(500, 0)
    m = train_dynamics(d, preset="tiny", seed=0, steps=20, ensemble=3, progress=False)
    members = m.members(d.obs[:10], d.action[:10]).detach()
    assert members.shape == (3, 10, 3)
    assert not torch.allclose(members[0], members[1])  # independent initialisations
    want = d.obs[:10] + m.delta_mean + m.delta_std * members.mean(0)
    assert torch.allclose(m.predict(d.obs[:10], d.action[:10]), want, atol=1e-6)


def test_training_is_deterministic_under_a_seed():
    d = linear_data(500, 0)
    before = torch.get_rng_state()
    m1, m2 = (train_dynamics(d, preset="tiny", seed=3, steps=30, progress=False) for _ in range(2))
    m3 = train_dynamics(d, preset="tiny", seed=4, steps=30, progress=False)
    assert torch.equal(torch.get_rng_state(), before)  # the global RNG is untouched
    for (k, v1), v2 in zip(m1.state_dict().items(), m2.state_dict().values()):
        assert torch.equal(v1, v2), k
    assert not torch.equal(m1.net.inp.weight, m3.net.inp.weight)


def test_save_load_roundtrip_and_wrong_dims(tmp_path, linear_model):
    path = linear_model.save(tmp_path / "sub" / "dyn.safetensors")
    m = load_dynamics(path, obs_dim=3, action_dim=2)
    d = linear_data(20, 2)
    assert torch.equal(m.predict(d.obs, d.action), linear_model.predict(d.obs, d.action))
    assert m.config == linear_model.config and m.meta["seed"] == 0
    for kwargs, msg in (({"obs_dim": 4}, "obs_dim is 3, expected 4"), ({"action_dim": 1}, "action_dim is 2")):
        with pytest.raises(TdflowError, match=msg) as e:
            load_dynamics(path, **kwargs)
        assert "\n" not in str(e.value)
    with pytest.raises(TdflowError, match="not found"):
        load_dynamics(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a file")
    with pytest.raises(TdflowError, match="not a safetensors"):
        load_dynamics(tmp_path / "junk.safetensors")


def test_presets_and_bad_input(linear_model):
    assert PRESETS["paper"].hidden == (512, 512, 512) and PRESETS["paper"].batch_size == 1024
    for name in PRESETS:
        assert isinstance(preset(name), DynamicsConfig)
    with pytest.raises(TdflowError, match="unknown dynamics preset"):
        preset("huge")
    with pytest.raises(TdflowError, match="unknown field"):
        preset("cpu", widht=3)
    with pytest.raises(TdflowError, match="hidden"):
        DynamicsConfig(hidden=(64, 32))
    with pytest.raises(TdflowError, match="steps"):
        DynamicsConfig(steps=0)
    with pytest.raises(TdflowError, match="Transitions"):
        train_dynamics((np.zeros((3, 3)),) * 3, preset="tiny", progress=False)
    with pytest.raises(TdflowError, match=r"obs must have shape \(N, 3\)"):
        linear_model.predict(torch.zeros(4, 2), torch.zeros(4, 2))
    with pytest.raises(TdflowError, match="actions must have shape"):
        linear_model.predict(torch.zeros(4, 3), torch.zeros(5, 2))
    with pytest.raises(TdflowError, match="actions must have shape"):
        linear_model.rollout(torch.zeros(4, 3), torch.zeros(4, 2))
    with pytest.raises(TdflowError, match="obs_dim is 3"):
        linear_model.check_compatible(obs_dim=4, source="x")
