"""``tolerance``: the shaped-indicator used by every DMC and maze reward (worlds.md §1).

Written from the spec's table, not imported from ``dm_control.utils.rewards``, so that the same function
runs element-wise on numpy arrays, Python scalars **and torch tensors** (GHM samples are torch).

``tolerance(x, bounds=(lo, hi), margin=m, sigmoid=σ, value_at_margin=v)`` is 1 inside ``[lo, hi]``;
outside it is ``S_σ(d)`` with ``d`` the distance to the nearer bound in units of ``m`` (``S(0) = 1``,
``S(1) = v``), or 0 when ``m == 0``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from tdflow.errors import TdflowError

SIGMOIDS = (
    "gaussian", "hyperbolic", "long_tail", "reciprocal", "cosine", "linear", "quadratic", "tanh_squared",
)


class _Ops:
    """The handful of element-wise functions ``tolerance`` needs, for one array library."""

    def __init__(self, lib: Any) -> None:
        self.lib = lib
        self.where: Callable[..., Any] = lib.where
        self.exp = lib.exp
        self.cos = lib.cos
        self.cosh = lib.cosh
        self.tanh = lib.tanh
        self.abs = lib.abs


_NP = _Ops(np)


class _MathOps:
    """Python-float versions, for the scalar fast path (one reward per simulator step)."""

    where = staticmethod(lambda c, a, b: a if c else b)
    exp, cos, cosh, tanh, abs = math.exp, math.cos, math.cosh, math.tanh, abs


_MATH = _MathOps()


def _ops_for(x: Any) -> _Ops:
    """numpy ops for numpy / scalars, torch ops for torch tensors (torch is imported only if used)."""
    if type(x).__module__.startswith("torch"):
        # start-up cost: torch is imported only for torch inputs
        import torch

        return _Ops(torch)
    return _NP


def _scale(sigmoid: str, v: float) -> float:
    """The scale ``s`` of the sigmoid family that makes ``S(1) = v`` (worlds.md §1 table)."""
    strict = sigmoid in ("gaussian", "hyperbolic", "long_tail", "reciprocal", "tanh_squared")
    if strict and not 0.0 < v < 1.0:
        raise TdflowError(f"tolerance: value_at_margin must be in (0, 1) for sigmoid {sigmoid!r}, got {v}")
    if not strict and not 0.0 <= v < 1.0:
        raise TdflowError(f"tolerance: value_at_margin must be in [0, 1) for sigmoid {sigmoid!r}, got {v}")
    return {
        "gaussian": lambda: math.sqrt(-2.0 * math.log(v)),
        "hyperbolic": lambda: math.acosh(1.0 / v),
        "long_tail": lambda: math.sqrt(1.0 / v - 1.0),
        "reciprocal": lambda: 1.0 / v - 1.0,
        "cosine": lambda: math.acos(2.0 * v - 1.0) / math.pi,
        "linear": lambda: 1.0 - v,
        "quadratic": lambda: math.sqrt(1.0 - v),
        "tanh_squared": lambda: math.atanh(math.sqrt(1.0 - v)),
    }[sigmoid]()


def _sigmoid(ops: _Ops, sigmoid: str, d: Any, s: float) -> Any:
    """``S_σ(d)`` for ``d >= 0`` (array of any shape)."""
    ds = d * s
    if sigmoid == "gaussian":
        return ops.exp(-0.5 * ds**2)
    if sigmoid == "hyperbolic":
        return 1.0 / ops.cosh(ds)
    if sigmoid == "long_tail":
        return 1.0 / (ds**2 + 1.0)
    if sigmoid == "reciprocal":
        return 1.0 / (ops.abs(ds) + 1.0)
    if sigmoid == "cosine":
        return ops.where(ops.abs(ds) < 1.0, (1.0 + ops.cos(math.pi * ds)) / 2.0, 0.0 * ds)
    if sigmoid == "linear":
        return ops.where(ops.abs(ds) < 1.0, 1.0 - ds, 0.0 * ds)
    if sigmoid == "quadratic":
        return ops.where(ops.abs(ds) < 1.0, 1.0 - ds**2, 0.0 * ds)
    return 1.0 - ops.tanh(ds) ** 2  # tanh_squared


def tolerance(
    x: Any,
    bounds: tuple[float, float] = (0.0, 0.0),
    margin: float = 0.0,
    sigmoid: str = "gaussian",
    value_at_margin: float = 0.1,
) -> Any:
    """Element-wise shaped indicator of ``lo <= x <= hi`` (worlds.md §1).

    Args:
        x: scalar, numpy array or torch tensor of any shape.
        bounds: ``(lo, hi)`` with ``lo <= hi``; either may be infinite.
        margin: ``m >= 0``; the distance at which the value has fallen to ``value_at_margin``.
        sigmoid: one of :data:`SIGMOIDS`.
        value_at_margin: ``v``, the value at distance ``m`` from the bounds.

    Returns:
        Same shape and kind as ``x`` (a Python float for a scalar input).
    """
    lo, hi = float(bounds[0]), float(bounds[1])
    if lo > hi:
        raise TdflowError(f"tolerance: lower bound {lo} exceeds upper bound {hi}")
    if margin < 0:
        raise TdflowError(f"tolerance: margin must be >= 0, got {margin}")
    if sigmoid not in SIGMOIDS:
        raise TdflowError(f"tolerance: unknown sigmoid {sigmoid!r}; choose from {', '.join(SIGMOIDS)}")
    scalar = np.ndim(x) == 0 and not type(x).__module__.startswith("torch")
    if scalar:
        try:  # pure-Python floats: ~20x faster than 0-d arrays; overflow falls back to numpy's inf
            return float(_tolerance(_MATH, float(x), lo, hi, margin, sigmoid, value_at_margin))
        except OverflowError:
            pass
    ops = _ops_for(x)
    with np.errstate(over="ignore"):  # far outside the margin the value underflows to 0, as intended
        value = _tolerance(ops, x, lo, hi, margin, sigmoid, value_at_margin)
    return float(value) if scalar else value


def _tolerance(ops: Any, x: Any, lo: float, hi: float, margin: float, sigmoid: str, v: float) -> Any:
    """``tolerance`` on one array library (arguments already validated)."""
    xa = np.asarray(x, dtype=np.float64) if ops is _NP else x
    in_bounds = (xa >= lo) & (xa <= hi)
    if margin == 0:
        value = ops.where(in_bounds, 1.0 + 0.0 * xa, 0.0 * xa)
    else:
        s = _scale(sigmoid, float(v))
        # Distance to the violated bound, in margins. Inside the bounds it is masked below; the
        # inner where keeps it finite there (x - inf would otherwise give -inf).
        d = ops.where(xa < lo, (lo - xa) / margin, (xa - hi) / margin)
        d = ops.where(in_bounds, 0.0 * xa, d)
        value = ops.where(in_bounds, 1.0 + 0.0 * xa, _sigmoid(ops, sigmoid, d, s))
    return value
