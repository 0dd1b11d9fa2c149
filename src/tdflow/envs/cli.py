"""``tdflow tasks [--check] [--steps N]``: list the tasks; check batched rewards against the simulator.

The list holds the 23 built-in tasks and OGBench's 10 point-maze tasks (docs/ogbench.md), each with its domain;
without the ``ogbench`` package the OGBench tasks are listed by name with the extra that builds them.

``--check`` rolls out a uniform random policy in the real simulator for every task (``--steps`` steps,
spread over episodes of ``--episode-steps``), records the simulator's own reward ``r(s_{t+1}, a_t)``, the
float32 observation, the physics state and the action, and compares
``reward_fn(task)(ghm_state(domain, obs, physics), actions)`` with it. DMC episodes start from each
task's own initial-state distribution; maze episodes after the first start uniformly in the free space
(a random policy would otherwise stay in the top-left room and most maze rewards would be 0); OGBench episodes after
the first start around the task's goal, for the same reason. Two gaps are printed: from the
float32 observations the data sets store (``gap32``) and from the same observations in float64
(``gap64``, which isolates the reconstruction from storage rounding).
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402

from tdflow.cliargs import nonneg_int, positive_int
from tdflow.envs import all_task_names, domain_of, domains, ghm_state, make, reward_fn, task_names, throughput
from tdflow.envs import ogbench as og
from tdflow.errors import TdflowError  # noqa: E402
from tdflow.progress import progress_bar  # noqa: E402

MAZE_MAX_GAP = 1e-5  # the maze rewards are closed forms of the observation; float32 rounding only
DMC_MAX_GAP64 = 1e-9  # float64 observations: forward kinematics must reproduce the sensors
# OGBench's success is an indicator of the position: exact from float64 positions (gap64 = 0); float32 storage can
# flip it right at the success distance, so gap32 is reported but not bounded (docs/ogbench.md)
OGBENCH_MAX_GAP64 = 0.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--check", action="store_true",
                        help="compare the batched reward functions with the simulator's rewards")
    parser.add_argument("--steps", type=positive_int, default=2000, help="random-policy steps per task (default 2000)")
    parser.add_argument("--episode-steps", type=positive_int, default=200,
                        help="steps per episode within --steps (default 200; at most 1000)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="env and policy seed (default 0)")
    parser.add_argument("--tasks", nargs="*", default=None, help="only these task names")


def random_maze_state(rng: np.random.Generator) -> np.ndarray:
    """A physics state ``(4,)`` uniform over the ball's free space (joint box minus the cross dilated by
    the ball radius), with velocities uniform in [-0.1, 0.1] (the terminal speed)."""
    while True:
        x, y = rng.uniform(-0.29, 0.29, size=2)
        if not ((abs(x) < 0.03 and abs(y) < 0.19) or (abs(y) < 0.03 and abs(x) < 0.19)):
            return np.array([x, y, *rng.uniform(-0.1, 0.1, size=2)])


def rollout(name: str, steps: int, episode_steps: int, seed: int) -> dict[str, np.ndarray]:
    """Random-policy rollout of ``steps`` steps: post-step obs (float32 and float64), physics, actions,
    simulator rewards, each with ``steps`` rows."""
    env, rng = make(name, seed), np.random.default_rng(seed)
    per_episode = max(1, min(episode_steps, env.spec.episode_len))
    rec: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "obs64", "physics", "action", "reward")}
    for t in range(steps):
        if t % per_episode == 0:
            # A random policy never leaves the maze's top-left room, so after the first episode the
            # maze starts anywhere in the free space: every room, band and goal gets visited.
            if env.spec.domain == "maze" and t > 0:
                env.reset_to(random_maze_state(rng))
            elif env.spec.domain in og.DOMAINS and t > 0:
                # likewise an OGBench maze's goal is cells away from the start: later episodes start around
                # the goal, so that the success indicator is both 1 and 0 along the rollout
                env.reset_xy(env.goal + rng.uniform(-1.5, 1.5, size=2))  # type: ignore[attr-defined]
            else:
                env.reset()
        a = rng.uniform(-1.0, 1.0, size=env.spec.action_dim)
        obs, r, _ = env.step(a)
        for key, val in (("obs", obs), ("obs64", env.observation64()), ("physics", env.get_state()),
                         ("action", a), ("reward", np.float64(r))):
            rec[key].append(val)
    return {k: np.asarray(v) for k, v in rec.items()}


def check_task(name: str, steps: int, episode_steps: int, seed: int) -> dict[str, float]:
    """Max |batched reward - simulator reward| over a random rollout of task ``name``."""
    domain, data, f = domain_of(name), rollout(name, steps, episode_steps, seed), reward_fn(name)
    s32 = ghm_state(domain, data["obs"], data["physics"])
    s64 = ghm_state(domain, data["obs64"], data["physics"])
    return {
        "gap32": float(np.max(np.abs(f(s32, data["action"]) - data["reward"]))),
        "gap64": float(np.max(np.abs(f(s64, data["action"]) - data["reward"]))),
        "mean": float(np.mean(data["reward"])),
        "state_dim": int(s32.shape[1]),
    }


def ogbench_available() -> bool:
    """Whether the ``ogbench`` package (the extra) is installed."""
    try:
        og.require_ogbench()
    except TdflowError:
        return False
    return True


def _list() -> int:
    print(f"{'task':32s} {'domain':25s} {'obs':>4s} {'act':>4s} {'phys':>5s} {'state':>6s} {'len':>5s}")
    have_ogbench = ogbench_available()
    for name in all_task_names():
        domain = domain_of(name)
        if domain in og.DOMAINS and not have_ogbench:
            print(f"{name:32s} {domain:25s} (needs the ogbench extra: pip install 'tdflow[ogbench]')")
            continue
        env = make(name)
        s = env.spec
        print(f"{name:32s} {domain:25s} {s.obs_dim:4d} {s.action_dim:4d} {s.physics_dim:5d} {s.state_dim:6d} "
              f"{s.episode_len:5d}")
        close = getattr(env, "close", None)  # an OGBench task holds the package's environment
        if close is not None:
            close()
    return 0


def bound_ok(name: str, res: dict[str, float]) -> bool:
    """Whether a task's gaps are within the bound of its world (see the module docstring)."""
    if name.startswith("maze-"):
        return res["gap32"] <= MAZE_MAX_GAP
    if domain_of(name) in og.DOMAINS:
        return res["gap64"] <= OGBENCH_MAX_GAP64
    return res["gap64"] <= DMC_MAX_GAP64


def run(args: argparse.Namespace) -> int:
    if not args.check:
        return _list()
    if args.steps < 1 or not 1 <= args.episode_steps <= 1000:
        raise TdflowError(f"--steps must be >= 1 and --episode-steps in [1, 1000], got {args.steps}, "
                          f"{args.episode_steps}")
    # every task by default; OGBench's where its package is installed (--tasks names them explicitly)
    names = args.tasks or (all_task_names() if ogbench_available() else task_names())
    for n in names:
        domain_of(n)  # unknown names fail before any simulation
    print(f"{'task':30s} {'state':>5s} {'max|gap| f32':>13s} {'max|gap| f64':>13s} {'mean r':>9s}  ok")
    failed = []
    for name in progress_bar(names, desc="tasks --check"):
        res = check_task(name, args.steps, args.episode_steps, args.seed)
        ok = bound_ok(name, res)
        failed += [] if ok else [name]
        print(f"{name:30s} {res['state_dim']:5d} {res['gap32']:13.3e} {res['gap64']:13.3e} "
              f"{res['mean']:9.4f}  {'yes' if ok else 'NO'}", flush=True)
    print("\nsimulator throughput (random actions, resets included):")
    order = [*domains(), *og.DOMAINS]
    for domain in sorted({domain_of(n) for n in names}, key=order.index):
        print(f"  {domain:24s} {throughput(domain, args.steps, args.seed):10.0f} steps/s", flush=True)
    if failed:
        print(f"tdflow tasks --check: gap above bound for {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
