"""``tdflow demo`` (``make demo``): the main job, as a sequence of small steps.

For now: collect a small reward-free maze dataset with the RND explorer (``cpu`` preset) into
``demo/data`` (reused if it is already there with the same settings), write its coverage figure
``demo/coverage.png`` and a short ``demo/report.md``. Later issues append training and evaluation
steps to :data:`STEPS`; each step reads and extends the shared :class:`DemoState`.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch

DEFAULT_STEPS = 30_000  # about a minute on an idle core; coverage is then mostly the start room and one more


@dataclass
class DemoState:
    """What the steps share: settings, and results each step adds under ``results[step name]``."""

    out: Path
    steps: int
    seed: int
    fresh: bool
    results: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


def step_data(st: DemoState) -> None:
    """Collect ``st.steps`` maze steps with RND (cpu preset) into ``out/data``, or reuse them."""
    from tdflow.data.collect import CollectConfig, collect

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
    if data.exists() and st.fresh:
        import shutil

        shutil.rmtree(data)
    result = collect(CollectConfig("maze", "rnd", st.steps, data, seed=st.seed, preset="cpu"))
    print(f"[data] {result.num_episodes} episodes in {result.wall_s:.0f} s: {result.steps_per_s:.0f} env "
          f"steps/s overall, simulator alone {result.sim_steps_per_s:.0f} steps/s")
    st.results["data"] = {**result.metadata, "reused": False}


def raise_if_foreign(data: Path) -> None:
    """Refuse to overwrite a ``demo/data`` made with other settings unless ``--fresh`` is given."""
    from tdflow.errors import TdflowError

    if data.exists() and any(data.rglob("episode_*.npz")):
        raise TdflowError(f"{data}: holds episodes from other settings or an unfinished run; pass --fresh to replace them")


def step_coverage(st: DemoState) -> None:
    """Per-room visited fractions and ``out/coverage.png``."""
    from tdflow.data.coverage import dataset_coverage, format_fractions

    fractions, fig = dataset_coverage(st.out / "data", st.out / "coverage.png")
    print(f"[coverage] {format_fractions(fractions)} -> {fig}")
    st.results["coverage"] = {"rooms": fractions, "figure": str(fig)}


def step_report(st: DemoState) -> None:
    """Write ``out/report.md`` from what the previous steps recorded."""
    d, cov = st.results["data"], st.results["coverage"]["rooms"]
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
        "## Step timings", "",
        *[f"* {name}: {sec:.1f} s" for name, sec in st.timings.items()], "",
    ]
    (st.out / "report.md").write_text("\n".join(lines))
    print(f"[report] {st.out / 'report.md'}")


STEPS: list[tuple[str, Callable[[DemoState], None]]] = [
    ("data", step_data),
    ("coverage", step_coverage),
    ("report", step_report),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo", help="output folder (default demo/)")
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                        help=f"maze steps to collect (default {DEFAULT_STEPS})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fresh", action="store_true", help="recollect even if demo/data exists")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    st = DemoState(Path(args.out), args.steps, args.seed, args.fresh)
    st.out.mkdir(parents=True, exist_ok=True)
    for name, fn in STEPS:
        start = time.perf_counter()
        fn(st)
        st.timings[name] = time.perf_counter() - start
    return 0
