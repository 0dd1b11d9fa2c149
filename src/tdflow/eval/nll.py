"""Dimension-normalised negative log-likelihood of ground-truth samples (paper §5.3).

``NLL = −(1 / (S·N·ds)) Σ_{i,j} log m̃(X_{ij} | s_0^i, π(s_0^i))`` over the ``S`` start states and the
``N`` Monte-Carlo samples of each, divided by the state dimension ``ds``. The GHM's ``log_prob`` does
the change-of-variables ODE (exact divergence); here we only chunk the calls to bound memory.

The NLL is in raw simulator units (docs/evaluation.md §5). :func:`standardized_nll` gives the same
quantity in the coordinates the GHM is trained in, ``z = (x − μ)/σ`` with the dataset's per-dimension
mean and std: the paper does not say which it reports, and its Tables 10 and 11 differ by about the
offset between the two (docs/evaluation.md §5).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from tdflow.errors import TdflowError


class NoDensityError(TdflowError):
    """The model's ``log_prob`` is unavailable (it raised NotImplementedError or TdflowError)."""


def model_device(ghm: Any) -> torch.device:
    """Device of a GHM-like object: its ``device`` attribute, else its first parameter's, else CPU."""
    dev = getattr(ghm, "device", None)
    if dev is not None:
        return torch.device(dev)
    params = getattr(ghm, "parameters", None)
    if callable(params):
        for p in params():
            return p.device
    return torch.device("cpu")


def log_prob_per_start(ghm: Any, samples: np.ndarray, states: np.ndarray, actions: np.ndarray,
                       start_chunk: int = 8, sample_chunk: int = 512,
                       log_prob_kwargs: dict[str, Any] | None = None) -> np.ndarray:
    """``log m̃(samples[i, j] | states[i], actions[i])`` for all ``i, j``.

    Args:
        ghm: object with ``log_prob(x (n, b, ds), obs (b, ds), action (b, da)) -> (n, b)``.
        samples: ``(S, N, ds)``.
        states: ``(S, ds)`` conditioning states.
        actions: ``(S, da)`` conditioning actions.
        start_chunk, sample_chunk: at most ``start_chunk × sample_chunk`` points per call.
        log_prob_kwargs: extra keyword arguments for ``ghm.log_prob`` (``z``, ``num_steps``, ...).

    Returns:
        ``(S, N)`` float64 log-densities.
    """
    dev = model_device(ghm)
    kwargs = log_prob_kwargs or {}
    S, N, _ = samples.shape
    out = np.empty((S, N))
    for i0 in range(0, S, start_chunk):
        obs = torch.as_tensor(states[i0:i0 + start_chunk], dtype=torch.float32, device=dev)
        act = torch.as_tensor(actions[i0:i0 + start_chunk], dtype=torch.float32, device=dev)
        b = obs.shape[0]
        for j0 in range(0, N, sample_chunk):
            x = torch.as_tensor(samples[i0:i0 + b, j0:j0 + sample_chunk], dtype=torch.float32, device=dev)
            try:
                lp = ghm.log_prob(x.transpose(0, 1).contiguous(), obs, act, **kwargs)  # (n, b)
            except (NotImplementedError, TdflowError) as e:
                raise NoDensityError(f"{type(e).__name__}: {e}") from e
            if tuple(lp.shape) != (x.shape[1], b):
                raise TdflowError(f"ghm.log_prob returned shape {tuple(lp.shape)}, expected {(x.shape[1], b)}")
            out[i0:i0 + b, j0:j0 + x.shape[1]] = lp.detach().double().cpu().numpy().T
    if np.isnan(out).any():
        raise TdflowError("ghm.log_prob returned NaN on ground-truth samples")
    return out


def normalized_nll(ghm: Any, samples: np.ndarray, states: np.ndarray, actions: np.ndarray,
                   **kwargs: Any) -> tuple[float, np.ndarray]:
    """Mean NLL per dimension over all samples, and its per-start values ``(S,)``."""
    ds = samples.shape[-1]
    lp = log_prob_per_start(ghm, samples, states, actions, **kwargs)
    per_start = -lp.mean(axis=1) / ds
    return float(per_start.mean()), per_start


def state_log_scale(std: Any) -> float:
    """``mean_d log σ_d`` of a state normaliser's per-dimension std ``(ds,)`` (a GHM's ``std``)."""
    std = torch.as_tensor(std, dtype=torch.float64).cpu()
    if std.ndim != 1 or not bool((std > 0).all()):
        raise TdflowError(f"ghm.std must be a positive (ds,) vector, got shape {tuple(std.shape)}")
    return float(std.log().mean())


def standardized_nll(nll: float, log_scale: float) -> float:
    """The dimension-normalised NLL in standardised coordinates ``z = (x − μ)/σ``.

    ``log p_z(z) = log p_x(x) + Σ_d log σ_d``, so per dimension ``NLL_z = NLL_x − mean_d log σ_d``
    (``log_scale`` from :func:`state_log_scale`). It changes every model of one dataset by the same amount,
    so it moves no comparison between them; it only matters next to numbers reported in the other units.
    """
    return float(nll) - float(log_scale)
