"""``tdflow bench accuracy``: a GHM's accuracy against the CPU time its training took.

One GHM per seed is trained on a task of an experiment preset (default: maze loop at the ``quality/cpu``
scale, TD²-CFM) and evaluated at milestones during training: EMD (W1), MSE(V), V̂ against V and the
effective discount (``tdflow.eval.effective_discount``), each next to the *training* CPU-seconds spent
so far (``time.process_time`` of the training steps alone; evaluation is not counted). One JSON per
(recipe, seed) is written, and ``--plot`` draws EMD and MSE(V) against CPU-seconds, log-log, with the
power law fitted to each recipe's later milestones and the CPU time at which it would reach the paper's
numbers.

**Validation starts.** By default the ground truth uses ``--gt-seed 1``: other start states than the
protocol's (``gt_seed = 0``), so a recipe tuned with this bench is never tuned on the evaluation starts.
``--gt-seed 0`` is accepted only together with ``--protocol-starts``, for the final report of a recipe.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

import tdflow
from tdflow import envs
from tdflow.cliargs import parse_set
from tdflow.config import get_preset as ghm_preset
from tdflow.data import load
from tdflow.errors import TdflowError
from tdflow.eval import GroundTruth
from tdflow.eval.effective_discount import effective_discount
from tdflow.eval.emd import batched_emd
from tdflow.eval.ground_truth import rollout
from tdflow.eval.metrics import sample_model, value_metrics
from tdflow.experiments import runner
from tdflow.experiments.presets import get_preset
from tdflow.experiments.presets import get_preset as get_experiment_preset
from tdflow.methods import get_method
from tdflow.methods.mc_cfm import geometric_future_pairs
from tdflow.policies import load_policy
from tdflow.training.precision import flush_denormals
from tdflow.training.settings import check_settings
from tdflow.types import Transitions

# The paper's maze-loop TD²-CFM row (Table 11): what the scaling figure extrapolates to.
PAPER_TARGETS: dict[str, float] = {"emd": 0.020, "mse_v": 1.75}


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``FIELD=VALUE`` strings -> overrides (:func:`tdflow.cliargs.parse_set`: values are JSON where they parse,
    lists become tuples, else strings)."""
    return parse_set(items)


def milestones(spec: str, steps: int) -> list[int]:
    """Sorted evaluation steps: ``spec`` is a comma list of steps, or ``"log:K"`` for K log-spaced steps
    ending at ``steps``; ``steps`` itself is always included."""
    if spec.startswith("log:"):
        k = int(spec[4:])
        if k < 1:
            raise TdflowError(f"--evals log:K needs K >= 1, got {spec!r}")
        pts = {int(round(x)) for x in np.geomspace(max(1, steps / 2 ** (k - 1)), steps, k)}
    else:
        try:
            pts = {int(s) for s in spec.split(",") if s.strip()}
        except ValueError:
            raise TdflowError(f"--evals takes a comma list of steps or log:K, got {spec!r}") from None
    bad = [p for p in pts if not 0 < p <= steps]
    if bad:
        raise TdflowError(f"--evals: step {bad[0]} is outside 1..{steps}")
    return sorted(pts | {steps})


@dataclasses.dataclass
class MilestoneEvaluator:
    """Evaluates the trainer's sampling networks at the given steps (called after every step)."""

    gt: Any
    reward_fn: Any
    steps: list[int]
    num_samples: int
    seed: int
    out_path: Path | None
    record: dict[str, Any]
    progress: bool = True
    diagnose: tuple[int, ...] = ()
    """Also evaluate, at every milestone, the target network and the sampling networks with each of these
    numbers of ODE steps (the pessimism's candidate causes "which network" and "which sampler")."""
    train_cpu_s: float = 0.0
    _t_last: float | None = None

    def __call__(self, trainer: Any) -> None:
        now = time.process_time()
        # Training CPU time = time between callbacks, minus nothing else: evaluation happens inside the
        # callback, after `now`, and the clock restarts when the callback returns.
        if self._t_last is not None:
            self.train_cpu_s += now - self._t_last
        if trainer.step in self.steps:
            self.record["evals"].append(self.evaluate(trainer))
            if self.out_path is not None:
                write_json(self.out_path, self.record)
        self._t_last = time.process_time()

    def start(self) -> None:
        self._t_last = time.process_time()

    def metrics(self, trainer: Any, nets: Any, num_steps: int | None = None) -> dict[str, Any]:
        """W1, MSE(V), V̂, V and the effective discount of ``nets`` sampled with ``num_steps`` ODE steps."""
        meta = trainer.meta
        ghm = tdflow.GHM(trainer.method, nets, meta, meta["norm"]["mean"], meta["norm"]["std"], trainer.device)
        model: Any = ghm if num_steps is None else _WithSteps(ghm, num_steps)
        x = sample_model(model, self.gt, self.num_samples, torch.Generator(device=trainer.device).manual_seed(self.seed))
        nets.train()  # GHM() put them in eval mode; the networks have no mode-dependent layers, but be exact
        emd = batched_emd(self.gt.samples, x, "euclidean", progress=False)
        vm = value_metrics(x, self.gt, self.reward_fn)
        eff = effective_discount(x, self.gt)
        return {"emd": float(emd.mean()), "mse_v": float(vm["mse_v"]), "v_hat": float(vm["v_ghm_mean"]),
                "v": float(vm["v_mc_mean"]), "effective_horizon_ratio": eff.get("effective_horizon_ratio"),
                "effective_gamma": eff.get("effective_gamma")}

    def evaluate(self, trainer: Any) -> dict[str, Any]:
        t0 = time.perf_counter()
        row = {"step": trainer.step, "train_cpu_s": self.train_cpu_s, **self.metrics(trainer, trainer.sampling_nets)}
        if self.diagnose:
            row["target"] = self.metrics(trainer, trainer.target)
            for k in self.diagnose:
                row[f"ode{k}"] = self.metrics(trainer, trainer.sampling_nets, k)
        row["eval_s"] = time.perf_counter() - t0
        if self.progress:
            ratio = row["effective_horizon_ratio"]
            print(f"[accuracy] step {row['step']}: {row['train_cpu_s']:.0f} CPU-s, W1 {row['emd']:.4f}, "
                  f"MSE(V) {row['mse_v']:.1f}, V̂ {row['v_hat']:.1f} / V {row['v']:.1f}, h_eff/h "
                  f"{'—' if ratio is None else f'{ratio:.3f}'}", flush=True)
        return row


def on_policy_episodes(task: str, policy: Any, num_episodes: int, horizon: int, seed: int = 1000) -> np.ndarray:
    """``(E, horizon + 1, d)`` GHM states of ``num_episodes`` episodes of ``policy`` from fresh start states
    (``seed`` differs from the ground truths' 0 and 1), rolled out 128 at a time (one simulator each)."""
    if envs.domain_of(task) == "quadruped":
        raise TdflowError("on-policy data need GHM states that are observations (not the quadruped's)")
    chunk = 128
    return np.concatenate([rollout(task, policy, min(chunk, num_episodes - i), horizon, seed=seed + i,
                                   progress=False)["trajectory"] for i in range(0, num_episodes, chunk)])


def with_on_policy_data(data: Any, task: str, policy: Any, num_starts: int, steps: int | None = None,
                        seed: int = 1000) -> Any:
    """``data`` plus the evaluated policy's own transitions: ``num_starts`` episodes from fresh start states,
    the first ``steps`` of each (default: whole episodes). The *data-coverage* diagnostic: with them, the
    conditioning ``(s, pi(s))`` the bootstrap queries is in the training data along the policy's path
    (short episodes: where start states lie)."""
    traj = on_policy_episodes(task, policy, num_starts, steps or envs.make(task).spec.episode_len, seed)
    obs = traj[:, :-1].reshape(-1, traj.shape[-1])
    action = np.asarray(policy(obs), dtype=np.float32)
    nxt = traj[:, 1:].reshape(-1, traj.shape[-1])
    return Transitions(torch.cat([data.obs, torch.as_tensor(obs)]), torch.cat([data.action, torch.as_tensor(action)]),
                       torch.cat([data.next_obs, torch.as_tensor(nxt)]))


def monte_carlo_data(task: str, policy: Any, gamma: float, num_episodes: int, conditions: int = 100,
                     seed: int = 1000) -> Any:
    """MC-CFM's training pairs ``(s, pi(s), X)`` with ``X ~ m^pi(.|s, pi(s))``: the *oracle* diagnostic.

    ``num_episodes`` on-policy episodes from fresh start states (``seed`` differs from the ground truths' 0
    and 1); the first ``conditions`` states of each serve as conditions, so most of them lie where start
    states do (on the way to the policy's path, not only on it). Each episode runs ``conditions + 5/(1-gamma)``
    steps (at most the episode length), so a geometric future is cut by the end with probability at most
    ``gamma^(5/(1-gamma))`` (0.7 % at gamma 0.99), and is then re-drawn within the episode."""
    spec = envs.task_spec(task)
    horizon = min(spec.episode_len, conditions + math.ceil(5.0 / (1.0 - gamma)))
    if conditions < 1 or conditions >= horizon:
        raise TdflowError(f"conditions per episode must be in [1, {horizon}), got {conditions}")
    traj = on_policy_episodes(task, policy, num_episodes, horizon, seed)
    actions = np.asarray(policy(traj[:, :-1].reshape(-1, traj.shape[-1])), dtype=np.float32)
    obs, act, fut = geometric_future_pairs(traj, actions.reshape(num_episodes, horizon, -1), gamma,
                                           np.random.default_rng(seed))
    keep = (np.arange(len(obs)) % horizon) < conditions  # rows are episode-major, then k
    return Transitions(torch.as_tensor(obs[keep]), torch.as_tensor(act[keep]), torch.as_tensor(fut[keep]))


class _WithSteps:
    """A GHM whose ``sample`` integrates with a given number of ODE steps (for the sampler diagnostic)."""

    def __init__(self, ghm: Any, num_steps: int):
        self.ghm, self.num_steps, self.device = ghm, num_steps, ghm.device

    def sample(self, *args: Any, **kwargs: Any) -> Any:
        return self.ghm.sample(*args, num_steps=self.num_steps, **kwargs)


def write_json(path: Path, obj: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    tmp.replace(path)


@flush_denormals()
def run_recipe(name: str, seed: int, overrides: dict[str, Any], experiment: str = "quality", scale: str = "cpu",
               task: str = "maze-loop", method: str = "td2-cfm", evals: str = "log:5", gt_seed: int = 1,
               num_starts: int = 32, num_samples: int = 1024, cache: Path = Path("runs/cache"),
               data: Path | None = None, out_dir: Path = Path("runs/accuracy"), progress: bool = True,
               threads: int = 1, diagnose: tuple[int, ...] = (), on_policy_starts: int = 0,
               mc_conditions: int = 100, on_policy_steps: int | None = None) -> dict[str, Any]:
    """Train one GHM of ``task``'s policy with the preset's GHM settings plus ``overrides`` and evaluate it
    at the milestones; returns (and writes to ``out_dir/<name>__s<seed>.json``) the record."""
    torch.set_num_threads(threads)
    preset = get_preset(experiment, scale)
    variant = preset.variants[0]
    preset = dataclasses.replace(preset, eval=dataclasses.replace(preset.eval, num_starts=num_starts,
                                                                  num_samples=num_samples, gt_seed=gt_seed))
    key = runner.RowKey(preset.experiment, preset.scale, task, method, seed, variant.name)
    prepared, _ = runner.prepare([(key, variant)], preset, Path(cache), {envs.domain_of(task): data} if data else None)
    prep = prepared[(task, variant.gamma)]
    spec = envs.task_spec(task)
    policy = load_policy(prep.policy_path, task=task, obs_dim=spec.obs_dim, action_dim=spec.action_dim)
    gt = GroundTruth.load(prep.gt_path)
    transitions = load(prep.data_path, task=task).transitions()
    futures = get_method(method).trains_on_futures
    if futures:  # the oracle: regress on Monte-Carlo futures instead of a TD target
        transitions = monte_carlo_data(task, policy, variant.gamma, on_policy_starts or 1024, mc_conditions)
    elif on_policy_starts > 0:
        transitions = with_on_policy_data(transitions, task, policy, on_policy_starts, on_policy_steps)
    ov = {**preset.row_overrides(method, variant), **overrides}
    steps = int(ov.get("steps", ghm_preset(preset.ghm_preset).steps))
    record: dict[str, Any] = {
        "name": name, "seed": seed, "task": task, "method": method, "experiment": preset.name, "gamma": variant.gamma,
        "overrides": {k: v for k, v in overrides.items()}, "ghm_overrides": ov, "gt_seed": gt_seed,
        "num_starts": num_starts, "num_samples": num_samples, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": threads, "on_policy_starts": on_policy_starts, "on_policy_steps": on_policy_steps,
        "num_transitions": len(transitions.obs),
        **({"mc_conditions": mc_conditions} if futures else {}),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "evals": [],
    }
    out = Path(out_dir) / f"{name}__s{seed}.json"
    ev = MilestoneEvaluator(gt, envs.reward_fn(task), milestones(evals, steps), num_samples, seed, out, record,
                            progress, diagnose)
    t0 = time.perf_counter()
    ev.start()
    ghm = tdflow.train(transitions, runner.ObsPolicy(policy, spec.obs_dim), method=method, gamma=variant.gamma,
                       seed=seed, device="cpu", preset=preset.ghm_preset, progress=progress, callback=ev, **ov)
    record.update(wall_s=time.perf_counter() - t0, ema=ghm.meta["ema"], amp=ghm.meta.get("amp_resolved"),
                  finished=time.strftime("%Y-%m-%dT%H:%M:%S"))
    write_json(out, record)
    return record


# ---------------------------------------------------------------------------------------------- analysis
def power_law(cpu_s: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares fit ``log y = log a + b log x``; returns ``(a, b)`` (``b < 0`` when ``y`` falls)."""
    if len(cpu_s) < 2:
        raise TdflowError("a power-law fit needs at least two milestones")
    b, log_a = np.polyfit(np.log(cpu_s), np.log(y), 1)
    return float(math.exp(log_a)), float(b)


def summarise(records: list[dict[str, Any]], fit_from: float = 0.25) -> dict[str, dict[str, Any]]:
    """Per recipe name: the seed-mean of each metric at each milestone step, and a power law in training
    CPU-seconds fitted over the milestones after ``fit_from`` of the run, with the CPU-seconds at which it
    would reach the paper's numbers (``PAPER_TARGETS``)."""
    by_name: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by_name.setdefault(r["name"], []).append(r)
    out: dict[str, dict[str, Any]] = {}
    for name, recs in by_name.items():
        steps = sorted(set.intersection(*[{e["step"] for e in r["evals"]} for r in recs]))
        if not steps:
            continue
        rows = []
        for s in steps:
            es = [next(e for e in r["evals"] if e["step"] == s) for r in recs]
            rows.append({k: float(np.mean([e[k] for e in es if e.get(k) is not None]))
                         if any(e.get(k) is not None for e in es) else None
                         for k in ("train_cpu_s", "emd", "mse_v", "v_hat", "v", "effective_horizon_ratio")}
                        | {"step": s, "seeds": len(es)})
        fits = {}
        last = max(steps)
        tail = [r for r in rows if r["step"] >= fit_from * last]
        for metric, target in PAPER_TARGETS.items():
            if len(tail) >= 2 and all(r[metric] is not None and r[metric] > 0 for r in tail):
                a, b = power_law(np.array([r["train_cpu_s"] for r in tail]), np.array([r[metric] for r in tail]))
                reach = (target / a) ** (1.0 / b) if b < 0 else math.inf
                fits[metric] = {"a": a, "exponent": b, "cpu_s_to_paper": reach}
        out[name] = {"rows": rows, "fits": fits, "seeds": len(recs)}
    return out


def plot(summary: dict[str, dict[str, Any]], path: Path) -> Path:
    """EMD and MSE(V) against training CPU-seconds, log-log, one line per recipe with its fitted law."""
    # start-up cost: matplotlib, only for the figure
    import matplotlib

    matplotlib.use("Agg")
    # start-up cost: matplotlib, only for the figure
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.4))
    for ax, metric, label in ((axes[0], "emd", "EMD (W1)"), (axes[1], "mse_v", "MSE(V)")):
        for name, s in summary.items():
            x = np.array([r["train_cpu_s"] for r in s["rows"]])
            y = np.array([r[metric] for r in s["rows"]])
            (line,) = ax.plot(x, y, "o-", label=name)
            fit = s["fits"].get(metric)
            if fit:
                xs = np.geomspace(x.min(), x.max() * 3, 50)
                reach = fit["cpu_s_to_paper"]
                where = f"{reach:.2g} CPU-s" if math.isfinite(reach) else "never"
                ax.plot(xs, fit["a"] * xs ** fit["exponent"], "--", color=line.get_color(), alpha=0.6,
                        label=f"  fit: exponent {fit['exponent']:.2f}, paper at {where}")
        ax.axhline(PAPER_TARGETS[metric], color="k", lw=0.8, ls=":", label=f"paper ({PAPER_TARGETS[metric]})")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("training CPU-seconds (one core)")
        ax.set_ylabel(label)
        # Outside the axes: with several recipes a legend inside covers the curves.
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
        ax.grid(alpha=0.3, which="both")
    fig.suptitle("maze loop, γ = 0.99: accuracy against training compute (seed means, validation starts)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def markdown(summary: dict[str, dict[str, Any]]) -> list[str]:
    lines = ["| recipe | seeds | step | train CPU-s | EMD (W1) | MSE(V) | V̂ / V | h_eff / h |", "|" + "---|" * 8]
    for name, s in summary.items():
        for r in s["rows"]:
            h = r["effective_horizon_ratio"]
            lines.append(f"| {name} | {r['seeds']} | {r['step']} | {r['train_cpu_s']:.0f} | {r['emd']:.4f} | "
                         f"{r['mse_v']:.1f} | {r['v_hat']:.1f} / {r['v']:.1f} | {'—' if h is None else f'{h:.3f}'} |")
    lines += ["", "| recipe | metric | exponent | CPU-s to the paper's number |", "|---|---|---|---|"]
    for name, s in summary.items():
        for metric, f in s["fits"].items():
            reach = f"{f['cpu_s_to_paper']:.3g}" if math.isfinite(f["cpu_s_to_paper"]) else "never"
            lines.append(f"| {name} | {metric} | {f['exponent']:.3f} | {reach} |")
    return lines


# ---------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--name", default=None, help="recipe name (the JSON's stem); default: from --set")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a GHM override on top of the preset's (repeatable), e.g. --set lr_schedule=cosine")
    parser.add_argument("--experiment", default="quality", help="experiment preset for data/policy/GHM (quality)")
    parser.add_argument("--preset", default="cpu", help="its scale (cpu)")
    parser.add_argument("--task", default="maze-loop")
    parser.add_argument("--method", default="td2-cfm")
    parser.add_argument("--seeds", default="0", help="comma list of seeds (default 0)")
    parser.add_argument("--evals", default="log:5", help="milestone steps: comma list, or log:K (default log:5)")
    parser.add_argument("--gt-seed", type=int, default=1, help="start-state seed of the ground truth (1: validation)")
    parser.add_argument("--protocol-starts", action="store_true", help="allow --gt-seed 0, the protocol's starts")
    parser.add_argument("--starts", type=int, default=32)
    parser.add_argument("--samples", type=int, default=1024)
    parser.add_argument("--cache", default="runs/cache")
    parser.add_argument("--data", default=None, help="dataset folder of the task's domain (default: the preset's)")
    parser.add_argument("--out", default="runs/accuracy", help="folder of the JSON records")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--on-policy", type=int, default=0, metavar="N",
                        help="add N episodes of the evaluated policy's own transitions to the data (a diagnostic); "
                             "with --method mc-cfm, the number of on-policy episodes it trains on (default 1024)")
    parser.add_argument("--on-policy-steps", type=int, default=None, metavar="K",
                        help="with --on-policy N: only the first K steps of each episode (default: whole episodes)")
    parser.add_argument("--mc-conditions", type=int, default=100, metavar="K",
                        help="with --method mc-cfm: the first K states of each episode are its conditions")
    parser.add_argument("--diagnose", default="", metavar="K,K",
                        help="also evaluate the target network and sampling with these ODE-step counts, e.g. 5,20,40")
    parser.add_argument("--plot", nargs="*", default=None, metavar="JSON",
                        help="no training: summarise these records (default: all in --out), write a figure and table")
    parser.add_argument("--figure", default=None, help="with --plot: the PNG (default <out>/accuracy.png)")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.plot is not None:
        files = [Path(p) for p in args.plot] or sorted(out.glob("*.json"))
        if not files:
            raise TdflowError(f"no accuracy records in {out}")
        records = [json.loads(f.read_text()) for f in files]
        summary = summarise(records)
        fig = plot(summary, Path(args.figure) if args.figure else out / "accuracy.png")
        text = "\n".join(markdown(summary))
        (fig.with_suffix(".md")).write_text(text + "\n")
        print(text)
        print(f"figure: {fig}")
        return 0
    if args.gt_seed == 0 and not args.protocol_starts:
        raise TdflowError("--gt-seed 0 are the protocol's evaluation starts; tune on others (default 1), or pass "
                          "--protocol-starts for a final report")
    overrides = parse_overrides(args.set)
    exp = get_experiment_preset(args.experiment, args.preset)
    # the settings tdflow.train will get, checked before the data, policy and ground truth are prepared
    check_settings(exp.ghm_preset, args.method, {**exp.row_overrides(args.method, exp.variants[0]), **overrides})
    name = args.name or ("default" if not overrides else ",".join(f"{k}={v}" for k, v in overrides.items()))
    try:
        seeds = [int(s) for s in str(args.seeds).split(",") if s.strip()]
    except ValueError:
        raise TdflowError(f"--seeds takes a comma list of integers, got {args.seeds!r}") from None
    try:
        diagnose = tuple(int(k) for k in str(args.diagnose).split(",") if k.strip())
    except ValueError:
        raise TdflowError(f"--diagnose takes a comma list of ODE-step counts, got {args.diagnose!r}") from None
    for seed in seeds:
        run_recipe(name, seed, overrides, args.experiment, args.preset, args.task, args.method, args.evals,
                   args.gt_seed, args.starts, args.samples, Path(args.cache), Path(args.data) if args.data else None,
                   out, threads=args.threads, diagnose=diagnose, on_policy_starts=args.on_policy,
                   mc_conditions=args.mc_conditions, on_policy_steps=args.on_policy_steps)
    return 0
