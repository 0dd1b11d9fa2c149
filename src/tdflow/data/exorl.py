"""The ExORL episode file format, read and written exactly.

One episode is one compressed ``.npz`` named ``episode_<6-digit index>_<LEN>.npz`` holding

* ``observation`` float32 ``(LEN+1, obs_dim)``  -- the flattened dm_control observation,
* ``action``      float32 ``(LEN+1, action_dim)`` -- row 0 (the reset step) is all zeros,
* ``reward``      float32 ``(LEN+1, 1)``          -- row 0 is 0,
* ``discount``    float32 ``(LEN+1, 1)``          -- row 0 is 1,
* ``physics``     float64 ``(LEN+1, physics_dim)`` -- ``physics.get_state()`` = (qpos, qvel, act).

Transition ``k`` (``1 <= k <= LEN``) is ``(observation[k-1], action[k], reward[k], observation[k])``:
the action stored on row ``k`` is the one that *led to* row ``k``. This is ExORL's layout; users with
the real ExORL buffers can point tdflow at them unchanged.

URLB's replay buffers (``<YYYYmmddTHHMMSS>_<index>_<LEN>.npz``, the names its replay storage writes, which
ExORL's own loader also reads) load the same way. URLB does not record ``physics``: a URLB-named episode may
lack it, and is then read with a ``(LEN+1, 0)`` physics array (the GHM state of the maze, walker and cheetah
is the observation itself; the quadruped's needs the physics, so a quadruped folder without it is refused).
An ExORL-named episode must hold every key.
"""

from __future__ import annotations

import re
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tdflow.errors import TdflowError

KEYS: tuple[str, ...] = ("observation", "action", "reward", "discount", "physics")
DTYPES: dict[str, type] = {
    "observation": np.float32,
    "action": np.float32,
    "reward": np.float32,
    "discount": np.float32,
    "physics": np.float64,
}
# ExORL: episode_<6+ digit index>_<LEN>.npz; URLB: <YYYYmmddTHHMMSS>_<index>_<LEN>.npz
_NAME = re.compile(r"^(?:episode_(\d{6,})|(\d{8}T\d{6})_(\d+))_(\d+)\.npz$")
_URLB_NAME = re.compile(r"^\d{8}T\d{6}_")


@dataclass(frozen=True)
class Episode:
    """One ExORL episode; every array has ``length + 1`` rows (see the module docstring)."""

    observation: np.ndarray  # (L+1, obs_dim) float32
    action: np.ndarray  # (L+1, action_dim) float32
    reward: np.ndarray  # (L+1, 1) float32
    discount: np.ndarray  # (L+1, 1) float32
    physics: np.ndarray  # (L+1, physics_dim) float64

    @property
    def length(self) -> int:
        """Number of transitions ``L`` (rows minus the reset row)."""
        return int(self.observation.shape[0]) - 1


def episode_name(index: int, length: int) -> str:
    """ExORL file name for an episode: ``episode_000042_1000.npz``."""
    if index < 0 or length < 1:
        raise TdflowError(f"episode index must be >= 0 and length >= 1, got index={index} length={length}")
    return f"episode_{index:06d}_{length}.npz"


def parse_episode_name(path: str | Path) -> tuple[int, int]:
    """Return ``(index, length)`` parsed from an ExORL (or URLB) episode file name."""
    name = Path(path).name
    m = _NAME.match(name)
    if m is None:
        raise TdflowError(f"{path}: not an ExORL episode name (expected episode_<6-digit index>_<LEN>.npz, "
                          f"or URLB's <YYYYmmddTHHMMSS>_<index>_<LEN>.npz)")
    index, length = int(m.group(1) if m.group(1) is not None else m.group(3)), int(m.group(4))
    if length < 1:
        raise TdflowError(f"{path}: episode length in the name must be >= 1, got {length}")
    return index, length


def is_urlb_name(path: str | Path) -> bool:
    """Whether a file name is URLB's replay-buffer name (``<YYYYmmddTHHMMSS>_<index>_<LEN>.npz``)."""
    return _NAME.match(Path(path).name) is not None and _URLB_NAME.match(Path(path).name) is not None


def is_episode_file(path: str | Path) -> bool:
    """Whether ``path`` is named as an episode (ExORL's ``episode_*`` or a URLB name); a badly formed
    ``episode_*`` name counts, so that :func:`list_episodes` reports it instead of skipping it."""
    name = Path(path).name
    return name.endswith(".npz") and (name.startswith("episode_") or _NAME.match(name) is not None)


def make_episode(
    observation: np.ndarray, action: np.ndarray, reward: np.ndarray, physics: np.ndarray,
    discount: np.ndarray | None = None,
) -> Episode:
    """Build an :class:`Episode` from per-row arrays (row 0 = reset), casting to ExORL dtypes.

    ``reward``/``discount`` may be 1-D ``(L+1,)``; they are stored as ``(L+1, 1)``.
    """
    obs = np.asarray(observation, dtype=np.float32)
    rows = obs.shape[0]
    rew = np.asarray(reward, dtype=np.float32).reshape(rows, 1)
    disc = np.ones((rows, 1), np.float32) if discount is None else np.asarray(discount, np.float32)
    ep = Episode(obs, np.asarray(action, np.float32), rew, disc.reshape(rows, 1),
                 np.asarray(physics, np.float64))
    _check_arrays(ep.__dict__, "episode", rows - 1)
    return ep


def write_episode(folder: str | Path, index: int, episode: Episode) -> Path:
    """Write ``episode`` as ``folder/episode_<index>_<LEN>.npz`` (``np.savez_compressed``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / episode_name(index, episode.length)
    _check_arrays(episode.__dict__, str(path), episode.length)
    # Write to a temporary name and rename, so that an interrupted collection never leaves a
    # truncated episode under a valid name.
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **{k: getattr(episode, k) for k in KEYS})
    tmp.replace(path)
    return path


def read_episode(path: str | Path) -> Episode:
    """Read and validate one ExORL episode file.

    Raises:
        TdflowError: unreadable/corrupt file, a missing key, a wrong dtype kind, or shapes that do not
            match the ``LEN`` in the file name.
    """
    path = Path(path)
    _, length = parse_episode_name(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            # URLB's storage records no physics: such an episode gets a (LEN+1, 0) physics array.
            optional = ("physics",) if is_urlb_name(path) else ()
            missing = [k for k in KEYS if k not in z.files and k not in optional]
            if missing:
                raise TdflowError(f"{path}: missing key {missing[0]!r} (has {sorted(z.files)})")
            arrays = {k: z[k] if k in z.files else np.zeros((length + 1, 0), DTYPES[k]) for k in KEYS}
    except TdflowError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as e:
        raise TdflowError(f"{path}: truncated or corrupt npz ({type(e).__name__}: {e})") from None
    _check_arrays(arrays, str(path), length)
    return Episode(**{k: arrays[k].astype(DTYPES[k], copy=False) for k in KEYS})


def _check_arrays(arrays: dict[str, np.ndarray], where: str, length: int) -> None:
    """Check ExORL shapes: 2-D, ``length+1`` rows, (·,1) reward/discount, numeric dtypes."""
    for k in KEYS:
        a = np.asarray(arrays[k])
        if a.dtype.kind not in "fiu":
            raise TdflowError(f"{where}: field {k!r} has non-numeric dtype {a.dtype}")
        if a.ndim != 2:
            raise TdflowError(f"{where}: field {k!r} must be 2-D (rows, dim), got shape {a.shape}")
        if a.shape[0] != length + 1:
            raise TdflowError(
                f"{where}: field {k!r} has {a.shape[0]} rows, expected LEN+1 = {length + 1}"
            )
        if k in ("reward", "discount") and a.shape[1] != 1:
            raise TdflowError(f"{where}: field {k!r} must have shape (LEN+1, 1), got {a.shape}")


def find_buffer(path: str | Path) -> Path:
    """Resolve a dataset path to the folder holding the episodes.

    Accepts the buffer folder itself or its parent (ExORL's ``datasets/DOMAIN/ALGO/`` with a
    ``buffer/`` sub-folder).
    """
    p = Path(path)
    if not p.exists():
        raise TdflowError(f"{p}: dataset folder does not exist")
    if not p.is_dir():
        raise TdflowError(f"{p}: dataset path is not a folder")
    if not any(is_episode_file(f) for f in p.glob("*.npz")) and (p / "buffer").is_dir():
        return p / "buffer"
    return p


def list_episodes(folder: str | Path) -> list[Path]:
    """Episode files of ``folder`` (ExORL or URLB names) sorted by (index, name); raises if there are none."""
    folder = Path(folder)
    files = [f for f in folder.glob("*.npz") if f.is_file() and is_episode_file(f)]
    if not files:
        raise TdflowError(f"{folder}: no ExORL episodes (episode_XXXXXX_LEN.npz, or URLB's "
                          f"YYYYmmddTHHMMSS_INDEX_LEN.npz) found")
    keyed = sorted((parse_episode_name(f)[0], f.name, f) for f in files)
    for (i, _, a), (j, _, b) in zip(keyed, keyed[1:]):
        if i == j:
            raise TdflowError(f"{folder}: duplicate episode index {i:06d} ({a.name}, {b.name})")
    return [k[2] for k in keyed]
