"""Does a better-trained policy-conditioned GHM fix GHM-GPI on the maze? (validation seeds only)

Usage: python scripts/gpi_ghm_validation.py OUT_DIR MAZE_DATA_DIR [--steps 24000] [--ghms 6k,long] [--crn]
Trains (once, cached in OUT_DIR/models) a TD²-CFM GHM of the seed-0 FB of `tdflow gpi-study maze --preset cpu`
(runs/gpi-maze-cpu/models) with the study's recipe but STEPS gradient steps (default 24k; the study: 6k) in
bf16 + torch.compile, then runs the study's GPI planner setting (24 candidates x 16 samples, Train candidates,
re-plan every 10 steps) with the study's GHM ("6k") and the new one on every maze task: 2 episodes at env
seeds 5000-5001 (never the reporting seeds 1000..). One JSON per (task, planner, GHM) in OUT_DIR; reruns skip
finished ones; files named like those of scripts/gpi_budget_validation.py are shared with it. --crn also runs
the GHMs with GPIConfig.common_noise (the same GHM noise for all candidates of a state); --ghms 6k skips the
long GHM.
"""
import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

torch.set_num_threads(1)
import tdflow  # noqa: E402
from tdflow.data import load  # noqa: E402
from tdflow.fb import load_fb  # noqa: E402
from tdflow.planning.baselines import FBZeroShot  # noqa: E402
from tdflow.planning.cli import infer_task  # noqa: E402
from tdflow.planning.gpi import GPIPlanner, gpi_preset  # noqa: E402
from tdflow.experiments.planning_study import ensure_ghm, get_study_preset  # noqa: E402
from tdflow.policies.evaluate import evaluate_return  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("out", type=Path)
ap.add_argument("data", type=Path)
ap.add_argument("--steps", type=int, default=24_000)
ap.add_argument("--ghms", default="6k,long")
ap.add_argument("--crn", action="store_true")
args = ap.parse_args()
out, data_dir, steps = args.out, args.data, args.steps
seed, EP, SEED0 = 0, 2, 5000
study = get_study_preset("maze", "cpu")
models = Path("runs/gpi-maze-cpu/models")
fb_path = models / f"fb_s{seed}.safetensors"
fb = load_fb(fb_path, domain="maze")
long_preset = dataclasses.replace(study, ghm_overrides=(*study.ghm_overrides, ("steps", steps), ("amp", "bf16"),
                                                         ("compile", True)))
(out / "models").mkdir(parents=True, exist_ok=True)
data = load(data_dir, domain="maze").transitions()
ghms = {"6k": tdflow.load(models / f"ghm_td2-cfm_g0.99_s{seed}.pt")}
if "long" in args.ghms.split(","):
    ghms[f"{steps // 1000}k"] = ensure_ghm(long_preset, data, fb, fb_path, "td2-cfm", 0.99, (), seed,
                                           out / "models" / f"{steps // 1000}k", progress=False)
base = gpi_preset("cpu", candidates="train", num_candidates=24, num_samples=16, replan_every=10)
runs = [("fb", None, base), *((n, g, base) for n, g in ghms.items())]
if args.crn:
    runs += [(f"{n}+crn", g, base.replace(common_noise=True)) for n, g in ghms.items()]
for task in study.tasks:
    w_r, pool, _ = infer_task(fb, data_dir, task, base.reward_samples, seed)
    for name, ghm, cfg in runs:
        # "K24M16r10" with the study's GHM is the name scripts/gpi_budget_validation.py gave these rows.
        f = out / (f"{task}__fb__s{seed}.json" if ghm is None else
                   f"{task}__K24M16r10__s{seed}.json" if name == "6k" else f"{task}__K24M16r10@{name}__s{seed}.json")
        if f.is_file():
            continue
        planner = FBZeroShot(fb, task, w_r) if ghm is None else GPIPlanner(ghm, fb, task, w_r, cfg, seed, pool)
        planner.reset()
        t0 = time.process_time()
        ret = evaluate_return(planner, task, EP, seed=SEED0, progress=False)
        ch = planner.choice_summary()
        f.write_text(json.dumps({"task": task, "config": "fb" if ghm is None else f"K24M16r10@{name}", "seed": seed,
                                 "returns": list(map(float, ret)), "cpu_s": time.process_time() - t0,
                                 "choices": ch}))
        print(task, name, seed, np.mean(ret), "%.0f s" % (time.process_time() - t0), flush=True)
