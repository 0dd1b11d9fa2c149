"""The point-mass maze (worlds.md §3), re-created in MJCF and run through dm_control.

The world is ``assets/point_mass_maze.xml`` (written for tdflow from the spec's facts). Its XML variants
differ only in where the visual target sphere sits: the four reach goals and ``nogoal`` (off-map, used
by loop, square and fast_slow). The simulation is MuJoCo's, through ``dm_control.mujoco.Physics``; the
task is a ``dm_control.suite.base.Task``.

Initial state: x ~ U(-0.29, -0.15), y ~ U(0.15, 0.29) (the top-left room), qvel = 0, drawn from the
task's own ``numpy.random.RandomState(seed)``. The originals draw it from numpy's *global* RNG, so their
starts are not seed-reproducible (worlds.md §8.4); ours are. The originals first let the suite
randomiser draw both joints U(-0.29, 0.29) and then overwrite them; that extra draw only advances the
RNG, and we skip it.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections import OrderedDict
from functools import cache
from importlib import resources

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402
from dm_control import mujoco  # noqa: E402
from dm_control.mujoco.wrapper.mjbindings import enums  # noqa: E402
from dm_control.rl import control  # noqa: E402
from dm_control.suite import base, common  # noqa: E402

from tdflow.envs.names import MAZE_TASKS  # noqa: E402
from tdflow.envs.rewards import MAZE_GOALS, maze_reward  # noqa: E402
from tdflow.errors import TdflowError  # noqa: E402

TIME_LIMIT = 20.0  # seconds; no control_timestep, so 1000 physics steps of 0.02 s
START_X = (-0.29, -0.15)
START_Y = (0.15, 0.29)

# XML variant -> position of the (visual-only) target geom.
XML_VARIANTS: dict[str, tuple[float, float, float]] = {
    **{task: (gx, gy, 0.01) for task, (gx, gy) in MAZE_GOALS.items()},
    "nogoal": (-1.0, -1.0, 0.01),
}


def xml_variant(task: str) -> str:
    """The XML variant a task runs in (worlds.md §3.1 goals table)."""
    if task in MAZE_GOALS:
        return task
    if task == "reach_bottom_left_long":
        return "reach_bottom_left"
    return "nogoal"


@cache
def maze_xml(variant: str = "nogoal") -> str:
    """The MJCF text of one XML variant (``reach_*`` or ``nogoal``)."""
    if variant not in XML_VARIANTS:
        raise TdflowError(f"maze XML variant {variant!r} unknown; choose from {', '.join(XML_VARIANTS)}")
    text = resources.files("tdflow.envs").joinpath("assets/point_mass_maze.xml").read_text()
    root = ET.fromstring(text)
    target = root.find(".//geom[@name='target']")
    assert target is not None, "point_mass_maze.xml lost its target geom"
    target.set("pos", " ".join(f"{c:g}" for c in XML_VARIANTS[variant]))
    return ET.tostring(root, encoding="unicode")


def maze_physics(variant: str = "nogoal") -> mujoco.Physics:
    """A fresh ``dm_control.mujoco.Physics`` of the maze (suite materials/skybox from dm_control)."""
    return mujoco.Physics.from_xml_string(maze_xml(variant), common.ASSETS)


@cache
def wall_boxes() -> np.ndarray:
    """The maze's walls seen from above, read from its MJCF model: ``(W, 4)`` float64 rows
    ``(x_min, x_max, y_min, y_max)``, one per wall geom in the model's order (the 4 outer walls, then the 2 arms
    of the cross).

    A wall is a collidable geom of the world body other than the floor (a plane whose normal is vertical). A box
    spans its world-frame extent; an outer wall is a plane (infinite for collision) drawn over its visual size,
    so its box has zero width across its normal: a line segment.
    """
    physics = maze_physics()
    physics.forward()  # the geoms' world frames
    m, d = physics.model, physics.data
    out = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] != 0 or not (m.geom_contype[g] or m.geom_conaffinity[g]):
            continue
        rot = d.geom_xmat[g].reshape(3, 3)
        size = np.array(m.geom_size[g], dtype=np.float64)
        if m.geom_type[g] == enums.mjtGeom.mjGEOM_PLANE:
            if abs(rot[2, 2]) > 0.5:  # the floor
                continue
            size[2] = 0.0  # a plane has no thickness
        elif m.geom_type[g] != enums.mjtGeom.mjGEOM_BOX:
            raise TdflowError(f"maze wall geom {m.geom(g).name!r} is neither a box nor a plane; update wall_boxes")
        half = np.abs(rot) @ size
        x, y = d.geom_xpos[g, :2]
        out.append((x - half[0], x + half[0], y - half[1], y + half[1]))
    boxes = np.round(np.array(out, dtype=np.float64), 12)  # the rotations' round-off
    boxes.flags.writeable = False
    return boxes


class MazeTask(base.Task):
    """One of the 8 maze tasks; reward from the post-step physics with ``ctrl`` = the action just applied."""

    def __init__(self, task: str, variant: str | None = None, random: int | None = None) -> None:
        if task not in MAZE_TASKS:
            raise TdflowError(f"maze task {task!r} unknown; choose from {', '.join(MAZE_TASKS)}")
        maze_reward(task, np.zeros((1, 4)), None, variant)  # reject a bad variant at construction
        self._task = task
        self._variant = variant
        super().__init__(random=random)

    def initialize_episode(self, physics: mujoco.Physics) -> None:
        # Top-left room, from the task's seeded RandomState (not numpy's global RNG).
        physics.named.data.qpos["root_x"] = self.random.uniform(*START_X)
        physics.named.data.qpos["root_y"] = self.random.uniform(*START_Y)
        physics.named.data.qvel[:] = 0.0
        super().initialize_episode(physics)

    def get_observation(self, physics: mujoco.Physics) -> OrderedDict:
        obs = OrderedDict()
        obs["position"] = physics.data.qpos.copy()
        obs["velocity"] = physics.data.qvel.copy()
        return obs

    def get_reward(self, physics: mujoco.Physics) -> float:
        # The ball's position from the geom frame (what ExORL's reach reward reads), the velocity
        # from qvel and the control from data.ctrl: the simulator's own view of the state.
        x, y = physics.named.data.geom_xpos["pointmass"][:2]
        vx, vy = physics.named.data.qvel[["root_x", "root_y"]]
        # One unbatched row: the reward math then runs on scalars (tolerance's fast path).
        state = np.array([x, y, vx, vy], dtype=np.float64)
        ctrl = np.array(physics.data.ctrl, dtype=np.float64)
        return float(maze_reward(self._task, state, ctrl, self._variant))


def make_maze(task: str, seed: int = 0, variant: str | None = None) -> control.Environment:
    """The dm_control ``Environment`` of maze ``task`` (1000 steps of 0.02 s)."""
    physics = maze_physics(xml_variant(task))
    return control.Environment(physics, MazeTask(task, variant, random=seed), time_limit=TIME_LIMIT)
