"""Batched reward functions on GHM states (worlds.md §3–6).

``reward_fn(name, variant=None)`` returns ``f(states, actions=None) -> rewards``:

* ``states``: GHM states ``(..., state_dim)`` (see :func:`tdflow.envs.ghm_state`), numpy or torch.
* ``actions``: ``(..., action_dim)`` agent actions in [-1, 1], or ``None``.
* returns ``(...)`` rewards, numpy float64 for numpy input, a torch tensor (input dtype and device)
  for torch input.

Maze rewards are closed forms of ``(x, y, vx, vy, u)`` written with element-wise operations only, so they
run natively on torch tensors. DMC rewards need the COM velocity, the angular momentum or the COM
height, which are not slices of the state: the generalised coordinates are rebuilt from the state and
MuJoCo forward kinematics is run row by row on a private ``MjData`` (worlds.md §4–6).

**Control term.** The maze reach rewards multiply by ``small_control(u)``. With ``actions=None`` the
control is taken as ``u = 0`` (``small_control = 1``), which is what ExORL / FB relabelling from stored
physics sees (``reset_context`` zeroes ``ctrl``). Pass the actions to get the online reward, which
uses the executed action. No DMC reward used here depends on the action.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np

from tdflow.envs import ogbench as og
from tdflow.envs.names import resolve
from tdflow.envs.registry import _simulator
from tdflow.envs.tolerance import tolerance
from tdflow.errors import TdflowError

INF = math.inf

# Goal constants of the reach tasks (the target geom is never read by a reward).
MAZE_GOALS: dict[str, tuple[float, float]] = {
    "reach_top_left": (-0.15, 0.15),
    "reach_top_right": (0.15, 0.15),
    "reach_bottom_left": (-0.15, -0.15),
    "reach_bottom_right": (0.15, -0.15),
}
REACH_SIZE = 0.015
# Reach margins: the Meta / offline_rl variant (default) is 6x the ExORL one.
MAZE_MARGINS: dict[str, float] = {"meta": 6 * REACH_SIZE, "exorl": REACH_SIZE}
MAZE_VARIANTS = tuple(MAZE_MARGINS)

RewardFn = Callable[..., Any]


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def _where(cond: Any, a: Any, b: Any) -> Any:
    if isinstance(cond, (bool, np.bool_)):  # unbatched (simulator) path: no 0-d arrays
        return a if cond else b
    if _is_torch(cond):
        # start-up cost: torch is imported only for torch inputs
        import torch

        return torch.where(cond, a, b)
    return np.where(cond, a, b)


def _lin(z: Any, lo: float, hi: float, margin: float) -> Any:
    """``L(z; lo, hi, m)``: linear tolerance with value 0 at the margin (worlds.md §3.3)."""
    return tolerance(z, (lo, hi), margin, "linear", 0.0)


def _small_control(actions: Any, like: Any) -> Any:
    """``(4 + mean_i tolerance(u_i, (0, 0), 1, quadratic, 0)) / 5``; exactly 1 for ``actions=None``."""
    if actions is None:
        return 1.0 + 0.0 * like
    return (4.0 + tolerance(actions, (0.0, 0.0), 1.0, "quadratic", 0.0).mean(-1)) / 5.0


def _reach(x: Any, y: Any, goal: tuple[float, float], margin: float, actions: Any) -> Any:
    dist = ((x - goal[0]) ** 2 + (y - goal[1]) ** 2) ** 0.5
    near = tolerance(dist, (0.0, REACH_SIZE), margin, "gaussian", 0.1)
    return near * _small_control(actions, x)


def _single_band(bands: list[Any], terms: list[Any]) -> Any:
    """Sum of the active band's term, or 0 where more than one band is active (corners)."""
    count = sum(b * 1.0 for b in bands)
    total = sum(b * t for b, t in zip(bands, terms))
    return _where(count > 1.5, 0.0 * total, total)


def _bottom_left_long(x: Any, y: Any, vx: Any, vy: Any, actions: Any) -> Any:
    r0 = _reach(x, y, MAZE_GOALS["reach_bottom_left"], MAZE_MARGINS["meta"], actions)

    def c(z: Any) -> Any:
        return z.clip(-0.1, 0.1)

    # Clockwise tour top -> right -> bottom; the wrong direction in a band costs 100x.
    terms = [
        c(vx) * _where(vx >= 0, 5.0 + 0.0 * vx, 100.0 + 0.0 * vx),
        -c(vy) * _where(vy <= 0, 5.0 + 0.0 * vy, 100.0 + 0.0 * vy),
        c(vy) * _where(vy >= 0, 5.0 + 0.0 * vy, 100.0 + 0.0 * vy),
        -c(vx) * _where(vx <= 0, 5.0 + 0.0 * vx, 100.0 + 0.0 * vx),
    ]
    shaping = _single_band([y > 0.15, x > 0.15, x < -0.15, y < -0.15], terms)
    return _where(r0 < 0.01, shaping, r0)


def _loop(x: Any, y: Any, vx: Any, vy: Any) -> Any:
    left, top = x <= 0, y >= 0
    # Diamond a x + b y + c = 0 through (±0.24, 0), (0, ±0.24): a = +1 in TL and BR, else -1; b = -1.
    a = _where(left == top, 1.0 + 0.0 * x, -1.0 + 0.0 * x)
    c = _where(top, 0.24 + 0.0 * x, -0.24 + 0.0 * x)
    dist = abs(a * x - y + c) / math.sqrt(2.0)
    on_line = _lin(dist, 0.0, 0.02, 0.02)
    vx_ok = _where(top, _lin(vx, 0.06, 0.10, 0.01), _lin(vx, -0.10, -0.06, 0.01))
    vy_ok = _where(left, _lin(vy, 0.06, 0.10, 0.01), _lin(vy, -0.10, -0.06, 0.01))
    return (on_line + vx_ok + vy_ok) / 3.0


def _square(x: Any, y: Any, vx: Any, vy: Any) -> Any:
    terms = [
        10.0 * vx.clip(0.0, 0.1),
        10.0 * abs(vy.clip(-0.1, 0.0)),
        10.0 * vy.clip(0.0, 0.1),
        10.0 * abs(vx.clip(-0.1, 0.0)),
    ]
    return _single_band([y > 0.2, x > 0.2, x < -0.2, y < -0.2], terms)


def _fast_slow(x: Any, y: Any, vx: Any, vy: Any) -> Any:
    bands = [(y > 0.2) & (y < 0.28), (x > 0.2) & (x < 0.28), (x > -0.28) & (x < -0.2), (y > -0.28) & (y < -0.2)]
    terms = [
        _lin(vx, -0.05, -0.04, 0.01),  # top: slow leftwards
        _lin(vy, 0.09, 0.10, 0.01),  # right: fast upwards
        _lin(vy, -0.10, -0.09, 0.01),  # left: fast downwards
        _lin(vx, 0.04, 0.05, 0.01),  # bottom: slow rightwards
    ]
    return _single_band(bands, terms)


def maze_reward(task: str, states: Any, actions: Any = None, variant: str | None = None) -> Any:
    """Maze reward of ``task`` for GHM states ``(..., 4)`` = ``(x, y, vx, vy)``; returns ``(...)``."""
    variant = variant or "meta"
    if variant not in MAZE_VARIANTS:
        raise TdflowError(f"maze reward variant {variant!r} unknown; choose from {', '.join(MAZE_VARIANTS)}")
    if variant != "meta" and task not in MAZE_GOALS:
        raise TdflowError(f"reward variant {variant!r} exists only for the reach tasks, not maze-{task}")
    if not _is_torch(states):
        states = np.asarray(states, dtype=np.float64)
        actions = None if actions is None else np.asarray(actions, dtype=np.float64)
    if states.shape[-1] != 4:
        raise TdflowError(f"maze-{task} reward: states must have last dim 4, got shape {tuple(states.shape)}")
    if actions is not None and actions.shape[-1] != 2:
        raise TdflowError(f"maze-{task} reward: actions must have last dim 2, got {tuple(actions.shape)}")
    x, y, vx, vy = states[..., 0], states[..., 1], states[..., 2], states[..., 3]
    if task in MAZE_GOALS:
        return _reach(x, y, MAZE_GOALS[task], MAZE_MARGINS[variant], actions)
    if task == "reach_bottom_left_long":
        return _bottom_left_long(x, y, vx, vy, actions)
    return {"loop": _loop, "square": _square, "fast_slow": _fast_slow}[task](x, y, vx, vy)


# ----------------------------------------------------------------------------------------------------
# DMC: rewards as functions of physical quantities (h, up, v, L, zz, vx, z_com).


def _walker_stand(q: dict[str, np.ndarray]) -> np.ndarray:
    standing = tolerance(q["h"], (1.2, INF), 0.6, "gaussian", 0.1)
    return (3.0 * standing + (1.0 + q["up"]) / 2.0) / 4.0


def _walker_move(speed: float) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
    def f(q: dict[str, np.ndarray]) -> np.ndarray:
        move = tolerance(q["v"], (speed, INF), speed / 2, "linear", 0.5)
        return _walker_stand(q) * (5.0 * move + 1.0) / 6.0

    return f


def _walker_flip(q: dict[str, np.ndarray]) -> np.ndarray:
    return _walker_stand(q) * (5.0 * tolerance(q["L"], (5.0, INF), 5.0, "linear", 0.0) + 1.0) / 6.0


def _signed(key: str, sign: float, speed: float) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
    """``tolerance(sign * q[key], (speed, inf), margin=speed, linear, 0) = clip(sign*q/speed, 0, 1)``."""
    return lambda q: tolerance(sign * q[key], (speed, INF), speed, "linear", 0.0)


def _quad_upright(q: dict[str, np.ndarray]) -> np.ndarray:
    return tolerance(q["zz"], (1.0, INF), 2.0, "linear", 0.0)


def _quad_move(speed: float) -> Callable[[dict[str, np.ndarray]], np.ndarray]:
    return lambda q: _quad_upright(q) * tolerance(q["vx"], (speed, INF), speed, "linear", 0.5)


def _quad_jump(q: dict[str, np.ndarray]) -> np.ndarray:
    return _quad_upright(q) * tolerance(q["z_com"], (1.0, INF), 1.0, "linear", 0.5)


# name -> (quantities needed, reward of the quantities)
DMC_REWARDS: dict[str, tuple[tuple[str, ...], Callable[[dict[str, np.ndarray]], np.ndarray]]] = {
    "walker-stand": (("h", "up"), _walker_stand),
    "walker-walk": (("h", "up", "v"), _walker_move(1.0)),
    "walker-run": (("h", "up", "v"), _walker_move(8.0)),
    "walker-flip": (("h", "up", "L"), _walker_flip),
    "walker-spin": (("L",), _signed("L", 1.0, 10.0)),
    "cheetah-run": (("v",), _signed("v", 1.0, 10.0)),
    "cheetah-run_backward": (("v",), _signed("v", -1.0, 10.0)),
    "cheetah-walk": (("v",), _signed("v", 1.0, 2.0)),
    "cheetah-walk_backward": (("v",), _signed("v", -1.0, 2.0)),
    "cheetah-flip": (("L",), _signed("L", 1.0, 5.0)),
    "cheetah-flip_backward": (("L",), _signed("L", -1.0, 5.0)),
    "quadruped-stand": (("zz",), _quad_upright),
    "quadruped-walk": (("zz", "vx"), _quad_move(0.5)),
    "quadruped-run": (("zz", "vx"), _quad_move(5.0)),
    "quadruped-jump": (("zz", "z_com"), _quad_jump),
}


@cache
def _kinematics(domain: str) -> Any:
    # MuJoCo's forward kinematics, loaded on the first DMC reward (not at import; see envs/registry.py).
    return _simulator(domain).Kinematics(domain)


def _dmc_reward_fn(name: str) -> RewardFn:
    domain = name.split("-", 1)[0]
    needs, reward = DMC_REWARDS[name]

    def f(states: Any, actions: Any = None) -> Any:
        torch_in = _is_torch(states)
        ref = states
        arr = states.detach().cpu().double().numpy() if torch_in else np.asarray(states, dtype=np.float64)
        kin = _kinematics(domain)
        if arr.ndim < 1 or arr.shape[-1] != kin.state_dim:
            raise TdflowError(
                f"{name} reward: states must have last dim {kin.state_dim}, got shape {tuple(arr.shape)}"
            )
        flat = arr.reshape(-1, kin.state_dim)
        r = np.asarray(reward(kin.quantities(flat, needs)), dtype=np.float64).reshape(arr.shape[:-1])
        if torch_in:
            # start-up cost: torch is imported only for torch inputs
            import torch

            return torch.as_tensor(r, dtype=ref.dtype, device=ref.device)
        return r

    f.__doc__ = f"Batched reward of {name}: states (..., state_dim) -> rewards (...); actions are unused."
    return f


def reward_fn(name: str, variant: str | None = None) -> RewardFn:
    """The batched reward of task ``name`` (e.g. ``"maze-loop"``, ``"walker-run"``).

    Args:
        name: a task name from :func:`tdflow.envs.task_names`.
        variant: maze reach tasks only: ``"meta"`` (default, margin 0.09) or ``"exorl"`` (margin 0.015).

    Returns:
        ``f(states (..., state_dim), actions (..., action_dim) | None) -> rewards (...)``.
    """
    domain, task = resolve(name)

    if domain in og.DOMAINS:
        if variant not in (None, "default"):
            raise TdflowError(f"reward variant {variant!r} is only defined for the maze reach tasks, not {name}")
        og.maze_info(domain)  # the package and its goals now, not at the first call

        def g(states: Any, actions: Any = None) -> Any:
            return og.reward(domain, task, states)

        g.__doc__ = f"OGBench success of {name}: 1{{||xy - goal|| <= tol}} on (..., 2) states -> (...)."
        return g
    if domain == "maze":
        maze_reward(task, np.zeros((1, 4)), None, variant)  # validate the variant now, not at first call

        def f(states: Any, actions: Any = None) -> Any:
            return maze_reward(task, states, actions, variant)

        f.__doc__ = f"Batched reward of maze-{task} ({variant or 'meta'}): (..., 4) -> (...)."
        return f
    if variant not in (None, "default"):
        raise TdflowError(f"reward variant {variant!r} is only defined for the maze reach tasks, not {name}")
    return _dmc_reward_fn(f"{domain}-{task}")
