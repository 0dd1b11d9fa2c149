"""Experiment presets: every run behind every reported number is one of these frozen dataclasses.

An :class:`ExperimentPreset` fixes, for one experiment (``table1``, ``horizon``, ``ode-steps``,
``curved``, ``quality``, ``precision``, ``demo``, and ``ogbench`` / ``ogbench-large`` for OGBench's point
mazes) at one scale (``paper``, ``cpu``, ``cpu-long``, ``tiny``), how the
offline data is made (:class:`DataSpec`), which TD3 policy is evaluated (:class:`PolicySpec`), how each
GHM is trained (a GHM preset of ``tdflow.config.PRESETS`` plus overrides), the per-row variants
(:class:`Variant`: gamma and method overrides, e.g. the ODE steps or the probability path) and the
evaluation protocol (:class:`EvalSpec`). ``paper`` holds the paper's exact settings (Table 5, §5.3);
``cpu`` is the same algorithm scaled for 2 CPU cores, and says where it deviates (``note``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from tdflow.errors import TdflowError

# The 7 methods of Table 1 (mc-cfm is registered too, but is not in the paper's tables).
TABLE1_METHODS: tuple[str, ...] = ("td-dd", "td2-dd", "td-cfm", "td-cfm-c", "td2-cfm", "gan", "vae")

# The 19 single-policy tasks of Tables 1 and 11 (spec §5.1).
SINGLE_POLICY_TASKS: tuple[str, ...] = (
    "maze-loop", "maze-reach_bottom_left", "maze-reach_bottom_right", "maze-reach_top_left",
    "maze-reach_top_right",
    "walker-run", "walker-spin", "walker-stand", "walker-walk",
    "cheetah-flip", "cheetah-flip_backward", "cheetah-run", "cheetah-run_backward", "cheetah-walk",
    "cheetah-walk_backward",
    "quadruped-jump", "quadruped-run", "quadruped-stand", "quadruped-walk",
)

HORIZON_GAMMAS: tuple[float, ...] = (0.8, 0.9, 0.95, 0.98, 0.99)  # effective horizons 5..100 (Fig. 2)
ODE_STEPS: tuple[int, ...] = (2, 5, 10, 20)  # Table 10


@dataclass(frozen=True)
class DataSpec:
    """Reward-free offline data of one domain: ``tdflow collect DOMAIN --algo ALGO --steps STEPS``."""

    algo: str = "rnd"
    steps: int = 10_000_000
    preset: str = "urlb"  # the RND explorer's preset (tdflow.data)
    seed: int = 0


@dataclass(frozen=True)
class PolicySpec:
    """The frozen TD3(+BC) evaluation policy of a task (one per task, shared by every GHM seed)."""

    preset: str = "paper"  # tdflow.policies.PRESETS
    steps: int | None = None  # None: the preset's
    seed: int = 0


@dataclass(frozen=True)
class EvalSpec:
    """The metrics protocol (§5.3): starts, ground-truth and model samples per start, rollout length."""

    num_starts: int = 64
    num_samples: int = 2048
    horizon: int = 1000
    metrics: tuple[str, ...] = ("emd", "nll", "mse_v")
    gt_seed: int = 0
    keep_samples: int = 4  # model samples of this many starts are stored for the figures (maze only)


@dataclass(frozen=True)
class Variant:
    """One cell of an experiment's sweep: a discount and method overrides (e.g. ``path="cosine"``)."""

    name: str
    gamma: float = 0.99
    overrides: tuple[tuple[str, Any], ...] = ()
    methods: tuple[str, ...] | None = None  # restrict the variant to these methods (None: all)


@dataclass(frozen=True)
class ExperimentPreset:
    """Everything that determines the rows of one experiment at one scale."""

    experiment: str
    scale: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: int
    variants: tuple[Variant, ...]
    ghm_preset: str  # tdflow.config.PRESETS name
    ghm_overrides: tuple[tuple[str, Any], ...] = ()
    data: DataSpec = field(default_factory=DataSpec)
    policy: PolicySpec = field(default_factory=PolicySpec)
    eval: EvalSpec = field(default_factory=EvalSpec)
    note: str = ""
    method_overrides: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    """Per-method GHM overrides on top of ``ghm_overrides`` (e.g. a training recipe measured for one method
    only); a variant's own overrides still come last."""
    settings: tuple[tuple[str, Any], ...] = ()
    """``--set FIELD=VALUE`` overrides already merged into the above (``runner.with_settings``); recorded so that
    a run folder never mixes rows of two settings."""

    @property
    def name(self) -> str:
        return f"{self.experiment}/{self.scale}"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def row_overrides(self, method: str, variant: Variant) -> dict[str, Any]:
        """The GHM overrides of one row: the preset's, then the method's, then the variant's."""
        return {**dict(self.ghm_overrides), **dict(dict(self.method_overrides).get(method, ())),
                **dict(variant.overrides)}


def _default_variant(gamma: float = 0.99) -> tuple[Variant, ...]:
    return (Variant(f"g{gamma}", gamma),)


def _horizon_variants() -> tuple[Variant, ...]:
    return tuple(Variant(f"g{g}", g) for g in HORIZON_GAMMAS)


def _ode_variants() -> tuple[Variant, ...]:
    # Train- and eval-time steps together: Table 5 uses dt = 0.1 for both, and the paper does not
    # say which one Table 10 varies (spec §5.6). We vary both, so "k steps" is the whole pipeline.
    return tuple(Variant(f"ode{k}", 0.99, (("train_ode_steps", k), ("eval_ode_steps", k)), ("td2-cfm",))
                 for k in ODE_STEPS)


def _curved_variants() -> tuple[Variant, ...]:
    # Both paths in one run folder, so the report takes the difference curved - straight (Table 2).
    return (Variant("linear", 0.99, (("path", "linear"),)), Variant("cosine", 0.99, (("path", "cosine"),)))


CURVED_METHODS: tuple[str, ...] = ("td-cfm", "td-cfm-c", "td2-cfm")


def _precision_variants() -> tuple[Variant, ...]:
    # bf16 autocast is used only where it keeps accuracy; this pair of rows shows it on the maze. An ablation,
    # so it names both precisions (never "auto", which would make both rows fp32 on some machines).
    return (Variant("fp32", 0.99, (("amp", "none"),)), Variant("bf16", 0.99, (("amp", "bf16"),)))

# TD-DD bootstraps on its target's full DDIM samples, so the sampler's own variance error compounds over the
# horizon: with the exact noise predictor, 20 second-order log-SNR steps give 1.015-1.023x the true variance,
# and 0.99 x 1.02 > 1; 40 steps give 1.000-1.005x. Measured on maze loop (docs/methods.md "TD-DD: the
# sampler's variance compounds"): W1 0.41 -> 0.22 over 3 seeds. A sampler property, so the paper and OGBench
# presets take it too, and so does TD²-DD, whose "level" bootstrap does not use the grid: for it only the
# evaluation samples change (maze loop, the same 3 models: MSE(V) 129.7 -> 127.8, W1 0.0973 -> 0.0969, lower on
# every seed; docs/methods.md "TD²-DD sampled in 40 steps").
DIFFUSION_STEPS: tuple[tuple[str, Any], ...] = (("ddim_steps", 40),)
DIFFUSION_METHOD_OVERRIDES = (("td-dd", DIFFUSION_STEPS), ("td2-dd", DIFFUSION_STEPS))

_PAPER = dict(ghm_preset="paper", data=DataSpec(), policy=PolicySpec("paper"), eval=EvalSpec(), seeds=3,
              method_overrides=DIFFUSION_METHOD_OVERRIDES,
              note="the paper's settings: Table 5 (3M steps, batch 1024, width 512, EMA 1e-3), "
                   "64 starts x 2048 samples, horizon 1000, 3 seeds; 10M-step RND data per domain")

# cpu: the GHM preset "cpu" made cheaper after measuring it: at batch 256 / width 256 a TD²-CFM step
# cost ~0.65 CPU-s here (200 steps: 438 s wall at ~30 % of a core), i.e. ~3.6 CPU-hours for its 20k
# steps; at batch 128 / width 128 the demo's 3k steps took ~270 CPU-s (~0.09 CPU-s a step). So: 10k
# steps at batch 128 / width 128 (~15 CPU-min a row), auto target rate 6/((1-γ) steps) clipped to
# 0.05 (500 turnovers at γ = 0.99), the TD3 "cpu" preset, 200k RND steps per domain (the
# maze RND explorer covers every room >= 95% at 200k, but the bottom-right room only ~49% at 100k), 32 x 1024 eval.
_CPU_EVAL = EvalSpec(num_starts=32, num_samples=1024)
_CPU_NET = (("batch_size", 128), ("widths", (128, 128, 128)), ("cond_widths", (128, 128)))
# TD²-CFM's bootstrap at cpu scale integrates the target flow in 2 midpoint steps instead of 10: measured with
# `tdflow bench accuracy` on validation starts (3 seeds, docs/methods.md "Accuracy per compute"), the same W1,
# MSE(V) and V̂ at every milestone up to 5k steps, for 1.5-2.3x less CPU per step. The paper preset keeps 10
# (Table 10 loses accuracy at 2 steps after 3M steps); the other methods keep 10 until measured.
TD2_CFM_CPU: tuple[tuple[str, Any], ...] = (("train_ode_steps", 2),)
_CPU = dict(ghm_preset="cpu", ghm_overrides=(("steps", 10_000), *_CPU_NET),
            method_overrides=(("td2-cfm", TD2_CFM_CPU), *DIFFUSION_METHOD_OVERRIDES),
            data=DataSpec(steps=200_000, preset="cpu"), policy=PolicySpec("cpu"), eval=_CPU_EVAL, seeds=3,
            note="cpu scale: 10k GHM steps (batch 128, width 128, auto target rate 0.05; TD²-CFM's bootstrap in 2 "
                 "midpoint steps; TD-DD's DDIM in 40 steps), TD3 cpu preset, "
                 "200k RND steps, 32 starts x 1024 samples (the paper: 64 x 2048)")

# tiny: for tests only; runs in seconds and means nothing.
_TINY = dict(ghm_preset="tiny", ghm_overrides=(("steps", 30),), data=DataSpec(steps=400, preset="cpu"),
             policy=PolicySpec("cpu", steps=20), seeds=2,
             eval=EvalSpec(num_starts=2, num_samples=32, horizon=20, keep_samples=1),
             note="tiny test scale: numbers are meaningless")


def _build() -> dict[tuple[str, str], ExperimentPreset]:
    out: dict[tuple[str, str], ExperimentPreset] = {}
    loop = ("maze-loop",)
    specs: dict[str, dict[str, Any]] = {
        "table1": dict(tasks=SINGLE_POLICY_TASKS, methods=TABLE1_METHODS, variants=_default_variant()),
        "horizon": dict(tasks=loop, methods=TABLE1_METHODS, variants=_horizon_variants()),
        "ode-steps": dict(tasks=loop, methods=("td2-cfm",), variants=_ode_variants()),
        "curved": dict(tasks=SINGLE_POLICY_TASKS, methods=CURVED_METHODS, variants=_curved_variants()),
        "quality": dict(tasks=loop, methods=TABLE1_METHODS, variants=_default_variant()),
        "precision": dict(tasks=loop, methods=("td2-cfm",), variants=_precision_variants()),
    }
    for exp, spec in specs.items():
        out[(exp, "paper")] = ExperimentPreset(exp, "paper", **spec, **_PAPER)  # type: ignore[arg-type]
        cpu_spec = dict(spec)
        if exp in ("table1", "curved"):
            cpu_spec["tasks"] = tuple(t for t in SINGLE_POLICY_TASKS if t.startswith("maze-")) + (
                "walker-run", "cheetah-run", "quadruped-walk")
        out[(exp, "cpu")] = ExperimentPreset(exp, "cpu", **cpu_spec, **_CPU)  # type: ignore[arg-type]
        out[(exp, "tiny")] = ExperimentPreset(exp, "tiny", **spec, **_TINY)  # type: ignore[arg-type]
    # cpu-long: maze loop only, aimed at the paper's loop row (Table 11). 100k steps at 96 ms (fp32, measured
    # at these sizes on an AMX CPU) would be 2.7 h a row on one core; bf16 autocast + torch.compile measured
    # 66 ms (1.45x) there, and the precision experiment showed bf16 = fp32 on this task (EMD, NLL, MSE(V)
    # within 3e-4, 0.004, 1.4). The precision is left to amp="auto" (TrainConfig's default): bf16 where the
    # hardware runs it faster, fp32 on a CPU without native bf16 (an AVX2 CPU runs bf16 matmuls ~60x slower).
    # Rows checkpoint every 5k steps and resume, so a run stopped part-way continues (in either precision:
    # amp is a how-setting for resuming). The auto target rate is 6/((1-0.99) 100k) = 0.006 (600 turnovers,
    # a fifth of the paper's 3,000).
    out[("table1", "cpu-long")] = ExperimentPreset(
        "table1", "cpu-long", tasks=loop, methods=("td2-cfm",), seeds=2, variants=_default_variant(),
        ghm_preset="cpu", ghm_overrides=(("steps", 100_000), *_CPU_NET, ("compile", True)),
        data=DataSpec(steps=300_000, preset="cpu"), policy=PolicySpec("cpu"), eval=EvalSpec(),
        note="cpu-long: maze loop, 100k GHM steps (batch 128, width 128, amp auto + torch.compile), 300k RND "
             "steps, the paper's 64 x 2048 protocol")
    # precision at cpu scale: the demo's 3k-step budget (6 rows of ~5 CPU-min) instead of 10k (15 CPU-min).
    out[("precision", "cpu")] = dataclasses.replace(
        out[("precision", "cpu")], ghm_overrides=(("steps", 3000), *_CPU_NET),
        note="precision: TD²-CFM on maze loop in fp32 and under bf16 autocast, 3k GHM steps (batch 128, 128-wide, "
             "auto target rate 0.05), 3 seeds, 32 starts x 1024 samples")
    # demo: what `tdflow demo` runs (maze loop, two methods, one seed, a <=15 minute budget).
    out[("demo", "cpu")] = ExperimentPreset(
        "demo", "cpu", tasks=loop, methods=("td2-cfm", "td-cfm"), seeds=1, variants=_default_variant(),
        # The horizon curriculum (effective horizon 10 -> 100 over the first half): at 3k steps it cut
        # TD²-CFM's EMD on the exact linear-Gaussian world 3.5-3.8x (2 seeds); at 10k steps it made no
        # difference (docs/methods.md), so only this short preset uses it.
        ghm_preset="cpu", ghm_overrides=(("steps", 3000), ("batch_size", 128), ("widths", (128, 128, 128)),
                                          ("cond_widths", (128, 128)), ("horizon_warmup", 0.5), ("gamma_start", 0.9)),
        data=DataSpec(steps=150_000, preset="cpu"), policy=PolicySpec("cpu"),
        eval=EvalSpec(num_starts=16, num_samples=512),
        note="demo: 3k GHM steps (batch 128, 128-wide, auto target rate 0.05, horizon curriculum 10 -> 100 over "
             "the first 1.5k steps), TD3 cpu preset (15k steps), "
             "150k RND steps, 16 starts x 512 samples")
    out[("demo", "tiny")] = dataclasses.replace(out[("table1", "tiny")], experiment="demo", tasks=loop,
                                                methods=("td2-cfm", "td-cfm"), seeds=1)
    return out


# OGBench's point mazes (docs/ogbench.md), the presets of `tdflow bench ogbench` and of `tdflow run ogbench` /
# `tdflow run ogbench-large`: data from the local generator (OGBench's navigate recipe), the waypoint oracle
# distilled to a policy file as the evaluation policy (`runs.cache.ensure_waypoint_policy`).
OGBENCH_MAZES: dict[str, str] = {"ogbench": "ogbench-pointmaze-medium", "ogbench-large": "ogbench-pointmaze-large"}
_OG_NET = (("batch_size", 128), ("widths", (128, 128, 128)), ("cond_widths", (128, 128)))
_OG_WAYPOINT = PolicySpec("waypoint-bc")


def ogbench_tasks(experiment: str) -> tuple[str, ...]:
    """The 5 tasks of the maze of ``experiment`` (``ogbench``: pointmaze-medium, ``ogbench-large``: -large)."""
    return tuple(f"{OGBENCH_MAZES[experiment]}-task{k}" for k in range(1, 6))


def _ogbench_build() -> dict[tuple[str, str], ExperimentPreset]:
    out: dict[tuple[str, str], ExperimentPreset] = {}
    # cpu rows: the task whose goal is nearest its start (the oracle's first hit: medium task3 ~84 steps, large
    # task3 ~217), since at a CPU budget the bootstrap does not carry the model's mass further (docs/ogbench.md).
    # Data: medium's 100k navigate steps cover its 26 free cells ~3.8k steps each; large has 46, so 200k keeps
    # about that coverage (~4.3k per cell).
    cpu_data = {"ogbench": 100_000, "ogbench-large": 200_000}
    for exp, domain in OGBENCH_MAZES.items():
        tasks, maze = ogbench_tasks(exp), domain.removeprefix("ogbench-")
        # cpu: sized from measured costs on a 2-core AVX2 EPYC shared with other jobs (docs/ogbench.md): 1000 GHM
        # steps (the demo's net: batch 128, 128 wide; its horizon curriculum 10 -> 100 over the first half,
        # since short runs gain from it), TD²-CFM's bootstrap in 2 midpoint steps (as every cpu preset), 32 starts
        # x 256 samples. At 1500 steps a TD²-CFM row on medium task1 (goal ~145 steps away) had an effective
        # horizon of 42 steps and put no mass at the goal.
        out[(exp, "cpu")] = ExperimentPreset(
            exp, "cpu", tasks=(tasks[2],), methods=("td2-cfm", "td-cfm"), seeds=3, variants=_default_variant(),
            ghm_preset="cpu", ghm_overrides=(("steps", 1000), *_OG_NET, ("horizon_warmup", 0.5), ("gamma_start", 0.9)),
            method_overrides=(("td2-cfm", TD2_CFM_CPU), *DIFFUSION_METHOD_OVERRIDES),
            data=DataSpec(algo="oracle-noisy", steps=cpu_data[exp], preset="cpu"), policy=_OG_WAYPOINT,
            eval=EvalSpec(num_starts=32, num_samples=256, horizon=1000, keep_samples=0),
            note=f"ogbench cpu: {maze} task3, 1000 GHM steps (batch 128, 128 wide, horizon curriculum "
                 "10 -> 100 over the first half; TD²-CFM's bootstrap in 2 midpoint steps), "
                 f"{cpu_data[exp] // 1000}k oracle-noisy steps, waypoint oracle distilled to a policy file, "
                 "32 starts x 256 samples")
        # paper: the paper's GHM settings (Table 5: 3M steps, batch 1024, width 512) and protocol (64 x 2048) on
        # all 5 tasks, with OGBench's dataset size (1M navigate transitions). Not run here.
        out[(exp, "paper")] = ExperimentPreset(
            exp, "paper", tasks=tasks, methods=("td2-cfm", "td-cfm"), seeds=3, variants=_default_variant(),
            ghm_preset="paper", data=DataSpec(algo="oracle-noisy", steps=1_000_000, preset="paper"),
            policy=_OG_WAYPOINT, eval=EvalSpec(keep_samples=0),
            note=f"ogbench paper: {maze} tasks 1-5, the paper's GHM settings (Table 5), 1M oracle-noisy "
                 "steps (OGBench's navigate size), 64 starts x 2048 samples, horizon 1000, 3 seeds")
        out[(exp, "tiny")] = ExperimentPreset(
            exp, "tiny", tasks=(tasks[0],), methods=("td2-cfm", "td-cfm"), seeds=1, variants=_default_variant(),
            ghm_preset="tiny", ghm_overrides=(("steps", 20),),
            data=DataSpec(algo="oracle-noisy", steps=1000, preset="tiny"), policy=PolicySpec("waypoint-bc", steps=50),
            eval=EvalSpec(num_starts=2, num_samples=32, horizon=30, keep_samples=0),
            note="ogbench tiny: for tests only; the numbers mean nothing")
    return out


PRESETS: dict[tuple[str, str], ExperimentPreset] = {**_build(), **_ogbench_build()}
EXPERIMENTS: tuple[str, ...] = tuple(dict.fromkeys(e for e, _ in PRESETS))


def get_preset(experiment: str, scale: str) -> ExperimentPreset:
    """The preset of ``experiment`` at ``scale``; unknown names raise a one-line TdflowError."""
    if experiment not in EXPERIMENTS:
        raise TdflowError(f"unknown experiment {experiment!r}; choose from {', '.join(EXPERIMENTS)}")
    if (experiment, scale) not in PRESETS:
        scales = sorted(s for e, s in PRESETS if e == experiment)
        raise TdflowError(f"experiment {experiment!r} has no preset {scale!r}; choose from {', '.join(scales)}")
    return PRESETS[(experiment, scale)]
