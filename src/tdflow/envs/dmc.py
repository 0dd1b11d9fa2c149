"""Walker, cheetah and quadruped tasks (worlds.md §4–6) on the dm-control package's own XMLs.

Suite tasks (walker stand/walk/run, cheetah run, quadruped walk/run) are the suite's environments,
unchanged (dispatch rule of worlds.md §7); the cheetah's XML asks for its total mass with the compiler
attribute ``settotalmass``, deprecated in MuJoCo 4, so it is compiled without it and given the same mass
afterwards (:func:`set_total_mass`: the same model, field for field, and no deprecation notice).
The custom tasks (walker flip/spin, cheetah run_backward/
walk/walk_backward/flip/flip_backward, quadruped stand/jump) are ``base.Task`` subclasses of the suite
tasks that only replace ``get_reward``; their rewards are written here from the spec's math, reading
the simulator's own sensors (``subtreelinvel``, ``subtree_angmom``, ``center_of_mass``).

:class:`Kinematics` rebuilds generalised coordinates from GHM states and runs MuJoCo forward kinematics
on a private ``MjData``; ``tdflow.envs.rewards`` uses it for the batched rewards.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable

os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control.rl import control  # noqa: E402
from dm_control.suite import cheetah, common, quadruped, walker  # noqa: E402

from tdflow.envs.names import DOMAIN_DIMS  # noqa: E402
from tdflow.envs.tolerance import tolerance  # noqa: E402

INF = math.inf
QUADRUPED_FLOOR = 10  # floor half-size of the custom quadruped tasks (rendering only)


class WalkerAngular(walker.PlanarWalker):
    """Walker flip (URLB/ExORL/FB) and spin (offline_rl): rewards on the angular momentum ``L``."""

    def __init__(self, kind: str, random: int | None = None) -> None:
        self._kind = kind
        super().__init__(move_speed=0.0, random=random)

    def get_reward(self, physics: walker.Physics) -> float:
        # y-angular momentum of the whole walker about its COM; fresh after each step because the
        # subtreelinvel sensor forces MuJoCo's subtree-velocity pass.
        ang = float(physics.named.data.subtree_angmom["torso"][1])
        if self._kind == "spin":
            return float(tolerance(ang, (10.0, INF), 10.0, "linear", 0.0))
        standing = tolerance(physics.torso_height(), (1.2, INF), 0.6, "gaussian", 0.1)
        stand_r = (3.0 * standing + (1.0 + physics.torso_upright()) / 2.0) / 4.0
        return float(stand_r * (5.0 * tolerance(ang, (5.0, INF), 5.0, "linear", 0.0) + 1.0) / 6.0)


class CheetahSigned(cheetah.Cheetah):
    """Cheetah run_backward / walk / walk_backward / flip / flip_backward: ``clip(sign*q/speed, 0, 1)``."""

    def __init__(self, quantity: str, sign: float, speed: float, random: int | None = None) -> None:
        self._quantity, self._sign, self._speed = quantity, sign, speed
        super().__init__(random=random)

    def get_reward(self, physics: cheetah.Physics) -> float:
        if self._quantity == "v":
            q = float(physics.speed())  # torso subtreelinvel x: the COM velocity
        else:
            q = float(physics.named.data.subtree_angmom["torso"][1])
        return float(tolerance(self._sign * q, (self._speed, INF), self._speed, "linear", 0.0))


class QuadrupedTask(quadruped.Move):
    """Quadruped stand and jump (URLB/ExORL/FB); initial state and observation of the suite ``Move``."""

    def __init__(self, kind: str, random: int | None = None) -> None:
        self._kind = kind
        super().__init__(desired_speed=0.0, random=random)

    def get_reward(self, physics: quadruped.Physics) -> float:
        upright = tolerance(physics.torso_upright(), (1.0, INF), 2.0, "linear", 0.0)
        if self._kind == "stand":
            return float(upright)
        z_com = float(physics.named.data.sensordata["center_of_mass"][2])
        return float(upright * tolerance(z_com, (1.0, INF), 1.0, "linear", 0.5))


def _walker_custom(kind: str) -> Callable[[int], control.Environment]:
    def build(seed: int) -> control.Environment:
        physics = walker.Physics.from_xml_string(*walker.get_model_and_assets())
        return control.Environment(physics, WalkerAngular(kind, random=seed), time_limit=25,
                                   control_timestep=0.025)

    return build


_TOTAL_MASS = re.compile(rb'\s+settotalmass="([^"]*)"')


def without_total_mass(xml: bytes) -> tuple[bytes, float | None]:
    """``xml`` without the compiler's ``settotalmass`` attribute (deprecated in MuJoCo 4: compiling it logs a
    notice), and the total mass it asked for (None if it has none)."""
    m = _TOTAL_MASS.search(xml)
    return (xml, None) if m is None else (_TOTAL_MASS.sub(b"", xml, count=1), float(m.group(1)))


def set_total_mass(model: mujoco.MjModel, total: float) -> None:
    """Give a compiled model the total mass ``settotalmass`` would have given it at compile time: masses and
    inertias scaled (``mj_setTotalmass``), the constants they enter recomputed (``mj_setConst``), and the
    compiler's mean mass and mean inertia statistics, summed in the compiler's order. The result equals the
    model compiled with the attribute, field for field (``tests/envs/test_total_mass.py``)."""
    mujoco.mj_setTotalmass(model, total)
    mujoco.mj_setConst(model, mujoco.MjData(model))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    inertia = 0.0
    for v in np.diag(full):
        inertia += float(v)
    mass = 0.0
    for i in range(1, model.nbody):
        mass += float(model.body_mass[i])
    model.stat.meaninertia = inertia / max(1, model.nv)
    model.stat.meanmass = mass / max(1, model.nbody - 1)


def cheetah_model() -> mujoco.MjModel:
    """The suite's cheetah as a ``mujoco.MjModel``, its total mass (14) applied after compiling."""
    xml, assets = cheetah.get_model_and_assets()
    xml, total = without_total_mass(xml)
    model = mujoco.MjModel.from_xml_string(xml, assets)
    if total is not None:
        set_total_mass(model, total)
    return model


def cheetah_physics() -> cheetah.Physics:
    """The suite's cheetah physics, as ``cheetah.Physics.from_xml_string(*get_model_and_assets())`` builds it,
    with the total mass applied after compiling (:func:`set_total_mass`) instead of by the deprecated attribute."""
    xml, assets = cheetah.get_model_and_assets()
    xml, total = without_total_mass(xml)
    physics = cheetah.Physics.from_xml_string(xml, assets)
    if total is not None:
        set_total_mass(physics.model.ptr, total)
        physics.forward()
    return physics


def _cheetah_suite(seed: int) -> control.Environment:
    """``suite.cheetah.run`` (its task and time limit) on :func:`cheetah_physics`."""
    return control.Environment(cheetah_physics(), cheetah.Cheetah(random=seed), time_limit=cheetah._DEFAULT_TIME_LIMIT)


def _cheetah_custom(quantity: str, sign: float, speed: float) -> Callable[[int], control.Environment]:
    def build(seed: int) -> control.Environment:
        return control.Environment(cheetah_physics(), CheetahSigned(quantity, sign, speed, random=seed),
                                   time_limit=10)

    return build


def quadruped_xml(floor_size: float = QUADRUPED_FLOOR) -> bytes:
    """Suite quadruped.xml processed as suite Move does (floor resized; walls, ball, target, terrain and
    rangefinders removed; worlds.md §6)."""
    return quadruped.make_model(floor_size=floor_size)


def _quadruped_custom(kind: str) -> Callable[[int], control.Environment]:
    def build(seed: int) -> control.Environment:
        physics = quadruped.Physics.from_xml_string(quadruped_xml(), common.ASSETS)
        return control.Environment(physics, QuadrupedTask(kind, random=seed), time_limit=20,
                                   control_timestep=0.02)

    return build


def _suite(factory: Callable[..., control.Environment]) -> Callable[[int], control.Environment]:
    return lambda seed: factory(random=seed)


# "domain-task" -> seed -> dm_control Environment. Order: suite tasks first, as in worlds.md §7.
DMC_BUILDERS: dict[str, Callable[[int], control.Environment]] = {
    "walker-stand": _suite(walker.stand),
    "walker-walk": _suite(walker.walk),
    "walker-run": _suite(walker.run),
    "walker-flip": _walker_custom("flip"),
    "walker-spin": _walker_custom("spin"),
    "cheetah-run": _cheetah_suite,
    "cheetah-run_backward": _cheetah_custom("v", -1.0, 10.0),
    "cheetah-walk": _cheetah_custom("v", 1.0, 2.0),
    "cheetah-walk_backward": _cheetah_custom("v", -1.0, 2.0),
    "cheetah-flip": _cheetah_custom("L", 1.0, 5.0),
    "cheetah-flip_backward": _cheetah_custom("L", -1.0, 5.0),
    "quadruped-walk": _suite(quadruped.walk),
    "quadruped-run": _suite(quadruped.run),
    "quadruped-stand": _quadruped_custom("stand"),
    "quadruped-jump": _quadruped_custom("jump"),
}

_WALKER_BODIES = ("torso", "right_thigh", "right_leg", "right_foot", "left_thigh", "left_leg", "left_foot")


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class Kinematics:
    """Forward kinematics of one DMC domain on a private ``MjData`` (never the env's)."""

    def __init__(self, domain: str) -> None:
        if domain == "walker":
            self.model = mujoco.MjModel.from_xml_string(*walker.get_model_and_assets())
        elif domain == "cheetah":
            self.model = cheetah_model()
        else:
            self.model = mujoco.MjModel.from_xml_string(quadruped_xml(), common.ASSETS)
        self.domain = domain
        self.data = mujoco.MjData(self.model)
        self.state_dim = DOMAIN_DIMS[domain][3]
        self.torso = self.model.body("torso").id

    def _qpos(self, s: np.ndarray) -> np.ndarray:
        """Generalised positions ``(N, nq)`` from GHM states ``(N, state_dim)``; root x (and y) := 0,
        to which the COM velocity, angular momentum and COM height are invariant."""
        n, m = s.shape[0], self.model
        qpos = np.zeros((n, m.nq))
        if self.domain == "cheetah":
            qpos[:, 1:] = s[:, 0:8]
        elif self.domain == "walker":
            theta = np.arctan2(s[:, 1:14:2], s[:, 0:14:2])  # (N, 7) body pitch, from (xx, xz)
            qpos[:, m.joint("rootz").qposadr[0]] = s[:, 14] - 1.3
            qpos[:, m.joint("rooty").qposadr[0]] = theta[:, 0]
            # Leg joints turn about -y, so theta_child = theta_parent - q.
            parents = {"right": (0, 1, 2, 3), "left": (0, 4, 5, 6)}
            for side, (b0, b1, b2, b3) in parents.items():
                for j, (p, c) in zip(("hip", "knee", "ankle"), ((b0, b1), (b1, b2), (b2, b3))):
                    qpos[:, m.joint(f"{side}_{j}").qposadr[0]] = _wrap(theta[:, p] - theta[:, c])
        else:
            quat = s[:, 79:83]
            qpos[:, 2] = s[:, 78]
            qpos[:, 3:7] = quat / np.maximum(np.linalg.norm(quat, axis=1, keepdims=True), 1e-12)
            qpos[:, 7:23] = s[:, 0:16]
        return qpos

    def quantities(self, s: np.ndarray, needs: tuple[str, ...]) -> dict[str, np.ndarray]:
        """The physical quantities ``needs`` (subset of h, up, v, L, zz, vx, z_com), each ``(N,)``."""
        out: dict[str, np.ndarray] = {}
        if self.domain == "walker":
            out["h"], out["up"] = s[:, 14], s[:, 0]  # torso z; zz = xx for a rotation about y
        if self.domain == "quadruped":
            out["vx"], out["zz"] = s[:, 44], s[:, 47]
        fk = [k for k in needs if k in ("v", "L", "z_com")]
        if not fk:
            return out
        qpos, m, d = self._qpos(s), self.model, self.data
        vals = np.zeros((s.shape[0], len(fk)))
        velocity = "v" in fk or "L" in fk
        for i in range(s.shape[0]):
            d.qpos[:] = qpos[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            if velocity:
                d.qvel[:] = s[i, 8:17] if self.domain == "cheetah" else s[i, 15:24]
                mujoco.mj_comVel(m, d)
                mujoco.mj_subtreeVel(m, d)
            for k, key in enumerate(fk):
                if key == "v":
                    vals[i, k] = d.subtree_linvel[self.torso, 0]
                elif key == "L":
                    vals[i, k] = d.subtree_angmom[self.torso, 1]
                else:
                    vals[i, k] = d.subtree_com[self.torso, 2]
        out.update({key: vals[:, k] for k, key in enumerate(fk)})
        return out
