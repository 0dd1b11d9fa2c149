"""Offline data in several formats, one :class:`~tdflow.Transitions` out: ``tdflow.data.load_any(path)``.

=========  ==========================================================================================
format     what ``path`` is
=========  ==========================================================================================
exorl      a folder of ExORL episodes ``episode_<index>_<LEN>.npz`` (or its parent with ``buffer/``)
urlb       a folder of URLB replay-buffer episodes ``<YYYYmmddTHHMMSS>_<index>_<LEN>.npz``
npz        one ``.npz`` file of flat transition arrays ``obs, action, next_obs[, reward, terminal]``
parquet    one ``.parquet`` file with the same columns (list columns, or ``obs_0, obs_1, ...``), via pyarrow
minari     a local Minari dataset folder (the one holding ``data/``, or ``data/`` itself), via minari
ogbench    one OGBench dataset ``.npz`` (``observations, actions, terminals, qpos, qvel``; tdflow.data.ogbench)
=========  ==========================================================================================

ExORL and URLB folders go through :func:`tdflow.data.load` (memory-mapped cache, GHM states, reward
relabelling with ``task=``); the transitions are then ``(GHM state, action, next GHM state)``. The flat formats
are taken as they are: ``obs`` and ``next_obs`` are the states a GHM models.

Array names: ``obs`` (or ``observations``), ``action`` (``actions``), ``next_obs`` (``next_observations``),
``reward`` (``rewards``), ``terminal`` (``terminals``, ``done``, ``dones``). ``obs``, ``action`` and ``next_obs``
are ``(N, dim)`` real arrays; ``reward`` and ``terminal`` are ``(N,)`` or ``(N, 1)``, ``terminal`` of booleans
or 0/1. Every bad input (a missing array, wrong shapes, NaN or inf, a missing optional package) raises a
one-line :class:`~tdflow.errors.TdflowError` naming the file.

parquet and minari are optional extras (``pip install 'tdflow[parquet]'``, ``'tdflow[minari]'``).
"""

from __future__ import annotations

import importlib
import json
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from tdflow.data.dataset import load
from tdflow.data.exorl import find_buffer, is_episode_file, is_urlb_name
from tdflow.data.loaded import LoadedData, checked_transitions
from tdflow.data.npzfile import open_npz
from tdflow.data.ogbench import looks_like_ogbench, read_ogbench
from tdflow.errors import TdflowError, brief

FORMATS: tuple[str, ...] = ("exorl", "urlb", "npz", "parquet", "minari", "ogbench")
# canonical name -> accepted names, in the order they are looked for
ALIASES: dict[str, tuple[str, ...]] = {
    "obs": ("obs", "observations"),
    "action": ("action", "actions"),
    "next_obs": ("next_obs", "next_observations"),
    "reward": ("reward", "rewards"),
    "terminal": ("terminal", "terminals", "done", "dones"),
}
REQUIRED: tuple[str, ...] = ("obs", "action", "next_obs")
PARQUET_SUFFIXES: tuple[str, ...] = (".parquet", ".pq")
_ALL_NAMES: tuple[str, ...] = tuple(a for names in ALIASES.values() for a in names)


def require(module: str, extra: str, what: str) -> Any:
    """Import an optional dependency, or raise one line naming the extra that installs it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise TdflowError(f"{what} needs the optional package {module.split('.')[0]!r}: "
                          f"pip install 'tdflow[{extra}]'") from None


# ---------------------------------------------------------------------------------------------- detection
def _minari_data_dir(p: Path) -> Path | None:
    """The folder holding a Minari dataset's ``metadata.json`` (``p`` or ``p/data``), else None."""
    for d in (p, p / "data"):
        meta = d / "metadata.json"
        if meta.is_file():
            try:
                info = json.loads(meta.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(info, dict) and "dataset_id" in info and "minari_version" in info:
                return d
    return None


def detect_format(path: str | Path) -> str:
    """The format of ``path`` (see the module docstring); one line when it is none of them."""
    p = Path(path)
    if not p.exists():
        raise TdflowError(f"{p}: no such file or folder")
    if p.is_file():
        suffix = p.suffix.lower()
        if suffix == ".npz":
            if is_episode_file(p):
                raise TdflowError(f"{p}: is one ExORL/URLB episode; pass the folder that holds the episodes")
            return "ogbench" if _is_ogbench_file(p) else "npz"
        if suffix in PARQUET_SUFFIXES:
            return "parquet"
        raise TdflowError(f"{p}: unknown data file type {p.suffix or '(none)'!r}; expected .npz or .parquet, "
                          f"or a folder (ExORL, URLB or Minari)")
    if _minari_data_dir(p) is not None:
        return "minari"
    folder = find_buffer(p)
    episodes = [f for f in folder.glob("*.npz") if is_episode_file(f)]
    if episodes:
        return "urlb" if all(is_urlb_name(f) for f in episodes) else "exorl"
    raise TdflowError(f"{p}: no data found: not a folder of ExORL or URLB episodes (directly or in buffer/), "
                      f"nor a Minari dataset (metadata.json)")


def _is_ogbench_file(p: Path) -> bool:
    """Whether a ``.npz``'s arrays are OGBench's dataset layout (read from the archive's names only)."""
    try:
        with zipfile.ZipFile(p) as z:
            names = [n.removesuffix(".npy") for n in z.namelist()]
    except (zipfile.BadZipFile, OSError):
        return False  # read_npz reports an unreadable file
    return looks_like_ogbench(names)


def read_data(path: str | Path, *, format: str = "auto", task: str | None = None, domain: str | None = None,
              progress: bool = False) -> LoadedData:
    """Read ``path`` in ``format`` (``"auto"``: :func:`detect_format`) into a :class:`LoadedData`.

    ``task`` and ``domain`` are those of :func:`tdflow.data.load` and apply to ExORL / URLB folders only.
    """
    if format not in ("auto", *FORMATS):
        raise TdflowError(f"unknown data format {format!r}; choose from auto, {', '.join(FORMATS)}")
    fmt = detect_format(path) if format == "auto" else format
    if (task is not None or domain is not None) and fmt not in ("exorl", "urlb"):
        raise TdflowError(f"{path}: task= and domain= apply to ExORL / URLB folders, not to {fmt} data")
    if fmt in ("exorl", "urlb"):
        return _read_episodes(Path(path), fmt, task, domain, progress)
    if fmt == "npz":
        return read_npz(path)
    if fmt == "parquet":
        return read_parquet(path)
    if fmt == "ogbench":
        return read_ogbench(path)
    return read_minari(path)


def load_any(path: str | Path, *, format: str = "auto", task: str | None = None, domain: str | None = None,
             progress: bool = False) -> Any:
    """The ``tdflow.Transitions`` of ``path``, whatever its format (:func:`read_data` for the rest)."""
    return read_data(path, format=format, task=task, domain=domain, progress=progress).transitions


# ---------------------------------------------------------------------------------------------- checks
def _vector(where: Path | str, name: str, a: Any, n: int) -> np.ndarray:
    """``reward`` / ``terminal`` as ``(n,)``: one line if it has another shape or non-finite values."""
    arr = np.asarray(a)
    if arr.dtype.kind not in "biuf":
        raise TdflowError(f"{where}: {name} must be a real numeric array, got dtype {arr.dtype}")
    if arr.shape not in ((n,), (n, 1)):
        raise TdflowError(f"{where}: {name} must have shape ({n},) or ({n}, 1) (one per transition), "
                          f"got {arr.shape}")
    arr = arr.reshape(n)
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise TdflowError(f"{where}: {name} contains NaN or inf (first at row {bad})")
    if name == "terminal":
        if arr.dtype.kind != "b" and not np.isin(arr, (0, 1)).all():
            raise TdflowError(f"{where}: terminal must hold booleans or 0/1, got values such as "
                              f"{arr[~np.isin(arr, (0, 1))][0]!r}")
        return arr.astype(bool)
    return arr.astype(np.float32)


def _from_arrays(where: Path | str, fmt: str, arrays: dict[str, Any], available: list[str]) -> LoadedData:
    """Check and assemble named arrays (canonical names) into a :class:`LoadedData`."""
    for key in REQUIRED:
        if key not in arrays:
            names = " or ".join(repr(a) for a in ALIASES[key])
            raise TdflowError(f"{where}: missing array {names} (has {', '.join(sorted(available)) or 'nothing'})")
    t = checked_transitions(where, arrays["obs"], arrays["action"], arrays["next_obs"])
    extra = {k: _vector(where, k, arrays[k], len(t)) for k in ("reward", "terminal") if k in arrays}
    return LoadedData(t, fmt, Path(where), extra.get("reward"), extra.get("terminal"))


def _pick(names: list[str]) -> dict[str, str]:
    """canonical name -> the file's name for it; one line if a file has two names for one array."""
    out: dict[str, str] = {}
    for key, aliases in ALIASES.items():
        found = [a for a in aliases if a in names]
        if len(found) > 1:
            raise TdflowError(f"two arrays for {key}: {found[0]!r} and {found[1]!r}; keep one")
        if found:
            out[key] = found[0]
    return out


# ---------------------------------------------------------------------------------------------- npz
def read_npz(path: str | Path) -> LoadedData:
    """A flat ``.npz`` of ``obs, action, next_obs[, reward, terminal]`` (no pickled objects are read)."""
    p = Path(path)
    with open_npz(p) as z:
        names = list(z.files)
        if "observation" in names and "physics" in names:
            raise TdflowError(f"{p}: holds one ExORL episode (observation, physics, ...); put it in a folder "
                              f"named as ExORL's episode_<index>_<LEN>.npz and pass the folder")
        try:
            picked = _pick(names)
        except TdflowError as e:
            raise TdflowError(f"{p}: {e}") from None
        arrays = {k: z[name] for k, name in picked.items()}
    return _from_arrays(p, "npz", arrays, names)


def save_npz(path: str | Path, transitions: Any, reward: Any = None, terminal: Any = None) -> Path:
    """Write transitions (and optional ``reward`` / ``terminal`` of shape ``(N,)``) as a flat ``.npz``."""
    p = Path(path)
    arrays: dict[str, Any] = _export_arrays(transitions, reward, terminal)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    tmp.replace(p)
    return p


def _export_arrays(transitions: Any, reward: Any, terminal: Any) -> dict[str, np.ndarray]:
    arrays = {k: np.asarray(getattr(transitions, k).cpu().numpy(), np.float32) for k in REQUIRED}
    n = arrays["obs"].shape[0]
    if reward is not None:
        arrays["reward"] = _vector("reward", "reward", reward, n)
    if terminal is not None:
        arrays["terminal"] = _vector("terminal", "terminal", terminal, n)
    return arrays


# ---------------------------------------------------------------------------------------------- parquet
def _parquet_column(table: Any, where: Path, name: str, vector: bool) -> np.ndarray:
    """A column as ``(N, dim)`` (list column, or scalar columns ``name_0 .. name_{dim-1}``; a scalar column
    ``name`` is one dimension), or ``(N,)`` for ``vector`` columns (reward, terminal)."""
    pa = require("pyarrow", "parquet", "reading .parquet files")
    pc = require("pyarrow.compute", "parquet", "reading .parquet files")
    n = table.num_rows
    if name in table.column_names:
        col = table.column(name).combine_chunks()
        if pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type):
            if vector:
                raise TdflowError(f"{where}: column {name!r} must hold one number per row, not lists")
            if col.null_count:
                raise TdflowError(f"{where}: column {name!r} has {col.null_count} missing (null) rows")
            lengths = np.asarray(pc.list_value_length(col).to_numpy(zero_copy_only=False))
            if lengths.size and (lengths != lengths[0]).any():
                i = int(np.flatnonzero(lengths != lengths[0])[0])
                raise TdflowError(f"{where}: column {name!r} has rows of different lengths "
                                  f"({lengths[0]} in row 0, {lengths[i]} in row {i})")
            values = np.array(col.flatten().to_numpy(zero_copy_only=False))
            d = int(lengths[0]) if lengths.size else 0
            return values.reshape(n, d)
        values = np.array(col.to_numpy(zero_copy_only=False))
        return values if vector else values.reshape(n, 1)
    pattern = re.compile(rf"{re.escape(name)}_(\d+)")
    parts = sorted((int(m.group(1)), c) for c in table.column_names if (m := pattern.fullmatch(c)))
    if [i for i, _ in parts] != list(range(len(parts))):
        raise TdflowError(f"{where}: columns {name}_0 .. {name}_<d-1> must be numbered from 0 without gaps, "
                          f"got {', '.join(c for _, c in parts)}")
    return np.column_stack([np.array(table.column(c).to_numpy(zero_copy_only=False)) for _, c in parts])


def read_parquet(path: str | Path) -> LoadedData:
    """A ``.parquet`` table with columns ``obs, action, next_obs[, reward, terminal]`` (needs pyarrow)."""
    p = Path(path)
    pq = require("pyarrow.parquet", "parquet", "reading .parquet files")
    if not p.is_file():
        raise TdflowError(f"{p}: no such file")
    try:
        table = pq.read_table(p)
    except (OSError, ValueError) as e:  # pyarrow's ArrowInvalid / ArrowIOError derive from these
        raise TdflowError(f"{p}: not a readable parquet file ({brief(e)})") from None
    names = list(table.column_names)
    # array names present: a column of that name, or numbered columns <name>_0, <name>_1, ...
    present = [a for a in _ALL_NAMES if a in names or any(re.fullmatch(rf"{re.escape(a)}_\d+", c) for c in names)]
    try:
        picked = _pick(present)
    except TdflowError as e:
        raise TdflowError(f"{p}: {e}") from None
    arrays = {k: _parquet_column(table, p, name, k in ("reward", "terminal")) for k, name in picked.items()}
    return _from_arrays(p, "parquet", arrays, names)


def save_parquet(path: str | Path, transitions: Any, reward: Any = None, terminal: Any = None) -> Path:
    """Write transitions as a ``.parquet`` table with fixed-size list columns (needs pyarrow)."""
    pa = require("pyarrow", "parquet", "writing .parquet files")
    pq = require("pyarrow.parquet", "parquet", "writing .parquet files")
    arrays = _export_arrays(transitions, reward, terminal)
    cols = {}
    for k, a in arrays.items():
        if a.ndim == 2:
            cols[k] = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])
        else:
            cols[k] = pa.array(a)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    pq.write_table(pa.table(cols), tmp)
    tmp.replace(p)
    return p


# ---------------------------------------------------------------------------------------------- minari
def read_minari(path: str | Path) -> LoadedData:
    """A local Minari dataset (its folder, or its ``data/`` folder): every episode's ``(o_t, a_t, o_{t+1})``,
    with rewards and terminations (``truncations`` end an episode without making it terminal). Needs minari;
    observations and actions must be flat boxes (``gymnasium.spaces.Box``)."""
    p = Path(path)
    data_dir = _minari_data_dir(p)
    if data_dir is None:
        raise TdflowError(f"{p}: not a Minari dataset folder (no metadata.json with a dataset_id, "
                          f"in it or in data/)")
    minari = require("minari", "minari", "reading Minari datasets")
    try:
        ds = minari.MinariDataset(data_dir)
    except Exception as e:  # noqa: BLE001 - minari / h5py / pyarrow errors of a damaged dataset
        raise TdflowError(f"{p}: cannot open the Minari dataset ({brief(e)})") from None
    for what, space in (("observation", ds.observation_space), ("action", ds.action_space)):
        shape = getattr(space, "shape", None)
        if type(space).__name__ != "Box" or shape is None or len(shape) != 1:
            raise TdflowError(f"{p}: the {what} space is {space}; tdflow needs a flat Box (a vector per step)")
    obs, act, nxt, rew, term = [], [], [], [], []
    try:
        episodes = list(ds.iterate_episodes())
    except Exception as e:  # noqa: BLE001
        raise TdflowError(f"{p}: cannot read the Minari episodes ({brief(e)})") from None
    if not episodes:
        raise TdflowError(f"{p}: the Minari dataset has no episodes")
    for ep in episodes:
        o, a = np.asarray(ep.observations), np.asarray(ep.actions)
        n = len(ep.rewards)
        if o.ndim != 2 or a.ndim != 2 or o.shape[0] != n + 1 or a.shape[0] != n:
            raise TdflowError(f"{p}: episode {ep.id} has observations {o.shape} and actions {a.shape} for "
                              f"{n} steps; expected ({n + 1}, dim) and ({n}, dim)")
        obs.append(o[:-1])
        nxt.append(o[1:])
        act.append(a)
        rew.append(np.asarray(ep.rewards))
        term.append(np.asarray(ep.terminations))
    arrays = {"obs": np.concatenate(obs), "action": np.concatenate(act), "next_obs": np.concatenate(nxt),
              "reward": np.concatenate(rew), "terminal": np.concatenate(term)}
    return _from_arrays(p, "minari", arrays, list(arrays))


# ---------------------------------------------------------------------------------------------- episodes
def _read_episodes(path: Path, fmt: str, task: str | None, domain: str | None, progress: bool) -> LoadedData:
    ds = load(path, task=task, domain=domain, progress=progress)
    return LoadedData(ds.transitions(), fmt, path, np.array(ds.reward, np.float32),
                      np.asarray(ds.discount) == 0, ds.domain)
