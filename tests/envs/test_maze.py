"""The point-mass maze, against the real MuJoCo simulation (worlds.md §3)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from tdflow.envs import make, reward_fn
from tdflow.envs.maze import maze_physics
from tdflow.errors import TdflowError

# worlds.md §3.3 test vectors: (task, (x, y, vx, vy), u or None, r).
VECTORS = [
    ("reach_top_left", (-0.15, 0.15, 0, 0), (0, 0), 1.0),
    ("reach_top_left", (-0.10, 0.12, 0.05, 0), (0.5, -0.5), 0.557383),
    ("reach_bottom_right", (0.20, -0.10, 0, 0), (1, 1), 0.331070),
    ("reach_bottom_left_long", (0.25, 0, 0, 0.05), (0, 0), -5.0),
    ("reach_bottom_left_long", (-0.20, 0.25, 0.08, 0), (0, 0), 0.0),
    ("square", (0, 0.25, 0.07, 0), None, 0.7),
    ("square", (0.25, 0.25, 0.07, 0), None, 0.0),
    ("fast_slow", (0, 0.25, -0.045, 0), None, 1.0),
    ("fast_slow", (0.25, 0, 0, 0.085), None, 0.5),
    ("loop", (-0.12, 0.12, 0.08, 0.08), None, 1.0),
    ("loop", (0.10, -0.10, -0.07, -0.05), None, 0.528595),
    ("loop", (0, 0, 0, 0), None, 0.0),
]


@pytest.mark.parametrize("task,state,u,expected", VECTORS)
def test_reward_vectors_numpy_and_torch(task, state, u, expected):
    f = reward_fn(f"maze-{task}")
    s = np.array([state], dtype=np.float64)
    a = None if u is None else np.array([u], dtype=np.float64)
    r = f(s, a)
    assert isinstance(r, np.ndarray) and r.shape == (1,)
    assert r[0] == pytest.approx(expected, abs=5e-7)
    rt = f(torch.tensor(s), None if a is None else torch.tensor(a))
    assert isinstance(rt, torch.Tensor) and rt.shape == (1,)
    assert float(rt[0]) == pytest.approx(expected, abs=5e-7)


def test_reward_batched_shapes_and_no_action_means_zero_control():
    rng = np.random.default_rng(0)
    s = np.concatenate([rng.uniform(-0.29, 0.29, (5, 7, 2)), rng.uniform(-0.1, 0.1, (5, 7, 2))], axis=-1)
    f = reward_fn("maze-reach_top_right")
    assert f(s).shape == (5, 7)
    np.testing.assert_array_equal(f(s), f(s, np.zeros((5, 7, 2))))
    assert torch.allclose(f(torch.tensor(s, dtype=torch.float32)), torch.tensor(f(s), dtype=torch.float32))


def test_exorl_variant_has_the_narrow_margin():
    s = np.array([[0.05 - 0.15, 0.15, 0, 0]])  # 0.05 from the top-left goal
    assert reward_fn("maze-reach_top_left")(s)[0] == pytest.approx(0.705936, abs=5e-7)
    assert reward_fn("maze-reach_top_left", variant="exorl")(s)[0] == pytest.approx(0.000004, abs=5e-7)
    env = make("maze-reach_top_left", reward_variant="exorl")
    env.reset_to(np.array([-0.10, 0.15, 0.0, 0.0]))
    _, r, _ = env.step([0.0, 0.0])
    assert r < 1e-4
    with pytest.raises(TdflowError):
        reward_fn("maze-loop", variant="exorl")
    with pytest.raises(TdflowError):
        reward_fn("maze-reach_top_left", variant="bogus")


def test_compiled_walls_match_spec():
    physics = maze_physics()
    m, d = physics.model, physics.data
    assert not m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)  # contacts enabled
    for name, half in (("maze_y", (0.18, 0.02, 0.02)), ("maze_x", (0.02, 0.18, 0.02))):
        gid = m.geom(name).id
        extent = np.abs(d.geom_xmat[gid].reshape(3, 3)) @ m.geom_size[gid]
        np.testing.assert_allclose(extent, half, atol=1e-12)
        np.testing.assert_allclose(d.geom_xpos[gid], (0, 0, 0.02), atol=1e-12)
    target = m.geom("target").id
    assert m.geom_contype[target] == 0 and m.geom_conaffinity[target] == 0
    assert m.opt.timestep == pytest.approx(0.02)
    assert m.body_mass[m.body("pointmass").id] == pytest.approx(0.3)


def test_starts_in_top_left_room_from_seeded_rng():
    env = make("maze-reach_top_left", seed=0)
    starts = np.array([env.reset() for _ in range(200)])
    assert (starts[:, 0] >= -0.29).all() and (starts[:, 0] <= -0.15).all()
    assert (starts[:, 1] >= 0.15).all() and (starts[:, 1] <= 0.29).all()
    np.testing.assert_array_equal(starts[:, 2:], 0.0)
    # Spread over the whole room, not a point: U(-0.29, -0.15) x U(0.15, 0.29).
    assert np.ptp(starts[:, 0]) > 0.12 and np.ptp(starts[:, 1]) > 0.12
    # Seeded by the env seed, not numpy's global RNG.
    np.random.seed(123)
    first = make("maze-loop", seed=7).reset()
    np.random.seed(456)
    np.testing.assert_array_equal(first, make("maze-loop", seed=7).reset())
    assert not np.array_equal(first, make("maze-loop", seed=8).reset())


def _drive(env, start, waypoints, steps=600):
    """Proportional-derivative controller through a list of waypoints; returns the final obs."""
    obs = env.reset_to(np.array([*start, 0.0, 0.0]))
    k = 0
    for _ in range(steps):
        if np.linalg.norm(np.array(waypoints[k]) - obs[:2]) < 0.01 and k < len(waypoints) - 1:
            k += 1
        obs, _, _ = env.step(np.clip(30.0 * (np.array(waypoints[k]) - obs[:2]) - 3.0 * obs[2:], -1, 1))
    return obs


def test_cross_wall_blocks_the_centre():
    env = make("maze-loop")
    env.reset_to(np.array([-0.15, 0.15, 0.0, 0.0]))
    for _ in range(300):  # full push towards the bottom-right room, straight through the centre
        obs, _, _ = env.step([1.0, -1.0])
    assert obs[0] < -0.025 and obs[1] > 0.025  # stopped at the cross's corner, still top-left
    assert np.abs(obs[2:]).max() < 1e-6
    # Going straight right at y = 0.15 also stops at the vertical bar (x ≈ -0.0298, worlds.md §3.1).
    obs = _drive(env, (-0.15, 0.15), [(0.15, 0.15)], steps=300)
    assert obs[0] == pytest.approx(-0.0298, abs=5e-4)


@pytest.mark.parametrize("start,waypoints", [
    ((-0.15, 0.15), [(-0.15, 0.24), (0.15, 0.24), (0.15, 0.15)]),  # top gap: TL -> TR
    ((-0.15, 0.15), [(-0.24, 0.15), (-0.24, -0.15), (-0.15, -0.15)]),  # left gap: TL -> BL
    ((0.15, 0.15), [(0.24, 0.15), (0.24, -0.15), (0.15, -0.15)]),  # right gap: TR -> BR
    ((0.15, -0.15), [(0.15, -0.24), (-0.15, -0.24), (-0.15, -0.15)]),  # bottom gap: BR -> BL
])
def test_doorways_pass(start, waypoints):
    obs = _drive(make("maze-loop"), start, waypoints)
    np.testing.assert_allclose(obs[:2], waypoints[-1], atol=2e-3)  # reached the other room's centre


def test_terminal_speed_is_0_1():
    env = make("maze-square")
    env.reset_to(np.array([-0.28, 0.24, 0.0, 0.0]))  # the free top corridor
    speeds = []
    for _ in range(150):
        obs, _, _ = env.step([1.0, 0.0])
        speeds.append(obs[2])
    # Free-space Euler update with implicit damping: v' = 0.9375 v + 0.00625 u (worlds.md §3.1).
    assert speeds[0] == pytest.approx(0.00625, rel=1e-5)
    assert speeds[-1] == pytest.approx(0.1, abs=1e-5)
    assert obs[3] == 0.0


def test_episode_lasts_1000_steps():
    env = make("maze-fast_slow", seed=1)
    env.reset()
    lasts = [env.step([0.3, -0.2])[2] for _ in range(1000)]
    assert not any(lasts[:-1]) and lasts[-1]
    assert env.physics.data.time == pytest.approx(20.0)
    with pytest.raises(TdflowError):
        env.step([0.0, 0.0])
