"""Scripted controllers for the 8 point-mass maze tasks: the yardstick that the TD3 policies are measured by.

Each controller is a stateless feedback law ``obs (N, 4) = (x, y, vx, vy) -> action (N, 2)``, in two parts:

* a **desired velocity** ``v_d(x, y)`` per task, read off the task's reward (``tdflow.envs.rewards``) and the
  maze's layout (docs/worlds.md): four rooms, split by a "+" cross of bars whose arms end 0.18 from the
  centre, joined by doorways (for the ball's centre, 0.19..0.29 from the centre along the bar's axis); the
  ball (radius 0.01) moves in ``[-0.29, 0.29]^2``;
* a **one-step velocity tracker** on the simulator's exact per-axis dynamics ``v' = 0.9375 v + 0.00625 u``
  (implicit damping, docs/worlds.md): ``u = clip((v_d - 0.9375 v) / 0.00625, -1, 1)``. It saturates while the
  velocity changes and holds a steady speed ``|v| <= 0.1`` (the terminal speed at ``|u| = 1``) with the exact
  constant control. Each axis has its own motor, so a diagonal move is as fast per axis as a straight one.

The desired velocities:

* **reach tasks**: a path over the rooms (TL - TR - BR - BL - TL) to the goal's room, through the doorway
  waypoints ``(0, ±DOOR)``, ``(±DOOR, 0)`` at full speed (the faster axis saturated), then
  ``v_d = clip(REACH_K (goal - p), ±0.1)`` per axis in the goal's room, which stops at the goal with a
  vanishing control (the reward's ``small_control`` factor is 1 at ``u = 0``). The opposite room
  (bottom_right from the top-left start) is reached by whichever of its two paths is shorter from the current
  position, a choice that stays the same along the way.
* **reach_bottom_left_long**: away from the bottom-left goal the reward pays ``5 |v|`` for the clockwise
  direction in the outer bands ``|x| > 0.15`` or ``|y| > 0.15`` and charges ``100 |v|`` for the other one, so
  the controller tours clockwise, TL - TR - BR - BL, crossing every band the paid way, then stops at the goal.
  The short way, down the left doorway, must move down inside the left band for at least the ~0.05 of the
  doorway that lies outside the goal's reward zone, which costs ``100 * 0.05 / 0.02 = 250`` whatever the speed
  (docs/policies.md has the comparison).
* **loop**: the clockwise diamond ``|x| + |y| = 0.24`` at per-axis speed 0.07 (the reward asks for
  ``|v_i|`` in [0.06, 0.10] and the distance to the diamond below 0.02), with a normal correction towards it.
* **square**: clockwise along the outer bands ``|x|, |y| > 0.2`` at full speed (10 ``|v|`` clipped to 1), on
  the line ``|c| = SQUARE_LINE`` just outside the band's inner edge;
* **fast_slow**: counter-clockwise along the bands ``0.2 < |c| < 0.28``, fast (|v| = 0.1) up the right and
  down the left, slow (0.045, the middle of [0.04, 0.05]) leftwards on top and rightwards at the bottom.

The band tasks give no reward in a corner (two bands at once), so their lines run close to the inner edges and
the turns cut the corner. The constants were set on validation env seeds 5000-5009 (docs/policies.md).
"""

from __future__ import annotations

import numpy as np
import torch

from tdflow.envs.names import MAZE_TASKS, resolve
from tdflow.envs.rewards import MAZE_GOALS
from tdflow.errors import TdflowError
from tdflow.policies.base import Policy

DECAY = 0.9375  # v' = DECAY v + GAIN u per axis (docs/worlds.md, tests/envs/test_maze.py)
GAIN = 0.00625
V_MAX = 0.1  # terminal speed per axis at |u| = 1
DT = 0.02  # s per step
BAND_EDGE = 0.2  # inner edge of the square and fast_slow bands
DOOR = 0.225  # doorway waypoints (the gaps span 0.19..0.29 for the ball centre): (0, ±DOOR), (±DOOR, 0)
REACH_K = 6.0  # 1/s: the goal approach v_d = REACH_K (goal - p)
LOOP_SPEED, LOOP_R, LOOP_K = 0.07, 0.24, 4.0
SQUARE_LINE, SQUARE_K = 0.215, 6.0
FAST_SLOW_LINE, FAST_SLOW_K, SLOW = 0.225, 6.0, 0.045

# Rooms: 0 = TL, 1 = TR, 2 = BR, 3 = BL (clockwise). The doorway between rooms i and i+1 (mod 4):
_DOORS = np.array([[0.0, DOOR], [DOOR, 0.0], [0.0, -DOOR], [-DOOR, 0.0]])  # TL|TR, TR|BR, BR|BL, BL|TL
_GOAL_ROOM = {"reach_top_left": 0, "reach_top_right": 1, "reach_bottom_right": 2, "reach_bottom_left": 3}


def room_of(p: np.ndarray) -> np.ndarray:
    """``(N, 2)`` positions -> ``(N,)`` room index (0 TL, 1 TR, 2 BR, 3 BL) by the signs of x and y."""
    right, top = p[:, 0] >= 0.0, p[:, 1] >= 0.0
    return np.where(top, np.where(right, 1, 0), np.where(right, 2, 3))


def track(v_d: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The control that reaches velocity ``v_d`` in one step where it can, saturated at ±1: ``(N, 2)``."""
    return np.clip((v_d - DECAY * v) / GAIN, -1.0, 1.0)


def _full_speed(d: np.ndarray) -> np.ndarray:
    """Velocity along ``d (N, 2)`` with the larger axis at V_MAX (the fastest way there per axis)."""
    m = np.abs(d).max(axis=1, keepdims=True)
    return V_MAX * d / np.maximum(m, 1e-9)


def _approach(goal: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.clip(REACH_K * (goal - p), -V_MAX, V_MAX)


def _path_length(p: np.ndarray, waypoints: list[np.ndarray]) -> np.ndarray:
    total = np.zeros(len(p))
    cur = p
    for w in waypoints:
        total += np.linalg.norm(w - cur, axis=-1)
        cur = np.broadcast_to(w, p.shape)
    return total


def reach_velocity(p: np.ndarray, goal_room: int, goal: np.ndarray) -> np.ndarray:
    """Desired velocity ``(N, 2)`` of a reach task: doorway by doorway to ``goal_room``, then to ``goal``."""
    room = room_of(p)
    v_d = _approach(goal, p)
    steps_cw = (goal_room - room) % 4  # rooms to go clockwise; 3 means one step anticlockwise
    for r in range(4):
        sel = room == r
        if not sel.any():
            continue
        cw_door, acw_door = _DOORS[r], _DOORS[(r - 1) % 4]
        k = steps_cw[sel]
        q = p[sel]
        if (k == 2).any():  # the opposite room: the shorter of the two paths from here
            far_cw = [cw_door, _DOORS[(r + 1) % 4], goal]
            far_acw = [acw_door, _DOORS[(r - 2) % 4], goal]
            go_cw = _path_length(q, far_cw) <= _path_length(q, far_acw)
        else:
            go_cw = np.zeros(len(q), dtype=bool)
        door = np.where(((k == 1) | ((k == 2) & go_cw))[:, None], cw_door, acw_door)
        moving = k != 0
        out = v_d[sel]
        out[moving] = _full_speed(door[moving] - q[moving])
        v_d[sel] = out
    return v_d


def long_velocity(p: np.ndarray) -> np.ndarray:
    """reach_bottom_left_long: the clockwise tour TL -> TR -> BR -> BL, then the goal; ``(N, 2)``."""
    goal = np.asarray(MAZE_GOALS["reach_bottom_left"])
    room = room_of(p)
    v_d = _approach(goal, p)
    for r in (0, 1, 2):  # each room to its clockwise doorway
        sel = room == r
        v_d[sel] = _full_speed(_DOORS[r] - p[sel])
    return v_d


def loop_velocity(p: np.ndarray) -> np.ndarray:
    """maze-loop: clockwise on the diamond ``|x| + |y| = LOOP_R``, per-axis speed LOOP_SPEED, ``(N, 2)``."""
    x, y = p[:, 0], p[:, 1]
    sx = np.where(x <= 0.0, -1.0, 1.0)
    sy = np.where(y >= 0.0, 1.0, -1.0)
    # Clockwise tangent per quadrant: TL (+,+), TR (+,-), BR (-,-), BL (-,+) = (sy, -sx).
    tangent = np.stack([sy, -sx], axis=1)
    normal = np.stack([sx, sy], axis=1)  # outwards (per-axis signs; its length is sqrt 2)
    e = (np.abs(x) + np.abs(y) - LOOP_R) / np.sqrt(2.0)  # signed distance, > 0 outside
    c = np.clip(-LOOP_K * e, -V_MAX, V_MAX)
    v = LOOP_SPEED * tangent + c[:, None] * normal
    return np.clip(v, -V_MAX, V_MAX)


def descent_steps(drop: float) -> int:
    """Steps for a lateral move of ``drop`` from rest at saturated control (``v_t = V_MAX (1 - DECAY^t)``)."""
    y, v, t = 0.0, 0.0, 0
    while y < drop:
        v = DECAY * v + GAIN
        y += DT * v
        t += 1
    return t


def _band_velocity(p: np.ndarray, line: float, k: float, speeds: tuple[float, float, float, float],
                   clockwise: bool) -> np.ndarray:
    """Round the outer ring on the lines ``|c| = line``: the sector (by the larger of |x|, |y|) sets the
    along-band speed ``speeds[j]`` (sectors j = 0..3 in the tour's order from the top), the other axis steers
    to the line. A counter-clockwise tour is the clockwise one of the mirror image ``x -> -x``.

    The turn into the next band is cut: the lateral move (``line - BAND_EDGE``, at saturated control) starts so
    that it ends as the along-band coordinate reaches the band edge, i.e. the ball passes the corner square
    (two bands, no reward) through its inner corner point ``(±BAND_EDGE, ±BAND_EDGE)``.
    """
    m = np.array([1.0 if clockwise else -1.0, 1.0])
    q = p * m
    sector = np.where(q[:, 1] >= np.abs(q[:, 0]), 0,
                      np.where(q[:, 1] <= -np.abs(q[:, 0]), 2, np.where(q[:, 0] > 0, 1, 3)))
    lead = descent_steps(line - BAND_EDGE) * DT  # seconds of the lateral move
    v = np.zeros_like(p)
    for j in range(4):
        sel = sector == j
        if not sel.any():
            continue
        # Frame of sector j: (along the tour, outwards) = the position turned by +90 j degrees.
        c, sn = np.cos(np.pi / 2 * j), np.sin(np.pi / 2 * j)
        rot = np.array([[c, -sn], [sn, c]])
        f = q[sel] @ rot.T
        along = np.full(len(f), speeds[j])
        lateral = k * (line - f[:, 1])
        lateral[f[:, 0] > BAND_EDGE - lead * speeds[j]] = -V_MAX  # the corner cut
        v[sel] = np.stack([along, lateral], axis=1) @ rot  # back from the frame (rot is orthogonal)
    return np.clip(v * m, -V_MAX, V_MAX)


def desired_velocity(task: str, p: np.ndarray) -> np.ndarray:
    """``(N, 2)`` desired velocity of maze ``task`` (short name, e.g. ``"loop"``) at positions ``p (N, 2)``."""
    if task in _GOAL_ROOM:
        return reach_velocity(p, _GOAL_ROOM[task], np.asarray(MAZE_GOALS[task]))
    if task == "reach_bottom_left_long":
        return long_velocity(p)
    if task == "loop":
        return loop_velocity(p)
    if task == "square":
        return _band_velocity(p, SQUARE_LINE, SQUARE_K, (V_MAX,) * 4, clockwise=True)
    if task == "fast_slow":
        # Counter-clockwise: top leftwards slow, left downwards fast, bottom rightwards slow, right upwards fast.
        return _band_velocity(p, FAST_SLOW_LINE, FAST_SLOW_K, (SLOW, V_MAX, SLOW, V_MAX), clockwise=False)
    raise TdflowError(f"no scripted controller for maze task {task!r}; choose from {', '.join(MAZE_TASKS)}")


class ScriptedMazePolicy(Policy):
    """The scripted controller of one maze task (module docstring), as a :class:`~tdflow.policies.Policy`.

    ``ScriptedMazePolicy("maze-loop")(obs (N, 4)) -> action (N, 2)`` in [-1, 1]; deterministic and stateless.
    """

    def __init__(self, task: str) -> None:
        domain, short = resolve(task)
        if domain != "maze":
            raise TdflowError(f"scripted controllers exist for the maze tasks only, not {task!r}")
        self.task, self.short = task, short
        self.obs_dim, self.action_dim = 4, 2

    def check_compatible(self, task: str, obs_dim: int, action_dim: int, source: str = "") -> None:
        if task != self.task:
            raise TdflowError(f"{source or 'policy'}: the scripted controller of {self.task} cannot run {task}")

    def act_np(self, obs: np.ndarray) -> np.ndarray:
        """``(N, 4)`` float64 observations -> ``(N, 2)`` float64 actions."""
        obs = np.asarray(obs, dtype=np.float64)
        v_d = desired_velocity(self.short, obs[:, :2])
        return track(v_d, obs[:, 2:])

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(self.act_np(obs.detach().cpu().double().numpy()), dtype=torch.float32)


def scripted_policy(task: str) -> ScriptedMazePolicy:
    """The scripted controller of maze ``task`` (e.g. ``"maze-square"``)."""
    return ScriptedMazePolicy(task)
