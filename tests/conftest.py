import atexit
import os
import shutil
import tempfile

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "disable")
# Ray workers (the tests' own ray.init, `ray start` clusters) at the test's priority rather than Ray's default
# niceness 15, under which a loaded machine starves them past the kill tests' watch timeouts.
os.environ.setdefault("RAY_worker_niceness", str(os.nice(0)))
# The caches that default to the home folder (~/.cache/tdflow: ground truths, read-only datasets' arrays) or to
# the working directory (runs/cache) go to a folder of this test process instead, so that no test reads
# what an earlier run left there and the pytest-xdist workers of `make test` never share a cache.
# (A worker inherits the controller's folder, marked by TDFLOW_TEST_CACHE, and makes its own; a TDFLOW_CACHE
# set by the user is kept.)
if os.environ.get("TDFLOW_CACHE", "") in ("", os.environ.get("TDFLOW_TEST_CACHE")):
    os.environ["TDFLOW_CACHE"] = os.environ["TDFLOW_TEST_CACHE"] = tempfile.mkdtemp(prefix="tdflow-test-cache-")
    atexit.register(shutil.rmtree, os.environ["TDFLOW_CACHE"], True)
# TrainConfig.amp defaults to "auto", which probes the CPU's bf16 speed: force fp32 so every test trains in
# the same precision on every machine (tests/core/test_amp_auto.py unsets it to test the probe itself).
os.environ.setdefault("TDFLOW_AMP_PROBE", "none")
# The CI machine has 2 cores; one intra-op thread avoids oversubscription when pytest and torch compete.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _denormals_as_at_start():
    """Each test starts with denormal floats kept, whatever the tests before it in this process ran.

    The long-running commands (rows, demo, data collection, the accuracy and OGBench benches) train with
    flush-to-zero on (``tdflow.training.precision.flush_denormals``, which puts the previous mode back), and
    that CPU mode also rounds a Python float such as ``nextafter(0, -inf)`` to zero in comparisons: a test
    that leaves it on would make a config range test pass or fail by which files its worker had run first.
    """
    yield
    torch.set_flush_denormal(False)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


def _write_random_exorl(folder, task: str, episodes: int, seed: int = 0) -> None:
    """``episodes`` uniform-random maze episodes of ``task`` from the real simulator, in ExORL format."""
    import numpy as np

    from tdflow.data import make_episode, write_episode
    from tdflow.envs import make

    env = make(task, seed=seed)
    rng = np.random.default_rng(seed)
    for i in range(episodes):
        obs, phys, act, rew = [env.reset()], [env.get_state()], [np.zeros(2)], [0.0]
        last = False
        while not last:
            a = rng.uniform(-1, 1, 2)
            o, r, last = env.step(a)
            obs.append(o), phys.append(env.get_state()), act.append(a), rew.append(r)
        write_episode(folder, i, make_episode(np.array(obs), np.array(act), np.array(rew), np.array(phys)))


@pytest.fixture(scope="session")
def write_random_exorl():
    """The writer of :func:`_write_random_exorl` (a fixture, so test packages share it without imports)."""
    return _write_random_exorl


# The slowest test files, slowest first (per-file times of `make test`, measured 2026-12-17). `make test` hands
# whole files to its 2 pytest-xdist workers in collection order (--dist loadfile), so a slow file collected
# last runs alone at the end while the other worker idles; starting with the slowest files leaves only short
# ones for the end (longest-processing-time-first scheduling). The order changes when tests run, not what runs.
# pytest-xdist re-sorts the files by their number of tests unless told not to (--no-loadscope-reorder, which the
# Makefile passes): that sort put these files, which hold one or two tests each, last.
SLOW_FILES_FIRST = (
    "tests/learning/test_exact_worlds.py",
    "tests/learning/test_policy_conditioned_learning.py",
    "tests/learning/test_exact_worlds_diffusion.py",
    "tests/planning/test_study.py",
    "tests/runs/test_executors.py",
    "tests/runs/test_study_executors.py",
    "tests/core/test_models.py",  # its torch.compile test fills an empty inductor cache (~40 s on a fresh machine)
    "tests/gradvar/test_theory.py",
    "tests/test_cli_polish.py",
    "tests/core/test_smoke.py",
    "tests/experiments/test_runner.py",
    "tests/data/test_demo.py",
    "tests/planning/test_plan_cli.py",
    "tests/bench/test_sampler.py",
    "tests/bench/test_accuracy.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {path: i for i, path in enumerate(SLOW_FILES_FIRST)}
    root = str(config.rootpath)
    items.sort(key=lambda item: rank.get(os.path.relpath(str(item.path), root), len(rank)))  # stable sort
