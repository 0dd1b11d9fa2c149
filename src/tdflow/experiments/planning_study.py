"""The planning study of paper §5.2 (Table 15, Fig. 3, Tables 9 and 17): ``tdflow gpi-study DOMAIN``.

Per seed, everything is trained once on the domain's reward-free data and reused for every task:

1. FB (``tdflow.fb``): the policy family ``pi_z`` and the zero-shot task embedding ``w_r``;
2. one policy-conditioned GHM per method at ``gamma`` (z from FB's training distribution, §9 item 10),
   plus, for the switching planner, the first method's GHM at the lower discount ``switch_gamma``;
3. the one-step dynamics model of the MPPI baseline.

Then, for every task, the planners of the registry (:mod:`tdflow.planning.registry`) run the same simulator
episodes (env seeds ``1000, 1001, ...``): ``fb`` (follow ``pi_{w_r}``), ``fb-gpi`` (candidates scored by
``F^T w_r``), ``gpi-<method>`` (eq. 15), ``gpi-crn-<method>`` (the same with common random numbers),
``switching-<method>`` (GPI over geometric switching policies, beyond the paper) and ``mppi``.

The work runs on the shared run layer (:mod:`tdflow.runs`), in three stages of rows on an executor
(``--executor local|ray``, ``--jobs``): each seed's FB and dynamics model, then its GHMs (they model FB's
family), then the planner rows. A model job writes ``<out>/models/<name>`` with a JSON sidecar holding its
fingerprint; a planner row is ``<out>/rows/<task>__<planner>__<candidates>__s<seed>.json`` in the row store
(:mod:`tdflow.runs.store`: atomic, keyed, with its fingerprint and the fingerprints of the models it read).
A rerun skips finished rows and reuses saved models; a model or row made with other settings than the preset's
now is refused in one line. ``tdflow gpi-study --report-only`` writes the tables.
"""

from __future__ import annotations

import argparse
import csv as csvmod
import dataclasses
import hashlib
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

import tdflow
from tdflow.api import HOW_FIELDS, config_difference, expected_configs
from tdflow.cliargs import out_dir, parse_set, positive_int, seed_list
from tdflow.configbase import cache_key_dict
from tdflow.data import load
from tdflow.devices import resolve_device
from tdflow.envs.ogbench import DOMAINS as OGBENCH_DOMAINS
from tdflow.envs.ogbench import TASKS as OGBENCH_TASKS
from tdflow.errors import TdflowError
from tdflow.experiments.cli import add_executor_arguments, add_set_argument, executor_from
from tdflow.experiments.presets import DIFFUSION_METHOD_OVERRIDES, DataSpec
from tdflow.experiments.runner import dispatch, executor_for, raise_failed, seed_range
from tdflow.experiments.stats import bootstrap_ci
from tdflow.fb import load_fb, train_fb
from tdflow.fb.config import FBConfig, get_fb_preset, parse_fb_set
from tdflow.fb.train import fb_checkpoint_step
from tdflow.planning.cli import infer_task
from tdflow.planning.dynamics import load_dynamics, train_dynamics
from tdflow.planning.dynamics import preset as dynamics_preset
from tdflow.planning.gpi import gpi_preset
from tdflow.planning.registry import PLANNERS, PlannerInputs, PlannerSpec, get_planner, row_kind
from tdflow.policies.evaluate import evaluate_return
from tdflow.runs.cache import data_tag, default_cache, ensure_data
from tdflow.runs.executors import Executor, LocalExecutor
from tdflow.runs.hashing import file_sha256
from tdflow.runs.jsonio import atomic_write_json, jsonable
from tdflow.runs.store import (
    ROW_FORMAT,
    RowKey,
    check_model_provenance,
    check_row_shape,
    read_row,
    row_path,
    sidecar,
    training_fingerprint,
    versions,
    write_row,
)
from tdflow.training.checkpoint import checkpoint_step, resume_cadence
from tdflow.training.settings import check_settings

MAZE_TASKS = ("maze-fast_slow", "maze-loop", "maze-reach_bottom_left", "maze-reach_bottom_left_long",
              "maze-reach_bottom_right", "maze-reach_top_left", "maze-reach_top_right", "maze-square")
GPI_TASKS = {
    "maze": MAZE_TASKS,
    "walker": ("walker-run", "walker-spin", "walker-stand", "walker-walk"),
    "cheetah": ("cheetah-flip", "cheetah-flip_backward", "cheetah-run", "cheetah-run_backward", "cheetah-walk",
                "cheetah-walk_backward"),
}
TD_METHODS = ("td-dd", "td2-dd", "td-cfm", "td-cfm-c", "td2-cfm")


@dataclass(frozen=True)
class StudyPreset:
    """Everything that fixes the rows of one planning study at one scale."""

    scale: str
    domain: str
    tasks: tuple[str, ...]
    seeds: int
    data: DataSpec
    fb_preset: str
    ghm_methods: tuple[str, ...]
    ghm_preset: str
    fb_overrides: tuple[tuple[str, Any], ...] = ()
    ghm_overrides: tuple[tuple[str, Any], ...] = ()
    # per-method GHM overrides on top of ghm_overrides (the experiment presets' method_overrides): (method, overrides)
    method_overrides: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    gamma: float = 0.99
    switch_gamma: float | None = 0.95
    switch_overrides: tuple[tuple[str, Any], ...] = ()
    dynamics_preset: str = "cpu"
    planner_preset: str = "cpu"  # the candidate planners' presets (GPI, FB-GPI, switching: PlannerSpec.candidates)
    planner_overrides: tuple[tuple[str, Any], ...] = ()  # applied to the candidate planners' configs
    mppi_preset: str = "cpu"  # the preset scale of the planners without candidates (MPPI)
    candidates: tuple[str, ...] = ("train",)
    episodes: int = 3
    planners: tuple[str, ...] = field(default_factory=lambda: tuple(PLANNERS))  # registered names
    note: str = ""
    settings: tuple[tuple[str, Any], ...] = ()
    """``--set FIELD=VALUE`` overrides already merged into ``ghm_overrides`` (:func:`with_study_settings`);
    recorded in ``preset.json``. The GHMs' fingerprints carry them, so a model or row of other settings is refused."""

    @property
    def name(self) -> str:
        return f"gpi-{self.domain}/{self.scale}"

    def overrides_for(self, method: str) -> dict[str, Any]:
        """The GHM overrides of ``method``'s GHM: the preset's ``ghm_overrides``, then the method's own."""
        return {**dict(self.ghm_overrides), **dict(dict(self.method_overrides).get(method, ()))}


# The policy-conditioned GHM: 24k steps (6k before 2026-12-13). On the maze's validation episodes (env
# seeds 5000-5001, never the reporting ones) the 24k-step GHM raised GHM-GPI on 7 of 8 tasks
# (docs/planning_study.md); it trained at ~96 ms a step on one core of an AMX CPU in bf16 + torch.compile
# (2,311 s CPU). The precision is TrainConfig's default amp="auto" (bf16 where the hardware runs it faster,
# else fp32); GHMs cached with amp="bf16" are still accepted (amp is a how-setting, api.HOW_FIELDS).
_CPU_GHM = (("steps", 24_000), ("batch_size", 128), ("widths", (128, 128, 128)), ("cond_widths", (128, 128)),
            ("compile", True))


def _fb_size(c: FBConfig) -> str:
    """How a study note names its FB: ``FB cpu preset (72k steps, batch 512, 256 wide, averaged from 48k)``."""
    averaged = f", averaged from {c.model_ema_start // 1000}k" if c.model_ema is not None else ""
    return f"FB cpu preset ({c.steps // 1000}k steps, batch {c.batch_size}, {c.forward_hidden} wide{averaged})"


def _presets() -> dict[tuple[str, str], StudyPreset]:
    out = {}
    for domain, tasks in GPI_TASKS.items():
        out[(domain, "paper")] = StudyPreset(
            "paper", domain, tasks, seeds=3, data=DataSpec(), fb_preset="paper", ghm_methods=TD_METHODS,
            ghm_preset="paper-multi", method_overrides=DIFFUSION_METHOD_OVERRIDES, planner_preset="paper",
            mppi_preset="paper",
            candidates=("random", "local", "train"), episodes=100,
            note="the paper's settings: Table 8 FB, Table 5 multi-policy GHMs (8M steps, 1024 wide, EMA 1e-4), "
                 "256 candidates x 128 samples re-planned every step, 100 episodes, 3 seeds, 10M RND steps")
        fb_cpu = get_fb_preset(domain, "cpu")
        cpu_tasks = tasks if domain == "maze" else tasks[2:4] if domain == "walker" else ("cheetah-run", "cheetah-walk")
        out[(domain, "cpu")] = StudyPreset(
            "cpu", domain, cpu_tasks, seeds=2 if domain == "maze" else 1, data=DataSpec(steps=200_000, preset="cpu"),
            fb_preset="cpu", ghm_methods=("td2-cfm",), ghm_preset="cpu", ghm_overrides=_CPU_GHM,
            switch_overrides=(("steps", 4000),), planner_overrides=(("replan_every", 10),), episodes=2,
            note=f"cpu scale (fewer of everything, said here): {_fb_size(fb_cpu)}; "
                 "one TD²-CFM GHM (24k steps, batch 128, auto amp, 128 wide) + a 4k-step γ = 0.95 GHM for "
                 "switching; planners' cpu presets (GPI 24 candidates x 16 samples, switching 4² pairs, "
                 "MPPI 64 x 3 rounds; GPI and switching re-plan every 10 steps, MPPI every 8); Train "
                 "candidates only; 2 episodes per task; 200k RND steps (the paper: 256 x 128, every step, "
                 "100 episodes, 10M steps)")
        out[(domain, "tiny")] = dataclasses.replace(
            out[(domain, "cpu")], scale="tiny",
            tasks=("maze-reach_top_left",) if domain == "maze" else tasks[:1], seeds=1,
            data=DataSpec(steps=2000, preset="cpu"),
            fb_preset="tiny", fb_overrides=(), ghm_preset="tiny", ghm_overrides=(("steps", 20),),
            switch_overrides=(("steps", 20),),
            dynamics_preset="tiny", planner_preset="tiny", planner_overrides=(("replan_every", 25),),
            mppi_preset="tiny", episodes=1,
            note="tiny test scale: numbers are meaningless")
    out.update(_ogbench_presets(out))
    return out


# OGBench's point mazes: the built-in maze's study (a 2-D point mass too, so its FB, GHM and planner settings) on
# each point maze's own reward-free data, the local generator's oracle-noisy (OGBench's navigate recipe), collected into
# the cache folder `tdflow bench ogbench` and `tdflow run ogbench` use at the same preset, so one collection
# serves all three. Tasks: OGBench's five evaluation tasks.
OGBENCH_GPI_TASKS = {d: tuple(f"{d}-{t}" for t in OGBENCH_TASKS) for d in OGBENCH_DOMAINS}
# cpu data: the benchmark's cpu sizes (medium 100k, large 200k: about 4k steps per free cell of either maze)
_OGBENCH_CPU_DATA = {"ogbench-pointmaze-medium": 100_000, "ogbench-pointmaze-large": 200_000}


def _ogbench_presets(base: dict[tuple[str, str], StudyPreset]) -> dict[tuple[str, str], StudyPreset]:
    out = {}
    for domain, tasks in OGBENCH_GPI_TASKS.items():
        steps = _OGBENCH_CPU_DATA[domain]
        out[(domain, "cpu")] = dataclasses.replace(
            base[("maze", "cpu")], domain=domain, tasks=tasks, seeds=1,
            data=DataSpec(algo="oracle-noisy", steps=steps, preset="cpu"),
            note=f"cpu scale on OGBench {domain.removeprefix('ogbench-')}: the maze's cpu study "
                 f"({_fb_size(get_fb_preset(domain, 'cpu'))}; one TD²-CFM GHM of 24k steps, batch 128, 128 wide "
                 "+ a 4k-step γ = 0.95 GHM for switching; the planners' cpu presets, GPI and switching re-plan "
                 f"every 10 steps; Train candidates only; 2 episodes per task) on OGBench's 5 tasks, 1 seed, "
                 f"{steps // 1000}k oracle-noisy steps (OGBench's navigate recipe, the local generator)")
        # tiny: task1, whose goal the first 2000 generated steps (seed 0) pass, so w_r has rewards to infer from
        out[(domain, "tiny")] = dataclasses.replace(
            base[("maze", "tiny")], domain=domain, tasks=tasks[:1],
            data=DataSpec(algo="oracle-noisy", steps=2000, preset="tiny"))
    return out


PRESETS = _presets()
STUDY_DOMAINS: tuple[str, ...] = tuple(dict.fromkeys(d for d, _ in PRESETS))

# --set fields the study fixes itself, with what sets them instead
_NOT_SETTINGS = {"seed": "use --seeds", "gamma": "the study's discounts are its preset's",
                 "method": "the GHM methods are the preset's", "preset": "use --preset",
                 "checkpoint_every": "the study checkpoints each GHM about every 5 % of its run"}


def with_study_settings(p: StudyPreset, settings: dict[str, Any]) -> StudyPreset:
    """``p`` with ``--set FIELD=VALUE`` overrides merged into its GHM overrides (``ghm_overrides``), so they reach
    every GHM of ``ghm_methods`` at ``gamma``; the switching GHM at ``switch_gamma`` is trained with those and its
    own ``switch_overrides`` on top, which keep their values (at cpu and tiny: its ``steps``).

    Each GHM's resulting settings are checked by ``training.settings.check_settings``, the check of ``tdflow run``,
    ``bench quality`` and ``tdflow.train``: an unknown field (a method field one of the study's methods lacks too)
    or a value out of range is one line, before any work."""
    if not settings:
        return p
    for k in settings:
        if k in _NOT_SETTINGS:
            raise TdflowError(f"--set {k}=...: {k} is not a training setting here; {_NOT_SETTINGS[k]}")
    # a --set of a field that a method override also sets wins over it, as in `tdflow run`
    kept = ((m, tuple((k, v) for k, v in over if k not in settings)) for m, over in p.method_overrides)
    methods = tuple((m, over) for m, over in kept if over)
    out = dataclasses.replace(p, ghm_overrides=tuple({**dict(p.ghm_overrides), **settings}.items()),
                              method_overrides=methods, settings=(*p.settings, *settings.items()),
                              note=f"{p.note}; --set " + " ".join(f"{k}={json.dumps(v)}" for k, v in settings.items()))
    ghms = [(f"the {m} GHM", m, out.overrides_for(m)) for m in out.ghm_methods]
    if out.switch_gamma is not None:
        ghms.append((f"the switching GHM (gamma {out.switch_gamma})", out.ghm_methods[0],
                     {**out.overrides_for(out.ghm_methods[0]), **dict(out.switch_overrides)}))
    for what, method, over in ghms:
        try:
            check_settings(out.ghm_preset, method, over)
        except TdflowError as e:
            raise TdflowError(f"--set, for {what}: {e}") from None
    return out


def with_fb_settings(p: StudyPreset, settings: dict[str, Any]) -> StudyPreset:
    """``p`` with ``--fb-set FIELD=VALUE`` overrides merged into its FB overrides (``fb_overrides``): every seed's FB
    is trained with them. FB's fingerprint holds its resolved config, so a saved FB (and the GHMs and rows made
    from it) of other settings is refused. The resolved config is checked here (``get_fb_preset``: an unknown
    field or a value out of range is one line, before any work)."""
    if not settings:
        return p
    merged = {**dict(p.fb_overrides), **settings}
    try:
        get_fb_preset(p.domain, p.fb_preset, **merged)
    except TdflowError as e:
        raise TdflowError(f"--fb-set: {e}") from None
    return dataclasses.replace(p, fb_overrides=tuple(merged.items()),
                               note=f"{p.note}; --fb-set " + " ".join(f"{k}={v}" for k, v in settings.items()))


def preset_from(args: argparse.Namespace) -> StudyPreset:
    """The preset a ``tdflow gpi-study`` command runs: the domain's at ``--preset``, its ``--planners`` and ``--set``
    overrides; a bad one is one line, before any work."""
    p = get_study_preset(args.domain, args.preset)
    if args.planners:
        kinds = tuple(k.strip() for k in args.planners.split(",") if k.strip())
        bad = [k for k in kinds if k not in PLANNERS]
        if bad or not kinds:
            raise TdflowError(f"--planners: unknown planner {bad[0] if bad else args.planners!r}; "
                              f"choose from {', '.join(PLANNERS)}")
        p = dataclasses.replace(p, planners=kinds)
    p = with_fb_settings(p, parse_fb_set(getattr(args, "fb_settings", []) or [], "--fb-set"))
    return with_study_settings(p, parse_set(getattr(args, "settings", []) or []))


def get_study_preset(domain: str, scale: str) -> StudyPreset:
    if domain == "quadruped":
        raise TdflowError("quadruped: its GHM state adds physics (root height, quaternion) to the observation FB acts "
                          "on, so GHM samples cannot be fed to pi_z; the planning study supports maze, walker, cheetah")
    if (domain, scale) not in PRESETS:
        scales = sorted({s for _, s in PRESETS})
        raise TdflowError(f"no planning-study preset for domain {domain!r} at scale {scale!r}; domains "
                          f"{', '.join(STUDY_DOMAINS)}, scales {', '.join(scales)}")
    return PRESETS[(domain, scale)]


# ------------------------------------------------------------------------------------------- rows
class StudyRow(NamedTuple):
    """One row of a task and seed: its planner name, GHM method, candidate distribution and registry entry."""

    name: str
    method: str | None
    candidates: str | None
    kind: str


def planner_rows(p: StudyPreset) -> list[StudyRow]:
    """The rows of one task and seed, laid out by each planner's registry entry (``per_method``,
    ``candidates``); a planner that needs the switch GHM has no rows without ``switch_gamma``."""
    rows: list[StudyRow] = []
    for kind in p.planners:
        spec = get_planner(kind)
        if "ghm_switch" in spec.needs and p.switch_gamma is None:
            continue
        methods: tuple[str | None, ...] = (
            p.ghm_methods if spec.per_method == "all" else p.ghm_methods[:1] if spec.per_method == "first" else (None,))
        cands: tuple[str | None, ...] = p.candidates if spec.candidates else (None,)
        rows += [StudyRow(spec.row_name(m), m, c, kind) for m in methods for c in cands]
    return rows


def study_config(spec: PlannerSpec, p: StudyPreset, candidates: str | None) -> Any:
    """The config of a row of ``spec``: the candidate planners' preset and overrides with the row's candidate
    distribution, or the planner's own preset at ``p.mppi_preset``; ``None`` for a planner without config."""
    if spec.candidates:
        return spec.config(p.planner_preset, **dict(p.planner_overrides), candidates=candidates)
    return spec.config(p.mppi_preset)


def _config_dict(cfg: Any) -> dict[str, Any] | None:
    return None if cfg is None else dataclasses.asdict(cfg)


def row_id(task: str, planner: str, cand: str | None, seed: int) -> str:
    return f"{task}__{planner}__{cand or 'none'}__s{seed}"


def row_key(p: StudyPreset, task: str, r: StudyRow, seed: int) -> RowKey:
    """The row-store key of a planner row; its ``row_id`` is :func:`row_id` (the file names rows always had)."""
    return RowKey(f"gpi-{p.domain}", p.scale, task, r.name, seed, r.candidates or "none")


# What the report reads from a planner row, with its JSON type (a row file without them is refused).
STUDY_ROW_FIELDS: dict[str, type] = {"study": str, "domain": str, "task": str, "planner": str, "seed": int,
                                     "episodes": int, "env_seeds": list, "returns": list, "return_mean": float}


def read_study_row(path: Path, key: RowKey) -> dict[str, Any] | None:
    """The finished planner row at ``path`` (checked: its key, its fields), or None.

    Rows written before the study had a row store carry no ``format``/``key``; they are the same rows (same
    file names, same fields), so they still count as finished, checked for their fields only.
    """
    if not path.is_file():
        return None
    try:
        raw = json.loads(path.read_text())
    except ValueError:
        raw = None  # read_row says it is corrupt, in one line
    if isinstance(raw, dict) and "format" not in raw:
        return check_row_shape(raw, path, STUDY_ROW_FIELDS)
    return read_row(path, key, STUDY_ROW_FIELDS)


# ------------------------------------------------------------------------------------ fingerprints
def _digest(payload: dict[str, Any]) -> str:
    # through JSON first, so tuples (a fresh config) and lists (read back from a file) agree
    blob = json.dumps(json.loads(json.dumps(payload, default=jsonable)), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def fb_fingerprint(p: StudyPreset, seed: int, data_dir: Path) -> str:
    """What decides a seed's FB: the domain, its resolved config, the seed and the dataset (a config field added
    later counts only away from its default, so the FBs saved before it keep their fingerprints)."""
    cfg = get_fb_preset(p.domain, p.fb_preset, **dict(p.fb_overrides))
    return _digest({"model": "fb", "domain": p.domain, "config": cache_key_dict(cfg), "seed": int(seed),
                    "data": data_tag(Path(data_dir))})


def ghm_fingerprint(p: StudyPreset, method: str, gamma: float, overrides: tuple[tuple[str, Any], ...], seed: int,
                    data_dir: Path, fb: str) -> str:
    """What decides a policy-conditioned GHM (``runs.store.training_fingerprint``): its resolved configs less the
    how-settings (``amp``, ``compile`` and the cadences, which a cached GHM may differ in), the dataset and the
    FB family it models, named by FB's fingerprint ``fb`` (known before FB is trained, unlike its file's hash)."""
    train, mcfg = expected_configs(p.ghm_preset, method, {**p.overrides_for(method), **dict(overrides)})
    train = {k: v for k, v in train.items() if k not in HOW_FIELDS}
    return training_fingerprint(p.domain, method, seed, gamma, train, mcfg, str(data_dir), f"fb:{fb}")


def dynamics_fingerprint(p: StudyPreset, seed: int, data_dir: Path) -> str:
    cfg = dynamics_preset(p.dynamics_preset)
    return _digest({"model": "dynamics", "config": dataclasses.asdict(cfg), "seed": int(seed),
                    "data": data_tag(Path(data_dir))})


# ------------------------------------------------------------------------------------- artefacts
def _timed(fn: Any) -> tuple[Any, float, float]:
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def ortho_error(fb: Any, data: Any, seed: int, n: int = 20_000) -> float:
    """``||E[B B^T] - I||_F / sqrt(d)`` on ``n`` uniformly drawn next states (as ``tdflow train-fb`` reports)."""
    idx = np.sort(np.random.default_rng(seed).choice(data.next_obs.shape[0], size=min(n, data.next_obs.shape[0]),
                                                     replace=False))
    return float(fb.orthonormality_error(data.next_obs[idx]))


def fb_file(models: Path, seed: int) -> Path:
    return models / f"fb_s{seed}.safetensors"


def ghm_file(models: Path, method: str, gamma: float, seed: int) -> Path:
    return models / f"ghm_{method}_g{gamma}_s{seed}.pt"


def dynamics_file(models: Path, seed: int) -> Path:
    return models / f"dynamics_s{seed}.safetensors"


def ensure_fb(p: StudyPreset, data: Any, seed: int, models: Path, progress: bool,
              fingerprint: str | None = None) -> tuple[Any, Path]:
    path = fb_file(models, seed)
    if path.is_file():
        return load_fb(path, domain=p.domain), path
    print(f"[fb] seed {seed}: training FB ({p.fb_preset}{', ' if p.fb_overrides else ''}"
          f"{', '.join(f'{k}={v}' for k, v in p.fb_overrides)})", flush=True)
    # checkpointed every 5 % of the run, as the GHMs are: a study stopped while FB trains continues it (train_fb
    # refuses a checkpoint of other data, seed or settings, so only this FB's run can be resumed)
    ckpt = path.with_suffix(".ckpt")
    if (step := fb_checkpoint_step(ckpt)) is not None:
        print(f"[resume] seed {seed}: FB from its training checkpoint at step {step}", flush=True)
    fb, wall, cpu = _timed(lambda: train_fb(data, p.domain, preset=p.fb_preset, seed=seed, progress=progress,
                                            checkpoint=ckpt, resume=True, **dict(p.fb_overrides)))
    fb.save(path)
    orth = ortho_error(fb, data, seed)
    atomic_write_json(path.with_suffix(".json"), {"wall_s": wall, "cpu_s": cpu, "orthonormality_error": orth,
                                                  **({"fingerprint": fingerprint} if fingerprint else {})})
    ckpt.unlink(missing_ok=True)
    print(f"[fb] seed {seed}: {wall:.0f} s wall, {cpu:.0f} s CPU; orthonormality error {orth:.3f}", flush=True)
    return fb, path


def ensure_ghm(p: StudyPreset, data: Any, fb: Any, fb_path: Path, method: str, gamma: float,
               overrides: tuple[tuple[str, Any], ...], seed: int, models: Path, progress: bool,
               fingerprint: str | None = None) -> Any:
    """A policy-conditioned GHM of FB's family (the same recipe as ``tdflow train-ghm``), cached; its JSON
    sidecar carries ``fingerprint`` (:func:`ghm_fingerprint`), checked when a later run reuses it."""
    path = ghm_file(models, method, gamma, seed)
    over = p.overrides_for(method)
    over.update(overrides)
    if path.is_file():
        ghm = tdflow.load(path)
        _check_cached_ghm(ghm, path, p.ghm_preset, method, over)
        return ghm
    pool = data.next_obs
    print(f"[ghm] seed {seed}: {method} at gamma {gamma} ({p.ghm_preset}, {over})", flush=True)
    # checkpointed every ~5 % of the run: a study stopped while a GHM trains continues it on the next run
    ckpt = path.with_suffix(".ckpt")
    if (step := checkpoint_step(ckpt)) is not None:
        print(f"[resume] seed {seed}: {method} g{gamma} from its training checkpoint at step {step}", flush=True)
    ghm, wall, cpu = _timed(lambda: tdflow.train(
        data, fb.act, method=method, gamma=gamma, seed=seed, preset=p.ghm_preset, progress=progress,
        z_sampler=lambda n, g: fb.sample_z(n, g, obs_pool=pool), checkpoint=ckpt, resume=True,
        **resume_cadence(p.ghm_preset, over), **over))
    ghm.meta.update(domain=p.domain, fb={"path": str(fb_path), "sha256": file_sha256(fb_path), "z_dim": int(fb.z_dim)},
                    train_seconds={"wall": wall, "cpu": cpu})
    ghm.save(path)
    if fingerprint:
        atomic_write_json(path.with_suffix(".json"), {"wall_s": wall, "cpu_s": cpu, "fingerprint": fingerprint})
    ckpt.unlink(missing_ok=True)
    print(f"[ghm] seed {seed}: {method} g{gamma}: {wall:.0f} s wall, {cpu:.0f} s CPU", flush=True)
    return ghm


def _check_cached_ghm(ghm: Any, path: Path, preset: str, method: str, over: dict[str, Any]) -> None:
    """A GHM found in ``models/`` must have been trained with the preset's settings (one-line error if not)."""
    diff = config_difference(ghm.meta, *expected_configs(preset, method, over))
    if diff:
        k, have, want = diff
        raise TdflowError(f"{path}: trained with {k}={have!r}, this study's preset says {want!r}; "
                          f"delete it or use another --out")


def ensure_dynamics(p: StudyPreset, data: Any, seed: int, models: Path, progress: bool,
                    fingerprint: str | None = None) -> Any:
    path = dynamics_file(models, seed)
    if path.is_file():
        return load_dynamics(path, obs_dim=data.state_dim, action_dim=data.action_dim)
    print(f"[dynamics] seed {seed}: training the one-step model ({p.dynamics_preset})", flush=True)
    model, wall, cpu = _timed(lambda: train_dynamics(data, p.dynamics_preset, seed=seed, progress=progress))
    model.save(path)
    atomic_write_json(path.with_suffix(".json"), {"wall_s": wall, "cpu_s": cpu,
                                                  **({"fingerprint": fingerprint} if fingerprint else {})})
    return model


# ------------------------------------------------------------------------------------------- jobs
@dataclass(frozen=True)
class ModelKey:
    """The key of a model job: its file's stem (``fb_s0``, ``ghm_td2-cfm_g0.99_s0``, ``dynamics_s0``), which
    names its running marker as a row id names a row's."""

    name: str

    @property
    def row_id(self) -> str:
        return self.name


@dataclass(frozen=True)
class StudyJob:
    """One unit of the study on an executor: a seed's model (``model`` = ``fb``, ``ghm``, ``ghm_switch``,
    ``dynamics``) or a planner row (``row``). Paths only, so a worker reloads the data and the models it reads."""

    key: ModelKey | RowKey
    out: str
    preset: StudyPreset
    data_dir: str
    seed: int
    # the fingerprints of the seed's models this job trains or reads ("fb", "ghm", "ghm_switch", "dynamics")
    models: tuple[tuple[str, str], ...]
    model: str = ""
    method: str | None = None
    gamma: float = 0.0
    overrides: tuple[tuple[str, Any], ...] = ()
    task: str = ""
    row: StudyRow | None = None
    fingerprint: str = ""  # a planner row's: its config, episodes and the models it reads
    threads: int = 1
    progress: bool = False


def study_row(job: StudyJob, where: dict[str, Any] | None = None) -> dict[str, Any]:
    """The study's row function on an executor (``runs.executors``' contract): never raises; returns
    ``{"row_id", "status": "done"|"error", ...}``; the job writes its model or row file itself."""
    torch.set_num_threads(max(1, job.threads))
    try:
        row = _train_model(job) if job.model else _planner_row(job, where)
        return {"row_id": job.key.row_id, "status": "done", "row": row}
    except TdflowError as e:
        return {"row_id": job.key.row_id, "status": "error", "error": str(e)}
    except Exception as e:  # noqa: BLE001 - one failing row must not take the other workers' rows down
        return {"row_id": job.key.row_id, "status": "error", "error": f"{type(e).__name__}: {e}"}


def _train_model(job: StudyJob) -> dict[str, Any]:
    p, models, fps = job.preset, Path(job.out) / "models", dict(job.models)
    data = load(job.data_dir, domain=p.domain, progress=False).transitions()
    if job.model == "fb":
        ensure_fb(p, data, job.seed, models, job.progress, fps["fb"])
    elif job.model == "dynamics":
        ensure_dynamics(p, data, job.seed, models, job.progress, fps["dynamics"])
    else:
        fb_path = fb_file(models, job.seed)
        fb = load_fb(fb_path, domain=p.domain)
        ensure_ghm(p, data, fb, fb_path, str(job.method), job.gamma, job.overrides, job.seed, models, job.progress,
                   fps[job.model])
    side = sidecar(models / f"{job.key.row_id}.json")
    return {"model": job.key.row_id, "wall_s": side.get("wall_s"), "cpu_s": side.get("cpu_s")}


def _planner_row(job: StudyJob, where: dict[str, Any] | None) -> dict[str, Any]:
    """Evaluate one planner on its task's episodes with the seed's saved models and write its row."""
    p, models, seed, task = job.preset, Path(job.out) / "models", job.seed, job.task
    assert job.row is not None and isinstance(job.key, RowKey)
    name, method, cand, kind = job.row
    spec = PLANNERS[kind]
    fb = load_fb(fb_file(models, seed), domain=p.domain)
    # the GHMs on the device they were trained on (tdflow.train's default, "auto"), as the planners of a study's
    # first run always had them (loading them on the CPU would make a GPU study plan on the CPU)
    on = resolve_device("auto")
    ghm = tdflow.load(ghm_file(models, method, p.gamma, seed), device=on) if method and "ghm" in spec.needs else None
    switch = None
    if "ghm_switch" in spec.needs and p.switch_gamma is not None:
        switch = tdflow.load(ghm_file(models, p.ghm_methods[0], p.switch_gamma, seed), device=on)
    dyn = None
    if "dynamics" in spec.needs:
        dyn = load_dynamics(dynamics_file(models, seed), obs_dim=fb.obs_dim, action_dim=fb.action_dim)
    # w_r: the same transitions for every planner of a task (the candidate planners' reward_samples)
    reward_samples = gpi_preset(p.planner_preset, **dict(p.planner_overrides)).reward_samples
    w_r, pool, n_r = infer_task(fb, Path(job.data_dir), task, reward_samples, seed)
    cfg = study_config(spec, p, cand)
    planner = spec.build(PlannerInputs(task, fb, w_r, cfg, seed, pool, ghm=ghm, ghm_switch=switch, dynamics=dyn))
    planner.reset()
    (returns, wall, cpu) = _timed(partial(evaluate_return, planner, task, p.episodes, seed=1000,
                                          progress=job.progress))
    lat, choices = planner.latency_summary(), planner.choice_summary()
    row = {"study": p.name, "domain": p.domain, "task": task, "planner": name, "method": method,
           "candidates": cand, "seed": seed, "episodes": p.episodes, "env_seeds": [1000, 1000 + p.episodes - 1],
           "returns": np.asarray(returns).tolist(), "return_mean": float(np.mean(returns)),
           "return_std": float(np.std(returns)), "eval_wall_s": wall, "eval_cpu_s": cpu,
           "latency": lat, "choices": choices, "reward_samples": n_r,
           "config": _config_dict(cfg),
           "format": ROW_FORMAT, "key": dataclasses.asdict(job.key), "fingerprint": job.fingerprint,
           "models": dict(job.models), "versions": versions(),
           # where it ran: the executor, its node (Ray's node id, the host name locally) and the attempt
           "executor": dict(where or {"executor": "inline"})}
    write_row(Path(job.out), job.key, row)
    return row


def _line(r: dict[str, Any]) -> str:
    """A finished study job in one line: a planner row's return, a model's training time, or the error."""
    if r["status"] != "done":
        return f"{r['row_id']}: FAILED: {r['error']}"
    row = r["row"]
    if "return_mean" in row:
        return (f"{r['row_id']}: return {row['return_mean']:.1f} ± {row['return_std']:.1f} "
                f"({row['eval_wall_s']:.0f} s wall, {row['eval_cpu_s']:.0f} s CPU)")
    if row.get("wall_s") is None:
        return f"{r['row_id']}: trained"
    return f"{r['row_id']}: trained ({row['wall_s']:.0f} s wall, {row['cpu_s']:.0f} s CPU)"


# ------------------------------------------------------------------------------------------ plan
def _row_fingerprint(p: StudyPreset, spec: PlannerSpec, cfg: Any, models: dict[str, str]) -> str:
    """What decides a planner row: the planner, its config, the episodes and the models it reads."""
    reward_samples = gpi_preset(p.planner_preset, **dict(p.planner_overrides)).reward_samples
    return _digest({"planner": spec.name, "config": _config_dict(cfg), "episodes": p.episodes, "env_seed": 1000,
                    "reward_samples": reward_samples, "models": models})


def plan_study(p: StudyPreset, out: Path, data_dir: Path, seeds: Sequence[int], threads: int = 1,
               progress: bool = False) -> tuple[list[list[StudyJob]], int]:
    """The jobs of the pending rows, in three stages: each seed's FB and dynamics model, then its GHMs (of FB's
    policy family), then the planner rows. Returns the stages and the number of finished rows.

    Checked before any work (one line each): a saved model must have been trained as the preset says (its
    sidecar's fingerprint; a GHM's configs too), and a finished row must have been computed as it would be now
    (its fingerprint), else delete it or use another ``--out``.
    """
    models = out / "models"
    common: dict[str, Any] = {"out": str(out), "preset": p, "data_dir": str(data_dir), "threads": threads,
                              "progress": progress}
    stages: list[list[StudyJob]] = [[], [], []]
    finished = 0
    stale: list[tuple[Path, str, str]] = []
    for seed in seeds:
        fps = {"fb": fb_fingerprint(p, seed, data_dir), "dynamics": dynamics_fingerprint(p, seed, data_dir)}
        ghm_fps = {m: ghm_fingerprint(p, m, p.gamma, (), seed, data_dir, fps["fb"]) for m in p.ghm_methods}
        if p.switch_gamma is not None:
            fps["ghm_switch"] = ghm_fingerprint(p, p.ghm_methods[0], p.switch_gamma, p.switch_overrides, seed,
                                                data_dir, fps["fb"])
        wanted: dict[str, StudyJob] = {}  # model file stem -> its job (each model once per seed)
        for task in p.tasks:
            for r in planner_rows(p):
                spec, key = PLANNERS[r.kind], row_key(p, task, r, seed)
                mine = {"fb": fps["fb"]}
                if "ghm" in spec.needs and r.method is not None:
                    mine["ghm"] = ghm_fps[r.method]
                for need in ("ghm_switch", "dynamics"):
                    if need in spec.needs and need in fps:
                        mine[need] = fps[need]
                cfg = study_config(spec, p, r.candidates)
                fp = _row_fingerprint(p, spec, cfg, mine)
                done = read_study_row(row_path(out, key), key)
                if done is not None:
                    finished += 1
                    if "fingerprint" in done and done["fingerprint"] != fp:
                        stale.append((row_path(out, key), done["fingerprint"], fp))
                    continue
                stages[2].append(StudyJob(key, **common, seed=seed, models=tuple(mine.items()), task=task, row=r,
                                          fingerprint=fp))
                for role in mine:
                    job = _model_job(p, role, r, seed, mine, common)
                    wanted.setdefault(job.key.row_id, job)
        for job in wanted.values():
            path = models / (job.key.row_id + (".pt" if job.model.startswith("ghm") else ".safetensors"))
            if path.is_file():
                _check_saved_model(job, path)
            else:
                stages[1 if job.model.startswith("ghm") else 0].append(job)
    if stale:
        path, have, want = stale[0]
        raise TdflowError(f"{path}: computed with other settings (fingerprint {have}, this row's is {want}); "
                          f"delete it to recompute{f' ({len(stale)} such rows)' if len(stale) > 1 else ''}, "
                          "or use another --out")
    return stages, finished


def _model_job(p: StudyPreset, role: str, r: StudyRow, seed: int, fps: dict[str, str],
               common: dict[str, Any]) -> StudyJob:
    """The job that trains the model ``role`` (fb, ghm, ghm_switch, dynamics) that row ``r`` reads."""
    if role in ("fb", "dynamics"):
        return StudyJob(ModelKey(f"{role}_s{seed}"), **common, seed=seed, models=((role, fps[role]),), model=role)
    method, gamma, over = ((str(r.method), p.gamma, ()) if role == "ghm" else
                           (p.ghm_methods[0], float(p.switch_gamma or 0.0), p.switch_overrides))
    return StudyJob(ModelKey(ghm_file(Path(), method, gamma, seed).stem), **common, seed=seed,
                    models=(("fb", fps["fb"]), (role, fps[role])), model=role, method=method, gamma=gamma,
                    overrides=over)


def _check_saved_model(job: StudyJob, path: Path) -> None:
    """A model already in ``models/`` is reused only if trained as the preset says (one line otherwise)."""
    p = job.preset
    if job.model.startswith("ghm"):
        over = {**p.overrides_for(str(job.method)), **dict(job.overrides)}
        _check_cached_ghm(tdflow.load(path), path, p.ghm_preset, str(job.method), over)
    check_model_provenance(path, dict(job.models)[job.model])


def run_study(p: StudyPreset, out: Path, cache: Path, seeds: int | Sequence[int] | None = None, jobs: int = 1,
              data_path: Path | None = None, threads: int = 1, progress: bool = True,
              executor: Executor | None = None) -> int:
    """Prepare the data, then run the pending rows on ``executor`` (default: ``jobs`` local processes; inline
    for one), in the stages of :func:`plan_study`. Returns the planner rows computed."""
    seed_ids = seed_range(p.seeds, seeds)
    n = len(seed_ids)
    if n < 1:
        raise TdflowError(f"--seeds must name at least one seed, got {seeds!r}")
    out.mkdir(parents=True, exist_ok=True)
    preset_file = out / "preset.json"
    mine = {**dataclasses.asdict(p), "name": p.name}
    if preset_file.is_file():
        old = json.loads(preset_file.read_text())
        if old.get("name") != p.name or old.get("tasks") != list(p.tasks):
            raise TdflowError(f"{out}: holds the study {old.get('name')}, not {p.name}; use another --out")
        # a run of some planners (--planners) adds to the folder's rows: record every planner run there
        ran = set(old.get("planners", ())) | set(p.planners)
        mine["planners"] = [k for k in PLANNERS if k in ran] + sorted(ran - set(PLANNERS))
    atomic_write_json(preset_file, mine)
    data_dir, _ = ensure_data(p.domain, p.data, cache, data_path)
    inline = (executor is None and jobs <= 1) or (isinstance(executor, LocalExecutor) and executor.jobs == 1)
    stages, finished = plan_study(p, out, data_dir, seed_ids, threads, progress and inline)
    print(f"[study] {p.name}: {len(p.tasks)} tasks x {len(planner_rows(p))} planners x {n} seeds -> {out}: "
          f"{finished} rows done, {len(stages[2])} to run\n[study] {p.note}", flush=True)
    computed = 0
    for stage in stages:  # a stage needs the models of the stages before it
        if not stage:
            continue
        results = dispatch(stage, executor_for(executor, jobs, len(stage)), study_row, _line, "[study] rows")
        raise_failed([r for r in results if r["status"] != "done"], len(stage))
        computed += sum(1 for r in results if "return_mean" in r["row"])
    return computed


# ---------------------------------------------------------------------------------------- report
def load_study_rows(out: Path) -> list[dict[str, Any]]:
    rows = [json.loads(f.read_text()) for f in sorted((out / "rows").glob("*.json"))]
    if not rows:
        raise TdflowError(f"{out}/rows: no finished rows to report")
    return rows


def _label(r: dict[str, Any]) -> str:
    return r["planner"] + (f" ({r['candidates']})" if r.get("candidates") else "")


def _order(r: dict[str, Any]) -> tuple[int, str]:
    """Table column order of a row: the registry's (fb, fb-gpi, gpi-*, gpi-crn-*, switching-*, mppi), then
    the label; rows of a planner no longer registered go last."""
    names = list(PLANNERS)
    kind = row_kind(r["planner"], r.get("method"))
    return (names.index(kind) if kind in names else len(names)), _label(r)


def study_tables(rows: list[dict[str, Any]], reps: int = 2000) -> tuple[list[str], list[list[Any]]]:
    """Markdown lines (per-task returns, domain mean, % improvement over FB) and CSV records."""
    tasks = sorted({r["task"] for r in rows})
    labels = [lab for _, lab in sorted({_order(r) for r in rows})]
    seeds = sorted({r["seed"] for r in rows})
    by = {(r["task"], _label(r), r["seed"]): r["return_mean"] for r in rows}
    lines = ["| Task | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    csv: list[list[Any]] = [["task", "planner", "seed", "return_mean"]]
    for r in rows:
        csv.append([r["task"], _label(r), r["seed"], r["return_mean"]])
    for t in tasks:
        cells = []
        for lab in labels:
            vals = [by[(t, lab, s)] for s in seeds if (t, lab, s) in by]
            ci = bootstrap_ci(vals, reps=reps) if vals else None
            cells.append("—" if ci is None else ci.format(4, with_n=True))
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    # Domain mean per seed (tasks complete for that seed only), then % improvement over FB per seed.
    dom: dict[str, dict[int, float]] = {}
    for lab in labels:
        for s in seeds:
            vals = [by.get((t, lab, s)) for t in tasks]
            if all(v is not None for v in vals):
                dom.setdefault(lab, {})[s] = float(np.mean(vals))
    mean_cells, imp_cells = [], []
    fb = dom.get("fb", {})
    for lab in labels:
        d = dom.get(lab, {})
        ci = bootstrap_ci(list(d.values()), reps=reps) if d else None
        mean_cells.append("—" if ci is None else ci.format(4, with_n=True))
        common = [s for s in d if s in fb and fb[s] != 0]
        if lab == "fb" or not common:
            imp_cells.append("—")
        else:
            imp = [100.0 * (d[s] - fb[s]) / abs(fb[s]) for s in common]
            c = bootstrap_ci(imp, reps=reps)
            if c.has_interval:
                imp_cells.append(f"{c.point:+.1f} % [{c.lo:+.1f}, {c.hi:+.1f}] (n = {c.n})")
            else:  # too few seeds, or all equal: the values (or the point), never a zero-width interval
                shown = ", ".join(f"{v:+.1f}" for v in c.values) if c.values else f"{c.point:+.1f}"
                imp_cells.append(f"{shown} % (n = {c.n}; {'all equal' if c.method == 'equal' else 'no interval'})")
    lines.append("| **domain mean** | " + " | ".join(mean_cells) + " |")
    lines.append("| **% over FB** | " + " | ".join(imp_cells) + " |")
    return lines, csv


def write_report(out: Path) -> Path:
    rows = load_study_rows(out)
    preset = json.loads((out / "preset.json").read_text()) if (out / "preset.json").is_file() else {}
    table, csv = study_tables(rows)
    seeds = sorted({r["seed"] for r in rows})
    lat: dict[str, list[float]] = {}
    for r in rows:
        if r.get("latency", {}).get("planning_steps"):
            lat.setdefault(_label(r), []).append(r["latency"]["cpu_mean_s"] / max(1, r["latency"].get("episodes_per_step", 1)))
    lines = [f"# Planning study {preset.get('name', out.name)}", "",
             f"* {preset.get('note', '')}",
             f"* seeds: {', '.join(map(str, seeds))}; each cell: mean over seeds of the mean return over "
             f"{rows[0]['episodes']} episodes (env seeds {rows[0]['env_seeds'][0]}..{rows[0]['env_seeds'][1]}, the same "
             "for every planner), 95 % BCa bootstrap interval over the n seeds (with fewer than 3 seeds, the values "
             "and no interval)",
             "* % over FB: per seed, 100 × (domain mean − FB's domain mean) / |FB's|, then mean and interval over seeds",
             "", *table, "",
             "CPU time per planning call and episode (mean over rows; this machine, one thread):", "",
             *[f"* {k}: {1e3 * float(np.mean(v)):.0f} ms" for k, v in sorted(lat.items())], "",
             "The paper's Table 17 / Table 9 numbers (GPU, 100 episodes, 256 x 128) are in docs/planning_study.md."]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    with open(out / "report.csv", "w", newline="") as f:
        csvmod.writer(f).writerows(csv)
    return out / "report.md"


# ------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("domain", help=f"one of {', '.join(STUDY_DOMAINS)}")
    parser.add_argument("--preset", default="cpu", help="paper, cpu or tiny (default cpu)")
    parser.add_argument("--seeds", type=seed_list, default=None, metavar="N|a,b|a-b",
                        help="N: seeds 0..N-1; or the seeds themselves, e.g. 3,4 or 0-2 or 0-2,7 (default: the "
                             "preset's)")
    parser.add_argument("--out", type=out_dir, default=None, help="study folder (default runs/gpi-<domain>-<preset>)")
    parser.add_argument("--cache", type=out_dir, default=None, help="data cache (default $TDFLOW_CACHE or runs/cache)")
    parser.add_argument("--data", default=None, help="use this dataset folder instead of collecting one")
    parser.add_argument("--planners", default=None,
                        help=f"comma list of planners to run (default all: {','.join(PLANNERS)})")
    parser.add_argument("--jobs", type=positive_int, default=1,
                        help="rows (models, then planner rows) run in parallel with --executor local (default 1)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads per job (default 1)")
    parser.add_argument("--report-only", action="store_true", help="only write report.md/report.csv from the rows")
    add_set_argument(parser, "override one GHM training, network or method setting of the preset's GHMs, e.g. --set "
                             "lr=1e-4 (repeatable; values are JSON where they parse; checked as tdflow.train checks "
                             "them): it goes to every gamma 0.99 GHM and to the switching GHM (gamma 0.95) too, "
                             "except a field the switching GHM's own preset settings name (its steps at cpu and "
                             "tiny); a changed setting refuses the models and rows already in --out")
    parser.add_argument("--fb-set", dest="fb_settings", action="append", default=[], metavar="FIELD=VALUE",
                        help="override one FBConfig field of every seed's FB, e.g. --fb-set batch_size=512 "
                             "(repeatable; a tuple field as a comma list); a changed setting refuses the FB, GHMs "
                             "and rows already in --out")
    add_executor_arguments(parser)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    p = preset_from(args)
    out = Path(args.out) if args.out else Path("runs") / f"gpi-{args.domain}-{args.preset}"
    if not args.report_only:
        if args.data is not None and not Path(args.data).is_dir():
            raise TdflowError(f"--data {args.data}: folder does not exist")
        cache = Path(args.cache) if args.cache else default_cache()
        n = run_study(p, out, cache, args.seeds, args.jobs, Path(args.data) if args.data else None, args.threads,
                      progress=sys.stderr.isatty(), executor=executor_from(args, args.jobs))
        print(f"[study] {n} rows computed")
    print(f"[report] {write_report(out)}")
    return 0
