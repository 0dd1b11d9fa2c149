"""Memory-mapped offline datasets of ExORL episodes: ``tdflow.data.load``.

On the first load of a folder the episodes are converted into contiguous ``.npy`` files in
``<buffer>/.tdflow_cache/<key>/`` (key = hash of the episode files' names, sizes, mtimes and contents, see
:func:`file_signature`), which are then opened with ``np.load(mmap_mode="r")``. Later loads open the same
files instantly, and 10M transitions never have to fit in RAM. GHM states and relabelled rewards are
derived lazily and cached next to them (their file names also hash the ``tdflow.envs`` sources, so a
changed reward is recomputed).

The cache heals itself: an entry whose files are missing, truncated, unreadable or of the wrong shape is
rebuilt with a one-line notice on stderr instead of failing, and the temporary folders and files of builds
that were killed are removed once their process is gone.

Alignment (ExORL): transition ``k`` of an episode is ``(observation[k-1], action[k], observation[k])``
with reward ``reward[k]``; the reset row's zero action is dropped, and no transition crosses an episode.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tdflow.data import envs_adapter as ea
from tdflow.data.exorl import find_buffer, list_episodes, parse_episode_name, read_episode
from tdflow.errors import TdflowError
from tdflow.progress import progress_bar

CACHE_DIR = ".tdflow_cache"
CACHE_VERSION = 2  # 2: the key hashes each episode file's first and last bytes too
HEAD_BYTES, TAIL_BYTES = 4096, 16384
CHUNK = 200_000  # rows per chunk when deriving GHM states / rewards
# name -> (dtype, source key in the episode, row offset: 0 = s (rows 0..L-1), 1 = s' (rows 1..L))
_FIELDS: dict[str, tuple[type, str, int]] = {
    "obs": (np.float32, "observation", 0),
    "action": (np.float32, "action", 1),
    "next_obs": (np.float32, "observation", 1),
    "reward": (np.float32, "reward", 1),
    "discount": (np.float32, "discount", 1),
    "physics": (np.float64, "physics", 0),
    "next_physics": (np.float64, "physics", 1),
}


@dataclass(frozen=True)
class Batch:
    """A uniform minibatch (numpy). ``state``/``next_state`` are GHM states; ``reward`` may be None."""

    obs: np.ndarray  # (B, obs_dim)
    action: np.ndarray  # (B, action_dim)
    next_obs: np.ndarray  # (B, obs_dim)
    state: np.ndarray  # (B, state_dim)
    next_state: np.ndarray  # (B, state_dim)
    reward: np.ndarray | None  # (B,)
    index: np.ndarray  # (B,) transition indices into the dataset


@dataclass(eq=False)  # arrays: no element-wise __eq__
class OfflineDataset:
    """``N`` transitions ``(s, a, s')`` of one domain, memory-mapped from the cache.

    Attributes (all read-only memmaps, one row per transition):
        obs, next_obs ``(N, obs_dim)`` float32; action ``(N, action_dim)`` float32;
        physics, next_physics ``(N, physics_dim)`` float64; episode ``(N,)`` int64 (index from the
        file name); step ``(N,)`` int32 (k, 1-based row of ``s'`` in its episode);
        reward ``(N,)`` float32: relabelled for ``task``, else the stored one; discount ``(N,)``.
    """

    folder: Path
    domain: str
    task: str | None
    cache: Path
    arrays: dict[str, np.ndarray] = field(repr=False)
    num_episodes: int = 0

    def __len__(self) -> int:
        return int(self.arrays["obs"].shape[0])

    def __getattr__(self, name: str) -> np.ndarray:
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(name)

    @property
    def state(self) -> np.ndarray:
        """GHM states of ``s``: ``tdflow.envs.ghm_state(domain, obs, physics)``, ``(N, state_dim)``."""
        return self._ghm("state", "obs", "physics")

    @property
    def next_state(self) -> np.ndarray:
        """GHM states of ``s'``: ``ghm_state(domain, next_obs, next_physics)``, ``(N, state_dim)``."""
        return self._ghm("next_state", "next_obs", "next_physics")

    def _ghm(self, name: str, obs: str, physics: str) -> np.ndarray:
        if name not in self.arrays:
            def fn(lo: int, hi: int) -> np.ndarray:
                return ea.ghm_state(self.domain, self.arrays[obs][lo:hi], self.arrays[physics][lo:hi])

            self.arrays[name] = _derived(self.cache / f"{name}_{ea.envs_hash()}.npy", len(self), fn,
                                         f"GHM states ({name})")
        return self.arrays[name]

    def transitions(self) -> Any:
        """All transitions as ``tdflow.Transitions(state, action, next_state)`` (GHM states)."""
        # start-up cost: torch (here and through tdflow.types); reading a dataset's arrays needs none
        import torch

        from tdflow.types import Transitions  # start-up cost: torch

        # np.array copies: the memmaps are read-only, and torch wants writable memory
        arrays = (self.state, self.action, self.next_state)
        return Transitions(*(torch.from_numpy(np.array(x)) for x in arrays))

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """Uniformly sampled transitions (with replacement), as ExORL's ``train_offline.py`` does."""
        if batch_size < 1:
            raise TdflowError(f"batch_size must be >= 1, got {batch_size}")
        idx = np.sort(rng.integers(0, len(self), batch_size))  # sorted: sequential memmap reads
        reward = self.arrays["reward"][idx] if self.task is not None else None
        return Batch(self.obs[idx], self.action[idx], self.next_obs[idx], self.state[idx],
                     self.next_state[idx], reward, idx)

    def batches(self, batch_size: int, rng: np.random.Generator) -> Iterator[Batch]:
        """An endless stream of :meth:`sample` batches."""
        while True:
            yield self.sample(batch_size, rng)


def load(path: str | Path, task: str | None = None, domain: str | None = None,
         progress: bool = True) -> OfflineDataset:
    """Load a folder of ExORL episodes (the ``buffer/`` folder or its parent) as an :class:`OfflineDataset`.

    Args:
        path: folder with ``episode_XXXXXX_LEN.npz`` files (or URLB's ``<timestamp>_<index>_<LEN>.npz``), or its
            parent with a ``buffer/`` sub-folder.
        task: a task of the dataset's domain (``"maze-loop"``, or ``"loop"`` once the domain is known);
            rewards are then relabelled from the stored physics (reward of ``s'`` with ctrl = 0, as
            ExORL's relabelling). Without it ``reward`` is the stored one.
        domain: the expected domain; by default taken from ``task``, ``metadata.json`` or the dims.
        progress: show a progress bar while building the cache.

    Raises:
        TdflowError: missing folder or no episodes, a corrupt/truncated file, a missing key, wrong shapes,
            episodes of another domain (or mixed domains), an unknown task or one of another domain.
    """
    folder = find_buffer(path)
    files = list_episodes(folder)
    if task is not None:
        task = ea.check_task(task, domain)
        task_domain = ea.domain_of(task)
        if domain is not None and domain != task_domain:
            raise TdflowError(f"task {task!r} belongs to domain {task_domain!r}, not {domain!r}")
    if domain is not None:
        ea.check_domain(domain)
    cache, info, arrays = _open_or_rebuild(folder, files, progress)
    dataset_domain = _resolve_domain(folder, info, domain)
    if task is not None and ea.domain_of(task) != dataset_domain:
        raise TdflowError(f"task {task!r} is not a task of this dataset's domain {dataset_domain!r} ({folder})")
    ds = OfflineDataset(folder, dataset_domain, task, cache, arrays, info["num_episodes"])
    if task is not None:
        fn = ea.reward_fn(task)

        def relabel(lo: int, hi: int) -> np.ndarray:
            # float64 GHM states of s' (the cached ones are float32), as the simulator computes it.
            s = ea.ghm_state(ds.domain, ds.next_obs[lo:hi], ds.next_physics[lo:hi], np.float64)
            return np.asarray(fn(s), np.float32)

        safe = task.replace("/", "_")
        ds.arrays["reward"] = _derived(cache / f"reward_{safe}_{ea.envs_hash()}.npy", len(ds), relabel,
                                       f"relabelling {task}")
    return ds


def file_signature(path: Path) -> str:
    """``name:size:mtime:digest`` of one episode file, ``digest`` a BLAKE2b hash of its first 4 KiB and last
    16 KiB.

    An episode is a zip archive (``.npz``) whose central directory, at the end of the file, holds the CRC-32 of
    every member's data; its first bytes are the first member's header, with its CRC-32 too. So rewriting any
    array of an episode changes the hashed bytes even when the size and mtime stay the same (a copy with
    ``cp --preserve``, ``rsync -t``, a restored backup, a coarse-mtime file system), at the cost of reading
    20 KiB per file rather than all of it.
    """
    st = path.stat()
    h = hashlib.blake2b(digest_size=12)
    with open(path, "rb") as f:
        h.update(f.read(HEAD_BYTES))
        if st.st_size > HEAD_BYTES:
            f.seek(max(HEAD_BYTES, st.st_size - TAIL_BYTES))
            h.update(f.read(TAIL_BYTES))
    return f"{path.name}:{st.st_size}:{st.st_mtime_ns}:{h.hexdigest()}"


def _cache_key(files: list[Path]) -> str:
    h = hashlib.sha1(f"tdflow-cache-v{CACHE_VERSION}".encode())
    for f in files:
        h.update(f"{file_signature(f)}\n".encode())
    return h.hexdigest()[:20]


def _notice(msg: str) -> None:
    print(f"tdflow: {msg}", file=sys.stderr, flush=True)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists (another user's), or cannot tell: keep its files
    return True


def remove_stale_builds(root: Path) -> list[Path]:
    """Delete what killed cache builds left under ``root``: ``<key>.tmp<PID>`` folders, ``<key>.bad<PID>``
    folders and ``<name>.tmp<PID>.npy`` files of processes that are gone. Returns what was removed."""
    removed: list[Path] = []
    if not root.is_dir():
        return removed
    for p in [*root.glob("*.tmp*"), *root.glob("*.bad*"), *root.glob("*/*.tmp*.npy")]:
        tail = p.name.rsplit(".tmp", 1)[-1] if ".tmp" in p.name else p.name.rsplit(".bad", 1)[-1]
        pid = tail.removesuffix(".npy")
        if not pid.isdigit() or int(pid) == os.getpid() or _pid_alive(int(pid)):
            continue
        try:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
            removed.append(p)
        except FileNotFoundError:
            continue  # removed meanwhile by another process
    return removed


def _open_cache(cache: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The ``info.json`` and memory-mapped arrays of a built cache entry; ``ValueError`` naming the first
    problem when a file is missing, truncated, unreadable or of the wrong shape or dtype."""
    try:
        info = json.loads((cache / "info.json").read_text())
        n = int(info["num_transitions"])
        dims = {"observation": int(info["obs_dim"]), "action": int(info["action_dim"]),
                "physics": int(info["physics_dim"])}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"info.json unreadable ({type(e).__name__})") from None
    want: dict[str, tuple[Any, tuple[int, ...]]] = {
        k: (dt, (n, dims[src]) if src in dims else (n,)) for k, (dt, src, _) in _FIELDS.items()}
    want.update(episode=(np.int64, (n,)), step=(np.int32, (n,)))
    arrays = {}
    for k, (dt, shape) in want.items():
        try:
            a = np.load(cache / f"{k}.npy", mmap_mode="r")
        except (OSError, ValueError, EOFError) as e:
            raise ValueError(f"{k}.npy is missing, truncated or unreadable ({type(e).__name__})") from None
        if a.shape != shape or a.dtype != np.dtype(dt):
            raise ValueError(f"{k}.npy holds {a.dtype}{list(a.shape)}, expected {np.dtype(dt)}{list(shape)}")
        arrays[k] = a
    return info, arrays


def _open_or_rebuild(folder: Path, files: list[Path], progress: bool
                     ) -> tuple[Path, dict[str, Any], dict[str, np.ndarray]]:
    """The cache entry of ``files`` (built on first use), checked; a damaged one is rebuilt with a notice."""
    root = cache_root(folder)
    remove_stale_builds(root)
    cache = root / _cache_key(files)
    for attempt in range(3):
        _build_cache(folder, files, progress, cache)
        try:
            info, arrays = _open_cache(cache)
            return cache, info, arrays
        except ValueError as e:
            if attempt == 2:
                raise TdflowError(f"cache {cache}: still damaged after rebuilding it ({e})") from None
            _notice(f"cache {cache}: {e}; rebuilding it")
            bad = cache.with_name(f"{cache.name}.bad{os.getpid()}")
            # Readers that have it open keep their (unlinked) files; another process may have moved or
            # rebuilt it first.
            with contextlib.suppress(OSError):
                cache.rename(bad)
            shutil.rmtree(bad, ignore_errors=True)
    raise AssertionError("unreachable")


def cache_root(folder: Path) -> Path:
    """``<folder>/.tdflow_cache``, or, if the dataset folder is read-only (e.g. a shared ExORL download),
    ``$TDFLOW_CACHE`` (default ``~/.cache/tdflow``) / a hash of the folder's absolute path."""
    root = folder / CACHE_DIR
    if root.is_dir() and os.access(root, os.W_OK) or not root.exists() and os.access(folder, os.W_OK):
        return root
    base = Path(os.environ.get("TDFLOW_CACHE", Path.home() / ".cache" / "tdflow"))
    return base / hashlib.sha1(str(folder.resolve()).encode()).hexdigest()[:16]


def _build_cache(folder: Path, files: list[Path], progress: bool, cache: Path | None = None) -> Path:
    """Convert ``files`` into contiguous ``.npy`` arrays under the cache folder (once) and return it."""
    cache = cache_root(folder) / _cache_key(files) if cache is None else cache
    if (cache / "info.json").exists():
        return cache
    lengths = [parse_episode_name(f)[1] for f in files]
    n = sum(lengths)
    tmp = cache.with_name(f"{cache.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        first = read_episode(files[0])
        dims = {"observation": first.observation.shape[1], "action": first.action.shape[1],
                "physics": first.physics.shape[1]}
        out = {k: np.lib.format.open_memmap(tmp / f"{k}.npy", "w+", dt, (n, dims[src]) if src in dims else (n,))
               for k, (dt, src, _) in _FIELDS.items()}
        episode = np.lib.format.open_memmap(tmp / "episode.npy", "w+", np.int64, (n,))
        step = np.lib.format.open_memmap(tmp / "step.npy", "w+", np.int32, (n,))
        lo = 0
        for f, length in progress_bar(list(zip(files, lengths)), desc=f"caching {folder.name}", unit="ep",
                              disable=not progress or len(files) < 50):
            ep = first if f == files[0] else read_episode(f)
            for key, d in dims.items():
                if getattr(ep, key).shape[1] != d:
                    raise TdflowError(f"{f}: field {key!r} has dim {getattr(ep, key).shape[1]} but {files[0].name} "
                                      f"has {d} (episodes of different domains in {folder})")
            for k, (_, src, off) in _FIELDS.items():
                out[k][lo:lo + length] = getattr(ep, src)[off:off + length].reshape(out[k][lo:lo + length].shape)
            episode[lo:lo + length] = parse_episode_name(f)[0]
            step[lo:lo + length] = np.arange(1, length + 1)
            lo += length
        for a in (*out.values(), episode, step):
            a.flush()
        del out, episode, step
        info = {"version": CACHE_VERSION, "num_transitions": n, "num_episodes": len(files),
                "obs_dim": dims["observation"], "action_dim": dims["action"], "physics_dim": dims["physics"]}
        (tmp / "info.json").write_text(json.dumps(info))
        try:
            tmp.rename(cache)
        except OSError:  # another process finished the same cache first; theirs is identical
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return cache


def _resolve_domain(folder: Path, info: dict[str, Any], domain: str | None) -> str:
    """The dataset's domain: ``domain`` if given (checked against the dims), else from metadata or dims."""
    dims = (info["obs_dim"], info["action_dim"], info["physics_dim"])
    # URLB episodes record no physics (physics_dim 0): only the (obs, action) dims are compared.
    no_physics = dims[2] == 0

    def expected(d: str) -> tuple[int, ...]:
        e = ea.domain_dims(d)
        return (*e[:2], 0) if no_physics else e

    if domain is None:
        domain = _metadata_domain(folder)
    if domain is None:
        matches = [d for d in ea.DOMAINS if expected(d) == dims]
        if len(matches) != 1:
            raise TdflowError(f"{folder}: cannot infer the domain from (obs, action, physics) dims {dims}; "
                              f"pass domain=")
        domain = matches[0]
    if expected(domain) != dims:
        raise TdflowError(f"{folder}: episodes have (obs, action, physics) dims {dims} but domain "
                          f"{domain!r} has {ea.domain_dims(domain)} (an episode from another domain)")
    if no_physics and domain == "quadruped":
        raise TdflowError(f"{folder}: the episodes hold no physics, and quadruped GHM states need it (root "
                          f"height and orientation); record physics with the episodes (ExORL's format)")
    return domain


def _metadata_domain(folder: Path) -> str | None:
    """Domain named in ``metadata.json`` (tdflow's collector) or by ExORL's ``datasets/DOMAIN/ALGO/buffer``."""
    for meta in (folder / "metadata.json", folder.parent / "metadata.json"):
        if meta.is_file():
            try:
                d = json.loads(meta.read_text()).get("domain")
            except (json.JSONDecodeError, AttributeError):
                raise TdflowError(f"{meta}: not valid JSON metadata") from None
            if d is not None:
                ea.check_domain(str(d))
                return str(d)
    parts = [p.name for p in (folder, *folder.parents)][:4]
    for p in parts:
        if p in ea.EXORL_DOMAINS:
            return ea.EXORL_DOMAINS[p]
    return None


def _derived(path: Path, n: int, fn: Any, desc: str) -> np.ndarray:
    """A cached array of ``n`` rows computed chunk-wise by ``fn(lo, hi)``; memory-mapped once written. A
    cached file that is truncated, unreadable or of another length is recomputed with a one-line notice."""
    if path.exists():
        try:
            a = np.load(path, mmap_mode="r")
            if a.shape[:1] == (n,):
                return a
            problem = f"holds {a.shape[0] if a.ndim else 0} rows, expected {n}"
        except (OSError, ValueError, EOFError) as e:
            problem = f"truncated or unreadable ({type(e).__name__})"
        _notice(f"cache {path}: {problem}; recomputing it")
        path.unlink(missing_ok=True)
    if not path.exists():
        tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}.npy")
        first = np.asarray(fn(0, min(n, CHUNK)))
        out = np.lib.format.open_memmap(tmp, "w+", first.dtype, (n, *first.shape[1:]))
        out[: first.shape[0]] = first
        for lo in progress_bar(range(first.shape[0], n, CHUNK), desc=desc, disable=n <= 4 * CHUNK):
            out[lo:lo + CHUNK] = fn(lo, min(n, lo + CHUNK))
        out.flush()
        del out
        os.replace(tmp, path)
    return np.load(path, mmap_mode="r")
