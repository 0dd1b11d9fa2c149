"""The ring world's mode test: exact samples pass it, samples in the wrong proportions or off the ring fail."""

import torch

from tdflow.envs.toy import RingWorld
from tdflow.eval.exact import evaluation_points, ring_mode_test

GAMMA = 0.9


def _setup():
    world = RingWorld()
    s, a = evaluation_points(world, 8, torch.Generator().manual_seed(0))
    return world, s, a


def test_exact_samples_pass():
    world, s, a = _setup()
    x = world.successor_sample(s, a, GAMMA, 2000, torch.Generator().manual_seed(1))
    out = ring_mode_test(world, x, s, a, GAMMA)
    assert out["off_ring"] == 0.0 and out["modes_hit"] == 1.0
    assert out["median_p"] > 0.05 and out["frac_p_below_0.01"] <= 0.25
    assert out["tv"] < 0.05


def test_wrong_proportions_and_off_ring_mass_fail():
    world, s, a = _setup()
    g = torch.Generator().manual_seed(2)
    # every blob equally likely: the right support, the wrong weights
    z = torch.randint(world.config.num_nodes, (2000, s.shape[0]), generator=g)
    uniform = world.centres[z] + 0.02 * torch.randn(2000, s.shape[0], 2, generator=g, dtype=torch.float64)
    out = ring_mode_test(world, uniform, s, a, GAMMA)
    assert out["frac_p_below_0.01"] == 1.0 and out["tv"] > 0.2
    # exact samples blurred off the discs
    x = world.successor_sample(s, a, GAMMA, 2000, g)
    blurred = x + 0.3 * torch.randn(x.shape, generator=g)
    assert ring_mode_test(world, blurred, s, a, GAMMA)["off_ring"] > 0.3


def test_too_few_samples_on_the_ring_give_no_test_not_an_error():
    """With almost every sample off the ring no cell reaches the expected count of 5: the condition's χ² and
    p are NaN (no test), and the other statistics are still computed."""
    world, s, a = _setup()
    x = world.successor_sample(s, a, GAMMA, 4, torch.Generator().manual_seed(3))
    out = ring_mode_test(world, x, s, a, GAMMA)
    assert all(v != v for v in out["p_value"]) and out["frac_p_below_0.01"] == 0.0
    assert out["off_ring"] == 0.0 and 0.0 < out["modes_hit"] <= 1.0
