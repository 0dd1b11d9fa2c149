"""``tdflow demo`` (``make demo``): the main job, end to end on maze loop, as a sequence of small steps.

1. ``data``: collect a small reward-free maze dataset with the RND explorer (``cpu`` preset) into
   ``demo/data`` (reused if it is already there with the same settings);
2. ``coverage``: its per-room coverage and ``demo/coverage.png``;
3. ``policy``: the TD3(+BC) evaluation policy of maze-loop (cached in ``demo/cache/policies``), with
   its return against a random policy;
4. ``ground_truth``: the Monte-Carlo ground truth of that policy's successor measure (cached);
5. ``ghms``: TD²-CFM and TD-CFM trained and evaluated in parallel by the experiment runner
   (``demo/run/rows``; restartable, finished rows are skipped);
6. ``report``: ``demo/report.md`` with the metrics table next to the paper's loop row and the
   samples-vs-truth figure ``demo/samples.png``.

Every step prints its wall time; the settings are the experiment preset ``demo/cpu``
(``tdflow.experiments.presets``); ``--preset tiny`` runs the same steps in seconds (tests).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from tdflow.cliargs import nonneg_int, out_dir, positive_int
from tdflow.data.collect import CollectConfig, collect
from tdflow.data.coverage import dataset_coverage, format_fractions
from tdflow.errors import TdflowError
from tdflow.experiments.figures import samples_figure
from tdflow.experiments.presets import get_preset
from tdflow.experiments.report import cells, load_rows, protocol_lines, results_table
from tdflow.experiments.runner import run_experiment
from tdflow.experiments.tables import ratio_lines
from tdflow.policies import load_policy
from tdflow.runs.cache import ensure_ground_truth, ensure_policy
from tdflow.training.precision import flush_denormals

# 150k maze steps: ~4 min on an idle core. Measured on one RND run (seed 0): at 30k steps the bottom-right
# room is 1% covered and TD3 cannot learn loops; at 150k every room is >= 94% covered (200k: >= 95%).
DEFAULT_STEPS = 150_000


@dataclass
class DemoState:
    """What the steps share: settings, and results each step adds under ``results[step name]``."""

    out: Path
    steps: int
    seed: int
    fresh: bool
    preset: str = "cpu"
    jobs: int = 2
    results: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


def step_data(st: DemoState) -> None:
    """Collect ``st.steps`` maze steps with RND (cpu preset) into ``out/data``, or reuse them."""
    data = st.out / "data"
    meta_path = data / "metadata.json"
    if not st.fresh and meta_path.exists():
        meta = json.loads(meta_path.read_text())
        if (meta.get("domain"), meta.get("algo"), meta.get("steps"), meta.get("seed")) == \
                ("maze", "rnd", st.steps, st.seed):
            print(f"[data] reusing {data} ({meta['num_episodes']} episodes, {meta['steps']} steps)")
            st.results["data"] = {**meta, "reused": True}
            return
        raise_if_foreign(data)
    if st.fresh:
        for sub in ("data", "cache", "run"):  # everything downstream of the data is stale too
            if (st.out / sub).exists():
                shutil.rmtree(st.out / sub)
    result = collect(CollectConfig("maze", "rnd", st.steps, data, seed=st.seed, preset="cpu"))
    print(f"[data] {result.num_episodes} episodes in {result.wall_s:.0f} s: {result.steps_per_s:.0f} env "
          f"steps/s overall, simulator alone {result.sim_steps_per_s:.0f} steps/s")
    st.results["data"] = {**result.metadata, "reused": False}


def raise_if_foreign(data: Path) -> None:
    """Refuse to overwrite a ``demo/data`` made with other settings unless ``--fresh`` is given."""
    if data.exists() and any(data.rglob("episode_*.npz")):
        raise TdflowError(f"{data}: holds episodes from other settings or an unfinished run; pass --fresh to replace them")


def step_coverage(st: DemoState) -> None:
    """Per-room visited fractions and ``out/coverage.png``."""
    fractions, fig = dataset_coverage(st.out / "data", st.out / "coverage.png")
    print(f"[coverage] {format_fractions(fractions)} -> {fig}")
    st.results["coverage"] = {"rooms": fractions, "figure": str(fig)}


def _preset(st: DemoState):  # noqa: ANN202 - ExperimentPreset, imported lazily

    return get_preset("demo", st.preset)


TASK = "maze-loop"


def step_policy(st: DemoState) -> None:
    """Train (or reuse) the TD3 policy of maze-loop on ``out/data``; print its return vs random."""
    p = _preset(st)
    path, pid, info = ensure_policy(TASK, p.policy, st.out / "data", st.out / "cache", episodes=10)
    print(f"[policy] {path.name}: return {info['return_mean']:.1f} ± {info['return_std']:.1f} over "
          f"{info['episodes']} episodes (random policy {info['random_return_mean']:.1f} ± {info['random_return_std']:.1f})")
    st.results["policy"] = {**info, "path": str(path), "policy_id": pid}


def step_ground_truth(st: DemoState) -> None:
    """Monte-Carlo ground truth of the policy's successor measure at gamma 0.99 (cached)."""
    p, pol = _preset(st), st.results["policy"]
    stem = ensure_ground_truth(TASK, load_policy(pol["path"], task=TASK), pol["policy_id"], p.variants[0].gamma,
                               p.eval, st.out / "cache")
    print(f"[ground truth] {p.eval.num_starts} starts x {p.eval.num_samples} samples, {p.eval.horizon} steps: {stem.name}")
    st.results["ground_truth"] = str(stem)


def step_ghms(st: DemoState) -> None:
    """Train and evaluate TD²-CFM and TD-CFM (one process each) through the experiment runner."""
    p = _preset(st)
    run_experiment(p, st.out / "run", st.out / "cache", jobs=st.jobs, data_paths={"maze": st.out / "data"})
    st.results["rows"] = load_rows(st.out / "run")


def step_report(st: DemoState) -> None:
    """Write ``out/report.md`` and ``out/samples.png`` from what the previous steps recorded."""
    d, cov, pol = st.results["data"], st.results["coverage"]["rooms"], st.results["policy"]
    rows = st.results["rows"]
    recs = cells(rows)
    fig = samples_figure(rows, st.out / "samples.png")
    lines = [
        "# tdflow demo report", "",
        "## Offline data (maze, reward-free RND explorer, `cpu` preset)", "",
        f"* dataset: `{st.out / 'data'}` ({d['num_episodes']} episodes, {d['steps']} transitions, seed "
        f"{d['seed']}){' (reused)' if d.get('reused') else ''}",
        f"* collection: {d['wall_s']} s, {d['steps_per_s']} env steps/s overall; simulator alone "
        f"{d['sim_steps_per_s']} steps/s",
        f"* versions: {', '.join(f'{k} {v}' for k, v in d['versions'].items())}", "",
        "Visited fraction of the free 0.02 m cells per room:", "",
        "| room | fraction |", "|---|---|",
        *[f"| {room} | {frac:.3f} |" for room, frac in cov.items()], "",
        "![coverage](coverage.png)", "",
        "## Evaluation policy (offline TD3+BC on the data above, maze-loop reward)", "",
        f"* return over {pol['episodes']} simulator episodes: {pol['return_mean']:.1f} ± {pol['return_std']:.1f}; "
        f"uniform random policy: {pol['random_return_mean']:.1f} ± {pol['random_return_std']:.1f}",
        f"* {pol['steps']} TD3 steps ({pol['preset']} preset), trained in {pol['train_s']:.0f} s", "",
        "## GHMs of that policy's successor measure (γ = 0.99)", "", *protocol_lines(rows), "",
        *results_table(recs, "demo", rows[0]["variant"], per_task=True), "",
        *ratio_lines(recs, "demo", rows[0]["variant"]), "",
        "The paper's columns are its Table 11 loop row (3M steps at batch 1024 on a GPU); the demo trains for "
        f"{rows[0]['ghm_meta'].get('step')} steps, so it shows the pipeline and the ordering of the methods, "
        "not the paper's accuracy.", "",
    ]
    if fig is not None:
        lines += ["Samples of each GHM (blue) against the ground-truth occupancy (grey) for one start state "
                  "(red star); the left panel is the ground truth alone:", "", "![samples](samples.png)", ""]
    lines += ["## Step timings (wall clock)", "", *[f"* {name}: {sec:.1f} s" for name, sec in st.timings.items()],
              *[f"* {r['method']}: train {r['timings']['train_s']:.0f} s, evaluate {r['timings']['eval_s']:.0f} s"
                for r in rows], ""]
    (st.out / "report.md").write_text("\n".join(lines))
    print(f"[report] {st.out / 'report.md'}" + (f", {fig}" if fig else ""))


STEPS: list[tuple[str, Callable[[DemoState], None]]] = [
    ("data", step_data),
    ("coverage", step_coverage),
    ("policy", step_policy),
    ("ground_truth", step_ground_truth),
    ("ghms", step_ghms),
    ("report", step_report),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=out_dir, default="demo", help="output folder (default demo/)")
    parser.add_argument("--steps", type=positive_int, default=DEFAULT_STEPS,
                        help=f"maze steps to collect (default {DEFAULT_STEPS})")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="seed of the data, policy and GHMs (default 0)")
    parser.add_argument("--fresh", action="store_true", help="recollect even if demo/data exists (and retrain)")
    parser.add_argument("--preset", default="cpu", choices=("cpu", "tiny"),
                        help="cpu (default, <= 15 min on 2 cores) or tiny (seconds; tests)")
    parser.add_argument("--jobs", type=positive_int, default=2, help="GHMs trained in parallel (default 2)")


@flush_denormals()
def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    st = DemoState(Path(args.out), args.steps, args.seed, args.fresh, args.preset, args.jobs)
    st.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for name, fn in STEPS:
        if name == "report":
            st.timings["total before report"] = time.perf_counter() - t0
        start = time.perf_counter()
        fn(st)
        st.timings[name] = time.perf_counter() - start
        print(f"[time] {name}: {st.timings[name]:.1f} s (total {time.perf_counter() - t0:.1f} s)", flush=True)
    print(f"[time] demo total: {time.perf_counter() - t0:.1f} s")
    return 0
