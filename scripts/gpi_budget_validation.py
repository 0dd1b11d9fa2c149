"""Validation sweep of GPI planner settings on env seeds 5000.. (never the reporting seeds 1000..).

Usage: python scripts/gpi_budget_validation.py OUT_DIR [SEEDS e.g. 0,1] [MAZE_DATA_DIR]; needs the models of
`tdflow gpi-study maze --preset cpu` in runs/gpi-maze-cpu/models. One JSON per (task, config, seed); reruns skip them.
"""
import json, sys, time
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
import tdflow
from tdflow.data import load
from tdflow.fb import load_fb
from tdflow.planning.cli import infer_task
from tdflow.planning.gpi import GPIPlanner, gpi_preset
from tdflow.planning.baselines import FBZeroShot
from tdflow.experiments.planning_study import get_study_preset
from tdflow.policies.evaluate import evaluate_return
p = get_study_preset("maze", "cpu")
run = Path("runs/gpi-maze-cpu/models"); data_dir = Path(sys.argv[3]) if len(sys.argv) > 3 else Path("runs/cache/data/maze-rnd-200000-s0-cpu")
out = Path(sys.argv[1]); out.mkdir(parents=True, exist_ok=True)
CONFIGS = {"K24M16r10": dict(num_candidates=24, num_samples=16, replan_every=10),
           "K24M16r4": dict(num_candidates=24, num_samples=16, replan_every=4),
           "K8M64r10": dict(num_candidates=8, num_samples=64, replan_every=10)
}
EP, SEED0 = 2, 5000
for seed in map(int, sys.argv[2].split(",")) if len(sys.argv) > 2 else (0,):
    fb = load_fb(run / f"fb_s{seed}.safetensors", domain="maze")
    ghm = tdflow.load(run / f"ghm_td2-cfm_g0.99_s{seed}.pt")
    for task in p.tasks:
        w_r, pool, n_r = infer_task(fb, data_dir, task, gpi_preset("cpu").reward_samples, seed)
        for name in ["fb", *CONFIGS]:
            f = out / f"{task}__{name}__s{seed}.json"
            if f.is_file():
                continue
            if name == "fb":
                planner = FBZeroShot(fb, task, w_r)
            else:
                cfg = gpi_preset("cpu", candidates="train", **CONFIGS[name])
                planner = GPIPlanner(ghm, fb, task, w_r, cfg, seed, pool)
            planner.reset()
            t0 = time.process_time()
            ret = evaluate_return(planner, task, EP, seed=SEED0, progress=False)
            ch = planner.choice_summary()
            f.write_text(json.dumps({"task": task, "config": name, "seed": seed, "returns": list(map(float, ret)),
                                     "cpu_s": time.process_time() - t0, "choices": ch}))
            print(task, name, seed, np.mean(ret), "%.0f s" % (time.process_time() - t0), flush=True)
