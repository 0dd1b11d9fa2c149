"""make / Env / EnvSpec / names / GHM states, on the real simulators."""

from __future__ import annotations

import numpy as np
import pytest

from tdflow.envs import domain_of, domains, ghm_state, make, task_names, task_spec
from tdflow.errors import TdflowError

DIMS = {  # domain -> (obs_dim, action_dim, physics_dim, state_dim)
    "maze": (4, 2, 4, 4), "walker": (24, 6, 18, 24), "cheetah": (17, 6, 18, 17), "quadruped": (78, 12, 57, 83),
}
EXPECTED_NAMES = [f"maze-{t}" for t in (
    "reach_top_left", "reach_top_right", "reach_bottom_left", "reach_bottom_right", "reach_bottom_left_long",
    "loop", "square", "fast_slow")] + [f"walker-{t}" for t in ("stand", "walk", "run", "flip", "spin")] + [
    f"cheetah-{t}" for t in ("run", "run_backward", "walk", "walk_backward", "flip", "flip_backward")] + [
    f"quadruped-{t}" for t in ("walk", "run", "stand", "jump")]


def test_names():
    assert sorted(task_names()) == sorted(EXPECTED_NAMES) and len(task_names()) == 23
    assert domains() == ["maze", "walker", "cheetah", "quadruped"]
    assert domain_of("cheetah-run_backward") == "cheetah"


def test_the_name_table_lists_the_reach_goals_first():
    """``names.MAZE_TASKS`` (the name table under the rewards) starts with the reach tasks that have a goal."""
    from tdflow.envs.names import MAZE_TASKS
    from tdflow.envs.rewards import MAZE_GOALS

    assert MAZE_TASKS[: len(MAZE_GOALS)] == tuple(MAZE_GOALS)


@pytest.mark.parametrize("name", EXPECTED_NAMES)
def test_dims_of_every_task(name):
    env = make(name, seed=0)
    obs = env.reset()
    obs_dim, action_dim, physics_dim, state_dim = DIMS[env.spec.domain]
    assert (env.spec.obs_dim, env.spec.action_dim, env.spec.physics_dim, env.spec.state_dim) == DIMS[env.spec.domain]
    assert env.spec.episode_len == 1000 and env.spec.name == name
    assert obs.dtype == np.float32 and obs.shape == (obs_dim,)
    obs, reward, last = env.step(np.zeros(action_dim))
    assert obs.shape == (obs_dim,) and isinstance(reward, float) and last is False
    state = env.get_state()
    assert state.dtype == np.float64 and state.shape == (physics_dim,)
    assert env.ghm_state().shape == (state_dim,)


def test_task_spec_of_every_built_in_task_is_its_built_envs_spec_without_building_one(monkeypatch):
    """``task_spec`` of a built-in task comes from the static table (no env is built), and that table is what
    the simulator reports for every one of the 23 tasks; unknown names raise."""
    from tdflow.envs import registry
    from tdflow.envs.dmc import DMC_BUILDERS
    from tdflow.envs.names import DMC_TASKS

    assert tuple(DMC_BUILDERS) == DMC_TASKS  # the name table and the builders agree, in order
    built = {}
    for name in task_names():
        env = make(name, seed=3)
        built[name] = env.spec
        env.close()
    task_spec.cache_clear()
    monkeypatch.setattr(registry, "make", lambda *a, **k: pytest.fail("task_spec built an env"))
    for name in task_names():
        assert task_spec(name) == built[name], name
    assert task_spec("walker-run") is task_spec("walker-run")  # cached
    task_spec.cache_clear()
    with pytest.raises(TdflowError, match="walker-run"):
        task_spec("walker-runn")


def test_unknown_name_is_a_one_line_error_with_close_matches():
    with pytest.raises(TdflowError) as info:
        make("walker-runn")
    msg = str(info.value)
    assert "\n" not in msg and "'walker-runn'" in msg and "walker-run" in msg
    with pytest.raises(TdflowError):
        domain_of("humanoid-run")


def _replay(env, actions):
    """Physics states (T, physics_dim) and rewards (T,) after each action."""
    out = [(env.step(a)[1], env.get_state()) for a in actions]
    return np.array([p for _, p in out]), np.array([r for r, _ in out])


@pytest.mark.parametrize("name", ["maze-loop", "walker-walk", "quadruped-jump"])
def test_round_trip_from_an_episode_start_is_exact(name):
    env = make(name, seed=3)
    env.reset()
    start = env.get_state()
    actions = np.random.default_rng(0).uniform(-1, 1, (300, env.spec.action_dim))
    p1, r1 = _replay(env, actions)
    np.testing.assert_array_equal(make(name, seed=11).reset_to(start), make(name, seed=3).reset())
    env.reset_to(start)
    p2, r2 = _replay(env, actions)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(r1, r2)


@pytest.mark.parametrize("name", ["maze-loop", "walker-walk", "cheetah-flip", "quadruped-jump"])
def test_round_trip_mid_episode(name):
    env = make(name, seed=3)
    rng = np.random.default_rng(0)
    env.reset()
    for _ in range(30):
        env.step(rng.uniform(-1, 1, env.spec.action_dim))
    saved, obs = env.get_state(), env.observation()
    actions = rng.uniform(-1, 1, (60, env.spec.action_dim))
    p1, _ = _replay(env, actions)
    # A restored episode depends on the stored state only, not on the env's history: exact.
    a, b = make(name, seed=99), make(name, seed=5)
    b.reset()
    for _ in range(7):
        b.step(rng.uniform(-1, 1, b.spec.action_dim))
    keep = np.ones(obs.shape, bool)
    if name.startswith("quadruped"):
        # Accelerometer and toe force/torque are acceleration-stage sensors: after a step they hold
        # the last substep's values under the applied control, after reset_to those of ctrl = 0.
        keep[48:51] = keep[54:78] = False
    np.testing.assert_array_equal(a.reset_to(saved)[keep], obs[keep])
    np.testing.assert_array_equal(b.reset_to(saved), a.reset_to(saved))
    pa, ra = _replay(a, actions)
    pb, rb = _replay(b, actions)
    np.testing.assert_array_equal(pa, pb)
    np.testing.assert_array_equal(ra, rb)
    # Against the original run, only the contact solver's warm start (not part of the physics state)
    # differs: the first step agrees to ~1e-13 (exactly for the maze).
    np.testing.assert_allclose(pa[0], p1[0], rtol=0, atol=1e-12)
    with pytest.raises(TdflowError):
        a.reset_to(saved[:-1])


@pytest.mark.parametrize("name", ["walker-run", "cheetah-run", "quadruped-walk"])
def test_dmc_episodes_last_1000_steps(name):
    env = make(name, seed=0)
    env.reset()
    lasts = [env.step(np.zeros(env.spec.action_dim))[2] for _ in range(1000)]
    assert not any(lasts[:-1]) and lasts[-1]


def test_seeded_resets_reproduce():
    for name in ("walker-stand", "quadruped-stand", "cheetah-walk"):
        np.testing.assert_array_equal(make(name, seed=5).reset(), make(name, seed=5).reset())
        assert not np.array_equal(make(name, seed=5).reset(), make(name, seed=6).reset())


def test_quadruped_actions_are_scaled_to_ctrlrange():
    env = make("quadruped-walk")
    env.reset()
    a = np.linspace(-1, 1, 12)
    env.step(a)
    lo, hi = env.physics.model.actuator_ctrlrange.T
    np.testing.assert_allclose(env.physics.data.ctrl, lo + (a + 1) * (hi - lo) / 2, atol=1e-12)
    lift = [i for i in range(12) if env.physics.model.actuator(i).name.startswith("lift")]
    np.testing.assert_allclose(env.physics.data.ctrl[lift], -1 + 1.05 * (a[lift] + 1), atol=1e-12)
    env.step(np.full(12, 5.0))  # out-of-range actions are clipped to [-1, 1] first
    np.testing.assert_allclose(env.physics.data.ctrl, hi, atol=1e-12)


def test_quadruped_model_processing():
    m = make("quadruped-stand").physics.model
    names = {m.geom(i).name for i in range(m.ngeom)}
    assert not names & {"wall_px", "wall_py", "wall_nx", "wall_ny", "terrain"}
    assert "ball" not in {m.body(i).name for i in range(m.nbody)}
    assert m.nsite == 0 or "target" not in {m.site(i).name for i in range(m.nsite)}
    assert all(m.sensor(i).type != 7 for i in range(m.nsensor))  # 7 = mjSENS_RANGEFINDER
    assert m.geom_size[m.geom("floor").id][0] == pytest.approx(10.0)


def test_ghm_state_validates():
    with pytest.raises(TdflowError):
        ghm_state("quadruped", np.zeros((2, 78)))  # needs physics
    with pytest.raises(TdflowError):
        ghm_state("walker", np.zeros((2, 17)))
    with pytest.raises(TdflowError):
        ghm_state("humanoid", np.zeros((2, 17)))
    s = ghm_state("quadruped", np.ones((2, 78)), np.arange(114.0).reshape(2, 57))
    np.testing.assert_array_equal(s[:, 78:], np.arange(114.0).reshape(2, 57)[:, 2:7])


@pytest.mark.parametrize("name", ["walker-walk", "cheetah-run", "quadruped-run"])
def test_suite_tasks_match_dm_control_suite_load(name):
    """Same seed -> same start, same flat observation (OrderedDict order) and same rewards as
    ``suite.load(..., flat_observation=True)``."""
    from dm_control import suite

    domain, task = name.split("-")
    ref = suite.load(domain, task, task_kwargs={"random": 0}, environment_kwargs={"flat_observation": True})
    env = make(name, seed=0)
    np.testing.assert_allclose(env.reset(), ref.reset().observation["observations"].astype(np.float32), atol=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, env.spec.action_dim)
        obs, r, _ = env.step(a)
        lo, hi = ref.action_spec().minimum, ref.action_spec().maximum
        ts = ref.step(lo + (a + 1) * (hi - lo) / 2)
        np.testing.assert_array_equal(obs, ts.observation["observations"].astype(np.float32))
        assert r == ts.reward
