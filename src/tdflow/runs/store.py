"""The row store of a run folder: one JSON file per row, written atomically, read back on resume.

A run folder ``<out>`` holds ``preset.json`` (the preset its rows belong to: a folder never mixes two),
``rows/<row>.json`` (finished rows: a row whose file exists is not run again), ``models/<row>.safetensors`` with
a JSON sidecar (a trained GHM, saved before its evaluation so a crash there loses no training; its sidecar carries
the training fingerprint; ``models/<row>.pt`` in folders of an older tdflow, still read),
``checkpoints/<row>.ckpt`` (a part-trained GHM: the next run resumes it) and ``logs/``.

Provenance is checked on resume: a row file must hold the expected key, a saved model must belong to its row and
have been trained with the settings the row asks for now (same training fingerprint), else a one-line error
names the file. Any executor (local processes, Ray workers on a shared path) writes into the same store.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
import subprocess
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from tdflow.errors import TdflowError
from tdflow.runs.cache import data_tag
from tdflow.runs.jsonio import atomic_write_json
from tdflow.training.precision import trained_config

ROW_FORMAT = 1
# What every reader of a row (the runner's skip check, the report) relies on, with its JSON type.
ROW_FIELDS: dict[str, type] = {"experiment": str, "variant": str, "domain": str, "task": str, "method": str,
                               "seed": int, "metrics": dict, "eval": dict}


@dataclass(frozen=True)
class RowKey:
    """What identifies one row of an experiment."""

    experiment: str
    scale: str
    task: str
    method: str
    seed: int
    variant: str

    @property
    def row_id(self) -> str:
        return f"{self.task}__{self.method}__{self.variant}__s{self.seed}"


def row_path(out: Path, key: RowKey) -> Path:
    return Path(out) / "rows" / f"{key.row_id}.json"


# A run folder's GHM files: new ones in the artefact format; older folders hold .pt files, which are still used.
MODEL_SUFFIX, LEGACY_MODEL_SUFFIX = ".safetensors", ".pt"


def model_path(out: Path, key: RowKey) -> Path:
    """Where a row's trained GHM is saved."""
    return Path(out) / "models" / f"{key.row_id}{MODEL_SUFFIX}"


def saved_model_file(models: Path, row_id: str) -> Path | None:
    """The GHM file of row ``row_id`` in the ``models`` folder of a run folder (an older tdflow's ``.pt`` one
    too), or None."""
    for suffix in (MODEL_SUFFIX, LEGACY_MODEL_SUFFIX):
        if (p := Path(models) / f"{row_id}{suffix}").is_file():
            return p
    return None


def saved_model(out: Path, key: RowKey) -> Path | None:
    """The row's saved GHM file (:func:`model_path`, or an older run folder's ``.pt``), or None."""
    return saved_model_file(Path(out) / "models", key.row_id)


def training_checkpoint(out: Path, key: RowKey) -> Path:
    return Path(out) / "checkpoints" / f"{key.row_id}.ckpt"


def sidecar(path: Path) -> dict[str, Any]:
    """The JSON sidecar of a saved model (``models/<row>.json``), or ``{}``."""
    side = Path(path).with_suffix(".json")
    return json.loads(side.read_text()) if side.is_file() else {}


def check_row_shape(row: Any, path: Path, fields: dict[str, type] | None = None) -> dict[str, Any]:
    """``row`` (parsed from ``path``) if it has the shape of a row, an object with ``fields`` (default
    :data:`ROW_FIELDS`, an experiment's; another row kind names its own) of their types; else a one-line error
    naming the file and the field."""
    hint = "delete it to recompute the row"
    if not isinstance(row, dict):
        raise TdflowError(f"{path}: not a row (a JSON {type(row).__name__}, expected an object); {hint}")
    for k, t in (ROW_FIELDS if fields is None else fields).items():
        v = row.get(k)
        if not isinstance(v, t) or (t is int and isinstance(v, bool)):
            got = "missing" if k not in row else f"a {type(v).__name__}"
            raise TdflowError(f"{path}: row field {k!r} is {got}, expected a {t.__name__}; {hint}")
    return row


def read_row(path: Path, key: RowKey, fields: dict[str, type] | None = None) -> dict[str, Any] | None:
    """A finished row for ``key`` at ``path``, or None if there is none. A row of another key, or without
    ``fields`` (:func:`check_row_shape`), raises."""
    if not path.is_file():
        return None
    try:
        row = json.loads(path.read_text())
    except ValueError as e:
        raise TdflowError(f"{path}: corrupt row file ({e}); delete it to recompute the row") from None
    if not isinstance(row, dict):
        check_row_shape(row, path, fields)  # raises: not an object
    if row.get("format") != ROW_FORMAT or row.get("key") != dataclasses.asdict(key):
        raise TdflowError(f"{path}: holds row {row.get('key')}, expected {dataclasses.asdict(key)}; "
                          "use another --out for another preset")
    return check_row_shape(row, path, fields)


def write_row(out: Path, key: RowKey, row: dict[str, Any]) -> Path:
    """Write a finished row atomically (a reader sees the old file or the new one, never half of one)."""
    path = row_path(out, key)
    atomic_write_json(path, row)
    return path


def check_out_dir(out: Path, name: str, preset: dict[str, Any], settings: dict[str, Any] | None = None,
                  marker_name: str = "preset.json") -> None:
    """Record the preset (and its ``--set`` overrides) in ``out/<marker_name>`` (``preset.json``); refuse an
    ``out`` that holds rows of another preset, or of the same preset with other ``--set`` overrides.

    ``marker_name``: for a folder that holds several presets' rows side by side, one record per part (``tdflow
    bench ogbench``: ``preset-<maze>.json``, one per maze)."""
    marker = Path(out) / marker_name
    mine = json.loads(json.dumps(settings or {}))  # tuples and lists compare equal once both went through JSON
    if marker.is_file():
        old = json.loads(marker.read_text())
        if old.get("name") != name:
            raise TdflowError(f"{out} holds rows of preset {old.get('name')!r}, not {name!r}; use another --out")
        if old.get("settings", {}) != mine:
            raise TdflowError(f"{out} holds rows of {name} with --set {_settings_text(old.get('settings', {}))}, "
                              f"not {_settings_text(mine)}; use another --out")
        return
    atomic_write_json(marker, {"name": name, "preset": preset, **({"settings": mine} if mine else {})})


def _settings_text(settings: dict[str, Any]) -> str:
    return " ".join(f"{k}={json.dumps(v)}" for k, v in settings.items()) or "(none)"


# ----------------------------------------------------------------------------------------- fingerprints
# Settings that change how a run is logged and checkpointed, never what it trains (resume is bit for bit).
_CADENCE_FIELDS = ("log_every", "checkpoint_every")


def training_fingerprint(task: str, method: str, seed: int, gamma: float, train_config: dict[str, Any],
                         method_config: dict[str, Any], data: str, policy_id: str) -> str:
    """A hash of everything that decides a row's trained GHM, and of nothing else.

    Two rows of different experiments with the same fingerprint train the same network (training is
    deterministic under a seed, and the log/checkpoint cadences do not change it: tested), e.g. the horizon
    sweep's gamma = 0.99 row and the quality bench's TD²-CFM row, or the ODE-steps ablation's 10-step row
    and either. The configs are the *resolved* ``train_config``/``method_config`` (as a GHM's meta saves
    them), so a preset whose defaults changed since a model was trained never matches it. The dataset
    enters by :func:`~tdflow.runs.cache.data_tag` (folder name + metadata hash), so a copied or
    moved cache still matches; the policy by its file's SHA-256. The device is not part of it (a GHM
    trained on a GPU may be reused in a CPU run; the row records where its model came from).
    """
    train = {k: v for k, v in train_config.items() if k not in _CADENCE_FIELDS}
    payload = {"task": task, "method": method, "seed": int(seed), "gamma": float(gamma),
               "train_config": train, "method_config": method_config,
               "data": data_tag(Path(data)) if Path(data).is_dir() else str(data), "policy_id": policy_id}
    # through JSON first, so tuples (a fresh config) and lists (read back from a JSON file) agree
    blob = json.dumps(json.loads(json.dumps(payload)), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def row_fingerprint(row: dict[str, Any]) -> str | None:
    """The fingerprint of a finished row JSON, from the configs its model was actually trained with
    (rows written before fingerprints existed included); None for a row without them."""
    try:
        meta = row["ghm_meta"]
        return training_fingerprint(row["task"], row["method"], row["seed"], row["gamma"], trained_config(meta),
                                    meta["method_config"], row["inputs"]["data"], row["inputs"]["policy_id"])
    except (KeyError, TypeError):
        return None


def find_reusable_model(dirs: tuple[str, ...], fingerprint: str) -> Path | None:
    """A saved GHM in one of the run folders ``dirs`` trained exactly as ``fingerprint`` says, or None.

    Looks at the model sidecars (which carry the fingerprint since it exists) and at finished row JSONs
    (older runs), in the order given.
    """
    for d in map(Path, dirs):
        for side in sorted((d / "models").glob("*.json")):
            try:
                meta = json.loads(side.read_text())
            except ValueError:
                continue
            if meta.get("fingerprint") == fingerprint and (model := saved_model_file(side.parent, side.stem)):
                return model
        for row_file in sorted((d / "rows").glob("*.json")):
            try:
                row = json.loads(row_file.read_text())
            except ValueError:
                continue
            model = saved_model_file(d / "models", row_file.stem)
            if model is not None and row_fingerprint(row) == fingerprint:
                return model
    return None


def check_model_provenance(path: Path, expected: str) -> None:
    """A saved model reloaded on resume must have been trained as its row asks now: its sidecar's fingerprint
    (when it has one) must equal ``expected`` (one-line error otherwise)."""
    have = sidecar(path).get("fingerprint")
    if have is not None and have != expected:
        raise TdflowError(f"{path}: trained with other settings (training fingerprint {have}, this row's is "
                          f"{expected}); delete it to retrain, or use another --out")


def versions() -> dict[str, str]:
    """Package versions and the git commit, recorded in every row."""
    out = {"python": platform.python_version()}
    for pkg in ("tdflow", "torch", "numpy", "mujoco", "dm-control", "POT"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "missing"
    try:
        out["git"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                    timeout=5, cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        out["git"] = "unknown"
    return out
