"""Every planner by name: ``PLANNERS[name]`` is a :class:`PlannerSpec`, iterated by ``tdflow plan`` and
``tdflow gpi-study`` (their ``--planner`` / ``--planners`` choices, the study's rows and table order).

A spec's :attr:`~PlannerSpec.build` takes one :class:`PlannerInputs` (the common signature) and returns a
:class:`~tdflow.planning.base.Planner`. The spec's other fields say what the callers must provide and
how the planner's rows are laid out, so that neither caller names a planner:

* ``needs``: the models the planner reads from its inputs (``ghm``, ``ghm_switch``, ``dynamics``);
  ``tdflow plan`` loads the GHMs from ``--ghm`` / ``--ghm-switch``, the study trains what the rows need.
* ``preset``: its config's preset function ``(scale, **overrides) -> config`` (``None``: no config);
  ``fixed``: config fields the planner always sets (``gpi-crn`` is ``gpi`` with common random numbers).
* ``candidates``: a candidate planner (a :class:`~tdflow.planning.gpi.CandidateConfig`): one study row per
  candidate distribution, configured by the study's ``planner_preset`` and ``planner_overrides``; the
  others take the study's ``mppi_preset`` scale.
* ``per_method``: ``"all"``: one row per GHM method of the study (``gpi-<method>``), ``"first"``: the
  first method's only, ``None``: no GHM method.

Adding a planner: write its class (the :class:`~tdflow.planning.base.Planner` contract) in its own module
and add one :func:`register` call below (or call it from your own code before building the CLI parser).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from tdflow.errors import TdflowError
from tdflow.planning.baselines import FBGPIPlanner, FBZeroShot
from tdflow.planning.gpi import GPIPlanner, gpi_preset
from tdflow.planning.mppi import MPPIPlanner, preset
from tdflow.planning.switching import SwitchingGPIPlanner, switching_preset

if TYPE_CHECKING:  # the registry is imported by `tdflow plan --help`: no torch at import time
    import torch

    from tdflow.planning.base import DynamicsLike, FBLike, GHMLike, Planner

MODELS = ("ghm", "ghm_switch", "dynamics")
"""What a planner may need besides FB: the GHM at the task discount, the GHM at ``γβ``, a dynamics model."""


@dataclass(frozen=True)
class PlannerInputs:
    """Everything a planner factory may use (one signature for every planner).

    ``cfg`` is the spec's config (``spec.config(scale, ...)``), ``None`` for a spec without ``preset``.
    The models not in the spec's ``needs`` may be ``None``; :meth:`model` reads a needed one.
    """

    task: str
    fb: FBLike
    w_r: Any
    cfg: Any = None
    seed: int = 0
    obs_pool: torch.Tensor | None = None
    ghm: GHMLike | None = None
    ghm_switch: GHMLike | None = None
    dynamics: DynamicsLike | None = None

    def model(self, name: str) -> Any:
        """The model ``name`` (one of :data:`MODELS`); a one-line TdflowError if it was not given."""
        if name not in MODELS:
            raise TdflowError(f"unknown planner model {name!r}; choose from {', '.join(MODELS)}")
        m = getattr(self, name)
        if m is None:
            raise TdflowError(f"this planner needs a {name.replace('_', ' ')} model, none was given")
        return m


@dataclass(frozen=True)
class PlannerSpec:
    """One registered planner: how to build it and what its callers must provide (module docstring)."""

    name: str
    build: Callable[[PlannerInputs], Planner]
    summary: str
    """One line for ``--help``."""
    preset: Callable[..., Any] | None = None
    fixed: tuple[tuple[str, Any], ...] = ()
    needs: frozenset[str] = frozenset()
    options: tuple[str, ...] = ()
    """Planner-specific config fields ``tdflow plan`` may set (``num_samples``, ``common_noise``, ...)."""
    candidates: bool = False
    per_method: Literal["all", "first"] | None = None
    in_cli: bool = True
    """Offered by ``tdflow plan`` (which takes FB and GHM files, no dynamics model)."""
    describe: Callable[[Any], str] = lambda cfg: ""
    """One line on the config, for ``tdflow plan``'s header."""

    def __post_init__(self) -> None:
        bad = sorted(set(self.needs) - set(MODELS))
        if bad:
            raise TdflowError(f"planner {self.name!r}: unknown model(s) {', '.join(bad)}; "
                              f"choose from {', '.join(MODELS)}")
        if self.per_method is not None and "ghm" not in self.needs:
            raise TdflowError(f"planner {self.name!r}: rows per GHM method need a GHM (needs 'ghm')")

    def config(self, scale: str, **overrides: Any) -> Any:
        """The planner's config at preset ``scale`` with ``overrides`` (``fixed`` wins); ``None`` if none."""
        if self.preset is None:
            return None
        return self.preset(scale, **{**overrides, **dict(self.fixed)})

    def row_name(self, method: str | None) -> str:
        """The study's row planner name: ``name``, or ``name-<method>`` for a per-method planner."""
        return self.name if method is None else f"{self.name}-{method}"


PLANNERS: dict[str, PlannerSpec] = {}


def register(spec: PlannerSpec) -> PlannerSpec:
    """Add ``spec`` to :data:`PLANNERS` (a name already taken is a TdflowError); returns it."""
    if spec.name in PLANNERS:
        raise TdflowError(f"a planner named {spec.name!r} is already registered")
    PLANNERS[spec.name] = spec
    return spec


def get_planner(name: str) -> PlannerSpec:
    """The spec of ``name``, or a one-line TdflowError listing the registered planners."""
    if name not in PLANNERS:
        raise TdflowError(f"unknown planner {name!r}; choose from {', '.join(PLANNERS)}")
    return PLANNERS[name]


def row_kind(planner: str, method: str | None) -> str:
    """The registered name of a study row's planner (``gpi-crn-td2-cfm`` with method ``td2-cfm`` ->
    ``gpi-crn``)."""
    if method and planner.endswith(f"-{method}"):
        return planner[: -len(method) - 1]
    return planner


# ------------------------------------------------------------------------------------ the planners
def _gpi_preset(scale: str, **overrides: Any) -> Any:
    return gpi_preset(scale, **overrides)


def _switching_preset(scale: str, **overrides: Any) -> Any:
    return switching_preset(scale, **overrides)


def _mppi_preset(scale: str, **overrides: Any) -> Any:
    return preset(scale, **overrides)


def _fb(x: PlannerInputs) -> Planner:
    return FBZeroShot(x.fb, x.task, x.w_r)


def _fb_gpi(x: PlannerInputs) -> Planner:
    return FBGPIPlanner(x.fb, x.task, x.w_r, x.cfg, x.seed, x.obs_pool)


def _gpi(x: PlannerInputs) -> Planner:
    return GPIPlanner(x.model("ghm"), x.fb, x.task, x.w_r, x.cfg, x.seed, x.obs_pool)


def _switching(x: PlannerInputs) -> Planner:
    return SwitchingGPIPlanner(x.model("ghm"), x.model("ghm_switch"), x.fb, x.task, x.w_r, x.cfg, x.seed,
                               x.obs_pool)


def _mppi(x: PlannerInputs) -> Planner:
    return MPPIPlanner(x.model("dynamics"), x.task, x.cfg, x.seed)


def _candidates_line(cfg: Any, samples: bool = True) -> str:
    extra = f" × {cfg.num_samples} samples" if samples else ""
    return f"{cfg.num_candidates} candidates from {cfg.candidates}{extra}, replan every {cfg.replan_every}"


register(PlannerSpec(
    "fb", _fb, "FB's zero-shot policy pi_{w_r} at every step",
    describe=lambda cfg: "follow pi_{w_r}"))
register(PlannerSpec(
    "fb-gpi", _fb_gpi, "GPI over the candidates scored by FB's own F^T w_r",
    preset=_gpi_preset, candidates=True,
    describe=lambda cfg: _candidates_line(cfg, samples=False)))
register(PlannerSpec(
    "gpi", _gpi, "GHM-GPI (eq. 15): the candidates scored by the policy-conditioned GHM",
    preset=_gpi_preset, needs=frozenset({"ghm"}), options=("num_samples", "common_noise"), candidates=True,
    per_method="all", describe=_candidates_line))
register(PlannerSpec(
    "gpi-crn", _gpi, "GHM-GPI scoring a state's candidates with common random numbers",
    preset=_gpi_preset, fixed=(("common_noise", True),), needs=frozenset({"ghm"}), options=("num_samples",),
    candidates=True, per_method="all", describe=lambda cfg: _candidates_line(cfg) + ", common noise"))
register(PlannerSpec(
    "switching", _switching, "GPI over geometric switching policies (two GHMs, gamma and gamma*beta)",
    preset=_switching_preset, needs=frozenset({"ghm", "ghm_switch"}), options=("num_outer", "num_inner"),
    candidates=True, per_method="first",
    describe=lambda cfg: f"{cfg.num_candidates}² pairs from {cfg.candidates}, {cfg.num_outer} outer × "
                         f"{cfg.num_inner} inner samples, replan every {cfg.replan_every}"))
register(PlannerSpec(
    "mppi", _mppi, "MPPI with the learned one-step dynamics model (paper §6.4)",
    preset=_mppi_preset, needs=frozenset({"dynamics"}), in_cli=False,
    describe=lambda cfg: f"{cfg.num_candidates} action sequences × {cfg.num_rounds} rounds, "
                         f"replan every {cfg.replan_every}"))
