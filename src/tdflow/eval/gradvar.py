"""Measured gradient variance of the TD losses (paper §4, Theorems 2, 3, 7, 8).

The theorems compare ``sigma^2 = Tr Cov[g]`` of the *per-sample* gradient estimator ``g`` of each
method's loss with respect to the online parameters ``theta``, at fixed online and target networks.
Here ``g_k = grad_theta l_k`` where ``l_k = (1 - gamma) l_k^one + gamma l_k^boot`` is sample ``k``'s term
of Algorithm 1's mini-batch loss ``L = mean_k l_k``; a batch of ``B`` independent samples then has
gradient covariance ``Tr Cov[grad L] = sigma^2 / B``.

How the per-sample gradients are obtained without touching the methods: the method's own ``loss`` (the
registry object, drawing its own noise) is run once on a batch with the online network wrapped by a
:class:`_Recorder`. The recorder returns the real outputs as leaf tensors and remembers the inputs of
every call. One ``backward`` gives ``dL/dpred`` for every row; since each row belongs to one sample
(the methods stack ``k`` copies of the batch, row ``r`` <-> sample ``r mod B``) and the online network
is applied row-wise, ``g_k = B * sum_{rows r of k} J_r(theta)^T dL/dpred_r``, which ``torch.func``
(``vmap`` of ``grad`` of a ``functional_call``) evaluates for all samples at once. This is exact, not an
approximation; ``tests/gradvar`` checks it against a brute-force loop and against the batch gradient.

Two quantities are estimated (see ``docs/gradient_variance.md``):

* ``sigma2``: the total variance, over the data ``(s, a, s')`` *and* the algorithm's noise
  (``t``, ``X_0``, bootstrap samples). This is the theorems' ``sigma^2``.
* ``sigma2_algo`` (with ``replicas > 1``): ``E_{s,a,s'}[Tr Cov[g | s, a, s']]``, the variance over the
  algorithm's noise only, with each transition repeated ``replicas`` times. The extra terms of
  Theorems 2/3 live entirely in this part; the data part ``Tr Cov[E[g | s, a, s']]`` is the same for
  TD-CFM and TD²-CFM when the target is in marginal form.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, grad, vmap

from tdflow.errors import TdflowError, check_gamma
from tdflow.methods import get_method
from tdflow.methods.base import Batch, Context, Method
from tdflow.methods.flow import field_fn  # flow-only helper
from tdflow.paths.solvers import midpoint
from tdflow.progress import progress_bar

if TYPE_CHECKING:
    from tdflow.models.vector_field import VectorField

BatchSource = Callable[[int, torch.Generator], Batch]
"""``(batch_size, generator) -> Batch`` of normalised transitions, e.g. ``DeviceData.sample``."""
LossFn = Callable[[nn.ModuleDict], torch.Tensor]
"""``nets -> scalar mean loss`` over a batch; the nets passed in stand in for the online networks."""

_VMAP_CHUNK = 256  # samples per vmap call: bounds the (chunk, P) gradient block in memory


class _Recorder(nn.Module):
    """Stands in for a :class:`~tdflow.models.vector_field.VectorField` inside a method's loss.

    ``encode(cond)`` returns the raw condition, so the ``field_fn``/``eps_fn`` closures pass raw (possibly
    repeated) condition rows back into ``forward``; ``forward`` evaluates the real network without
    autograd and returns its output as a leaf, so ``backward`` of the loss stops at ``dL/dpred``.
    """

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net
        self.state_dim, self.cond_dim = net.state_dim, net.cond_dim
        self.calls: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def encode(self, cond: torch.Tensor) -> torch.Tensor:
        return cond

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                encoded: torch.Tensor | None = None) -> torch.Tensor:
        raw = encoded if encoded is not None else cond
        with torch.no_grad():
            out = self.net(x, t, cond=raw)
        if raw is None:
            raise TypeError("the recorded network needs cond or encoded")
        leaf = out.detach().requires_grad_(True)
        self.calls.append((x.detach(), t.detach(), raw.detach(), leaf))
        return leaf


def per_sample_grads(loss_fn: LossFn, net: nn.Module, batch_size: int, name: str = "field") -> torch.Tensor:
    """Per-sample gradients ``g_k = grad_theta l_k`` of a mean loss ``L = mean_k l_k``: ``(B, P)`` float32.

    Args:
        loss_fn: computes ``L`` from ``nets`` (a ModuleDict whose ``name`` entry stands in for ``net``);
            every call of the online network must take ``m * B`` rows with row ``r`` from sample ``r % B``.
        net: the online vector field (a ``VectorField``); ``P`` = its number of trainable parameters, in
            ``named_parameters`` order.
        batch_size: ``B``.
    """
    rec = _Recorder(net)
    loss = loss_fn(nn.ModuleDict({name: rec}))
    loss.backward()
    params = {k: p.detach() for k, p in net.named_parameters() if p.requires_grad}
    buffers = dict(net.named_buffers())

    def inner(p: dict[str, torch.Tensor], x: torch.Tensor, t: torch.Tensor, c: torch.Tensor,
              cot: torch.Tensor) -> torch.Tensor:
        # <net(x), cotangent> for one sample's m rows: its gradient is J^T cot.
        return (functional_call(net, (p, buffers), (x, t), {"cond": c}) * cot).sum()

    per_sample = vmap(grad(inner), in_dims=(None, 0, 0, 0, 0))
    dev = next(iter(params.values())).device
    out = torch.zeros(batch_size, sum(p.numel() for p in params.values()), dtype=torch.float32, device=dev)
    for x, t, c, leaf in rec.calls:
        if leaf.grad is None:  # a call that does not reach the loss (e.g. under no_grad) has no gradient
            continue
        n = x.shape[0]
        if n % batch_size:
            raise TdflowError(f"online network called on {n} rows, not a multiple of the batch size "
                              f"{batch_size}")
        m = n // batch_size

        def rows(a: torch.Tensor, m: int = m) -> torch.Tensor:  # (m*B, ...) -> (B, m, ...): sample-major
            return a.reshape(m, batch_size, *a.shape[1:]).transpose(0, 1)

        cot = leaf.grad * batch_size  # dl_k/dpred = B dL/dpred because L = (1/B) sum_k l_k
        xs, ts, cs, cots = rows(x), rows(t), rows(c), rows(cot)
        for lo in range(0, batch_size, _VMAP_CHUNK):
            sl = slice(lo, lo + _VMAP_CHUNK)
            g = per_sample(params, xs[sl], ts[sl], cs[sl], cots[sl])
            out[sl] += torch.cat([g[k].reshape(g[k].shape[0], -1) for k in params], dim=1).float()
    return out


def _method(method_name: str, method_config: dict[str, Any] | None) -> Method:
    cls = get_method(method_name)
    try:
        cfg = cls.config_cls(**(method_config or {}))
    except TypeError as e:
        raise TdflowError(f"method_config for {method_name!r}: {e}") from None
    # No NetConfig: it only matters for build(), and the networks are given.
    method = cls(cfg, None)  # type: ignore[arg-type]
    if tuple(method.groups) != ("model",) or tuple(method.group_nets["model"]) != ("field",):
        raise TdflowError(f"gradient_variance supports single-network methods (flow, diffusion), "
                          f"not {method_name!r}")
    return method


def _repeat_batch(batch: Batch, replicas: int) -> Batch:
    """Each transition ``replicas`` times in a row: ``(B, .) -> (B * replicas, .)``, row ``j*R + r``."""
    def rep(a: torch.Tensor) -> torch.Tensor:
        return a.repeat_interleave(replicas, dim=0)

    z = None if batch.z is None else rep(batch.z)
    return Batch(rep(batch.obs), rep(batch.action), rep(batch.next_obs), rep(batch.next_action), z)


def _group_stats(g: torch.Tensor, replicas: int) -> dict[str, float]:
    """Unbiased variance estimates from one group of per-sample gradients ``g`` ``(J * R, P)``.

    One-way ANOVA over transitions ``j`` (rows ``j*R .. j*R + R - 1`` share ``(s, a, s')``):
    ``within`` estimates ``E[Tr Cov[g | data]]``; ``between`` estimates ``Tr Cov[E[g | data]]``;
    their sum is the total ``Tr Cov[g]``. With ``R = 1`` only the total is available.
    """
    g = g.double()
    n = g.shape[0]
    if replicas == 1:
        total = float(((g - g.mean(0)) ** 2).sum(1).sum() / (n - 1))
        return {"sigma2": total}
    j = n // replicas
    gj = g.view(j, replicas, -1)
    means = gj.mean(1)  # (J, P)
    within = float(((gj - means[:, None]) ** 2).sum(-1).sum() / (j * (replicas - 1)))
    between = float(((means - means.mean(0)) ** 2).sum(1).sum() / (j - 1)) - within / replicas
    return {"sigma2": within + between, "sigma2_algo": within, "sigma2_data": between}


def gradient_variance(
    method_name: str, nets: nn.ModuleDict, target: nn.ModuleDict, batch_source: BatchSource, gamma: float,
    num_batches: int = 16, batch_size: int = 256, replicas: int = 1, seed: int = 0,
    per_sample: bool = True, method_config: dict[str, Any] | None = None, progress: bool = False,
) -> dict[str, Any]:
    """Estimate the per-sample gradient variance ``sigma^2 = E||g - E g||^2`` of a method's loss.

    The networks are fixed (no optimiser step). Group ``i`` (of ``num_batches``) draws its transitions
    and its algorithm noise from generators seeded by ``(seed, i)`` only, so two methods evaluated with
    the same ``seed`` see the same transitions and, where their draw order coincides (``t``, ``X_0`` of
    the one-step term and of the bootstrap ODE for TD-CFM, TD-CFM(C) and TD²-CFM), the same noise:
    common random numbers, which make paired differences (:func:`compare_methods`) precise.

    Args:
        method_name: a flow or diffusion method of the registry (``td-cfm``, ``td-cfm-c``, ``td2-cfm``,
            ``td-dd``, ``td2-dd``, ``mc-cfm``).
        nets, target: online and target ModuleDicts (``{"field": VectorField}``); may be the same object.
        batch_source: ``(n, generator) -> Batch`` of normalised transitions.
        gamma: the discount used in the loss.
        num_batches: groups; the standard errors come from the spread of the per-group estimates.
        batch_size: transitions per group (``per_sample``) or mini-batch size (``per_sample=False``).
        replicas: with ``R > 1`` each transition is repeated ``R`` times with fresh algorithm noise,
            which also gives ``sigma2_algo`` (variance over the algorithm's noise at fixed data).
        per_sample: ``True``: exact per-sample gradients (``torch.func``). ``False``: ``num_batches``
            independent mini-batch gradients of the real training loss; ``sigma2_batch = Tr Cov`` of
            those and ``sigma2 = batch_size * sigma2_batch``.
        method_config: fields of the method's config (e.g. ``{"path": "cosine"}``).

    Returns:
        dict with ``sigma2`` (and ``sigma2_se``), ``mean_sq_norm`` = unbiased ``||E g||^2``,
        ``snr = mean_sq_norm / sigma2`` (per sample), ``sigma2_algo``/``sigma2_data`` (with replicas),
        ``groups`` (per-group estimates, for paired comparisons), ``mean_grad`` (``(P,)`` sample mean
        of ``g``), ``mean_cov`` (estimated ``Tr Cov`` of that mean), ``num_samples``, ``num_params``.
    """
    gamma = check_gamma(gamma)
    checks = (("num_batches", num_batches, 2), ("batch_size", batch_size, 2), ("replicas", replicas, 1))
    for name, v, lo in checks:
        if int(v) != v or v < lo:
            raise TdflowError(f"gradient_variance: {name} must be an integer >= {lo}, got {v!r}")
    method = _method(method_name, method_config)
    if not per_sample:
        if replicas != 1:
            raise TdflowError("gradient_variance: replicas > 1 needs per_sample=True")
        return _minibatch_variance(method, nets, target, batch_source, gamma, num_batches, batch_size, seed,
                                   progress)
    net = nets["field"]
    dev = next(net.parameters()).device
    groups: list[dict[str, float]] = []
    total = None
    for i in progress_bar(range(num_batches), desc=f"gradvar {method_name}", disable=not progress, leave=False):
        data_gen, noise_gen = _generators(seed, i, dev)
        batch = batch_source(batch_size, data_gen)
        if replicas > 1:
            batch = _repeat_batch(batch, replicas)
        n = batch.obs.shape[0]
        ctx = Context(gamma, step=0, progress=1.0, generator=noise_gen)

        def loss_fn(nd: nn.ModuleDict, batch: Batch = batch, ctx: Context = ctx) -> torch.Tensor:
            return method.loss("model", nd, target, batch, ctx)[0]

        g = per_sample_grads(loss_fn, net, n)
        net.zero_grad(set_to_none=True)
        groups.append(_group_stats(g, replicas))
        total = g.double().sum(0) if total is None else total + g.double().sum(0)
    assert total is not None  # num_batches >= 2 was checked
    return _summarise(groups, total.cpu(), num_batches * batch_size * replicas, replicas, method_name, gamma)


def _generators(seed: int, group: int, device: torch.device | str = "cpu") -> tuple[torch.Generator, ...]:
    """Independent data and noise generators of group ``group`` (a fixed function of ``seed``)."""
    ss = np.random.SeedSequence([int(seed), int(group)]).generate_state(2)
    return tuple(torch.Generator(device=device).manual_seed(int(x)) for x in ss)


def _summarise(groups: list[dict[str, float]], total: torch.Tensor, n: int, replicas: int, method_name: str,
               gamma: float) -> dict[str, Any]:
    out: dict[str, Any] = {"method": method_name, "gamma": gamma, "num_samples": n,
                           "num_params": total.numel()}
    for key in groups[0]:
        vals = np.array([gr[key] for gr in groups])
        out[key] = float(vals.mean())
        out[f"{key}_se"] = float(vals.std(ddof=1) / math.sqrt(len(vals)))
    mean = total / n
    # ||g_bar||^2 overestimates ||E g||^2 by Tr Cov[g_bar]: sigma2 / n for independent samples; with R
    # replicas per transition the data part only averages over n / R transitions.
    if replicas == 1:
        out["mean_cov"] = out["sigma2"] / n
    else:
        out["mean_cov"] = out["sigma2_algo"] / n + out["sigma2_data"] * replicas / n
    out["mean_sq_norm"] = float((mean * mean).sum()) - out["mean_cov"]
    out["snr"] = out["mean_sq_norm"] / out["sigma2"]
    out["groups"] = {key: [gr[key] for gr in groups] for key in groups[0]}
    out["mean_grad"] = mean.float()
    return out


def _minibatch_variance(method: Method, nets: nn.ModuleDict, target: nn.ModuleDict, batch_source: BatchSource,
                        gamma: float, num_batches: int, batch_size: int, seed: int,
                        progress: bool) -> dict[str, Any]:
    """Tr Cov of ``num_batches`` independent mini-batch gradients (plain autograd on the real loss)."""
    params = [p for p in nets["field"].parameters() if p.requires_grad]
    grads = []
    for i in progress_bar(range(num_batches), desc=f"gradvar {method.name}", disable=not progress, leave=False):
        data_gen, noise_gen = _generators(seed, i, params[0].device)
        batch = batch_source(batch_size, data_gen)
        loss, _ = method.loss("model", nets, target, batch, Context(gamma, 0, 1.0, noise_gen))
        grads.append(torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, params)]).double().cpu())
    gs = torch.stack(grads)
    dev = ((gs - gs.mean(0)) ** 2).sum(1) * num_batches / (num_batches - 1)  # unbiased per-term deviations
    sigma2_batch = float(dev.mean())
    mean = gs.mean(0)
    return {
        "method": method.name, "gamma": gamma, "num_samples": num_batches * batch_size,
        "num_params": gs.shape[1],
        "sigma2_batch": sigma2_batch, "sigma2_batch_se": float(dev.std() / math.sqrt(num_batches)),
        "sigma2": batch_size * sigma2_batch,
        "sigma2_se": batch_size * float(dev.std() / math.sqrt(num_batches)),
        "mean_sq_norm": float((mean * mean).sum()) - sigma2_batch / num_batches,
        "snr": (float((mean * mean).sum()) - sigma2_batch / num_batches) / (batch_size * sigma2_batch),
        "mean_grad": mean.float(), "mean_cov": sigma2_batch / num_batches,
    }


def compare_methods(
    methods: Sequence[str], nets: nn.ModuleDict, target: nn.ModuleDict, batch_source: BatchSource,
    gammas: Sequence[float], reference: str = "td2-cfm", **kwargs: Any,
) -> list[dict[str, Any]]:
    """:func:`gradient_variance` for every method and gamma with common random numbers.

    Returns one row per gamma: ``{"gamma", <method>: result, "gap": {key: {m: (diff, se)}}}`` where
    ``gap[key][m]`` is ``key(m) - key(reference)`` (``key`` = ``sigma2``, ``sigma2_algo``, ...) with a
    *paired* standard error over the groups (the same transitions and seeds for every method).
    """
    if reference not in methods:
        raise TdflowError(f"compare_methods: reference {reference!r} is not among the methods "
                          f"{list(methods)}")
    rows = []
    for gamma in gammas:
        row: dict[str, Any] = {"gamma": float(gamma)}
        for m in methods:
            row[m] = gradient_variance(m, nets, target, batch_source, gamma, **kwargs)
        row["gap"] = {key: {m: paired_difference(row[m], row[reference], key) for m in methods}
                      for key in row[reference]["groups"]}
        rows.append(row)
    return rows


@torch.no_grad()
def path_curvature(target: nn.ModuleDict, batch: Batch, generator: torch.Generator,
                   num_steps: int = 10) -> float:
    """How far the target flow's ODE paths are from straight lines (0 = straight; Theorem 3's premise).

    ``E ||v_t(psi_t(X_0)) - (psi_1(X_0) - X_0)||^2 / E ||psi_1(X_0) - X_0||^2`` at ``(S', pi(S'))`` with
    ``t ~ U[0, 1)``: the squared difference between TD²-CFM's and TD-CFM(C)'s bootstrap regression
    targets at TD²-CFM's point, relative to the squared transport length.
    """
    v = field_fn(cast("VectorField", target["field"]), batch.next_cond)
    n = batch.next_obs.shape[0]
    x_0 = torch.randn(batch.next_obs.shape, generator=generator)
    t = torch.rand(n, generator=generator)
    x_1 = midpoint(v, x_0, 0.0, 1.0, num_steps)
    x_t = midpoint(v, x_0, 0.0, t, num_steps)
    diff = v(x_t, t) - (x_1 - x_0)
    return float((diff * diff).sum(-1).mean() / ((x_1 - x_0) ** 2).sum(-1).mean())


def mean_gradient_difference(a: dict[str, Any], b: dict[str, Any]) -> tuple[float, float]:
    """``||g_bar_a - g_bar_b||^2`` and the level sampling noise alone can reach.

    Equal expected gradients (TD-CFM vs TD²-CFM under a marginal-form target, Theorem 5) give a value
    of order ``Tr Cov[g_bar_a - g_bar_b] <= (sqrt(Tr Cov g_bar_a) + sqrt(Tr Cov g_bar_b))^2``, the bound
    returned second; a value far above it means the two losses have different expected gradients.
    """
    d = a["mean_grad"].double() - b["mean_grad"].double()
    floor = (math.sqrt(max(a["mean_cov"], 0.0)) + math.sqrt(max(b["mean_cov"], 0.0))) ** 2
    return float((d * d).sum()), floor


def paired_difference(a: dict[str, Any], b: dict[str, Any], key: str = "sigma2") -> tuple[float, float]:
    """``key(a) - key(b)`` and its paired standard error, from two results with the same groups."""
    d = np.array(a["groups"][key]) - np.array(b["groups"][key])
    return float(d.mean()), float(d.std(ddof=1) / math.sqrt(len(d)))
