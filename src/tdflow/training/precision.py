"""``amp="auto"``: the training precision chosen by the hardware, never hard-coded.

Whether bf16 autocast pays depends on the machine: on a CPU with AMX, bf16 matmuls ran ~8x the fp32 rate
(1,314 against 158 GFLOP/s); on an AVX2-only CPU they ran 66-95x *slower* than fp32 (no native bf16).
:func:`resolve_amp` turns a requested ``TrainConfig.amp`` into the ``"none"`` or ``"bf16"`` that the
Trainer runs:

* ``"none"`` and ``"bf16"`` pass through unchanged (an explicit choice is never second-guessed);
* ``"auto"`` on CUDA is ``"bf16"`` when ``torch.cuda.is_bf16_supported()``, else ``"none"``;
* ``"auto"`` on the CPU times a few 256x256 matmuls in fp32 and in bf16 (:func:`probe_bf16_speedup`, a
  fraction of a second) and picks bf16 only if it is at least :data:`MIN_SPEEDUP` times faster. The
  environment variable ``TDFLOW_AMP_PROBE=bf16|none`` forces the answer without probing.

The answer is cached per device for the process, so repeated trainings probe once; each resolution of
``"auto"`` prints one line (to stderr) saying what it chose and why. See docs/performance.md.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from typing import Any

import torch

from tdflow.errors import TdflowError

AMP_CHOICES = ("none", "bf16", "auto")
RESOLVED = ("none", "bf16")
MIN_SPEEDUP = 1.2
"""bf16 must run the probe's matmuls at least this many times faster than fp32 to be chosen on a CPU."""
PROBE_ENV = "TDFLOW_AMP_PROBE"

# device key -> (resolved amp, the reason) of the first "auto" resolution on that device in this process
_AUTO: dict[str, tuple[str, str]] = {}


def _best_call_seconds(x: torch.Tensor, y: torch.Tensor, budget_s: float, min_repeats: int = 3,
                       max_repeats: int = 20) -> float:
    """Seconds per ``x @ y`` (into a preallocated output): min over repeats, after a warm-up call. A repeat
    loops enough calls for ~1 ms; repeats stop once ``budget_s`` is spent (after ``min_repeats``)."""
    dev = x.device
    out = torch.empty(x.shape[0], y.shape[1], dtype=x.dtype, device=dev)

    def timed(calls: int) -> float:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t0 = time.perf_counter()
        for _ in range(calls):
            torch.mm(x, y, out=out)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        return (time.perf_counter() - t0) / calls

    first = timed(1)  # warm-up (kernel selection, first-touch of the output)
    calls = max(1, min(16, int(1e-3 / max(first, 1e-9))))
    best, spent, repeats = first, 0.0, 0
    while repeats < max_repeats and (repeats < min_repeats or spent < budget_s):
        t = timed(calls)
        best, spent, repeats = min(best, t), spent + t * calls, repeats + 1
    return best


def probe_bf16_speedup(device: torch.device, n: int = 256, budget_s: float = 0.1) -> float:
    """fp32 time / bf16 time of an ``(n x n) @ (n x n)`` matmul on ``device`` (> 1: bf16 is faster).

    On a CPU it runs on one thread (restored afterwards): the ratio is a property of the core's kernels,
    and on a loaded machine two intra-op threads spend most of a small matmul waiting for each other
    (measured here: fp32 at 1.7 GFLOP/s with 2 threads against 92 with 1), which blurs it. On this
    project's AVX2 CPU it measures ~0.01 in ~0.17 s, most of it the slow bf16 calls; tests monkeypatch
    it to force either outcome.
    """
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    seconds = {}
    threads = torch.get_num_threads()
    try:
        if device.type == "cpu":
            torch.set_num_threads(1)
        with torch.no_grad():
            for dtype in (torch.float32, torch.bfloat16):
                seconds[dtype] = _best_call_seconds(a.to(device, dtype), b.to(device, dtype), budget_s)
    finally:
        torch.set_num_threads(threads)
    return seconds[torch.float32] / max(seconds[torch.bfloat16], 1e-12)


def _device_key(device: torch.device) -> str:
    if device.type == "cuda" and device.index is None:
        return f"cuda:{torch.cuda.current_device()}"
    return str(device)


def _decide(device: torch.device) -> tuple[str, str]:
    """The ``"none"``/``"bf16"`` that ``"auto"`` means on ``device``, and why (one clause)."""
    if device.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        name = torch.cuda.get_device_name(device)
        return ("bf16" if ok else "none"), f"CUDA {name} {'supports' if ok else 'does not support'} bf16"
    if device.type != "cpu":
        return "none", f"no bf16 rule for device type {device.type!r}"
    cap = torch.backends.cpu.get_cpu_capability()
    ratio = probe_bf16_speedup(device)
    choice = "bf16" if ratio >= MIN_SPEEDUP else "none"
    return choice, (f"bf16 matmul {ratio:.3g}x the fp32 speed on this CPU, capability {cap}; "
                    f"bf16 needs >= {MIN_SPEEDUP}x")


def _forced() -> str | None:
    value = os.environ.get(PROBE_ENV, "").strip().lower()
    if not value:
        return None
    if value not in RESOLVED:
        raise TdflowError(f"{PROBE_ENV} must be 'bf16' or 'none', got {os.environ[PROBE_ENV]!r}")
    return value


def check_amp(amp: object) -> str:
    """``amp`` if it is one of ``"none"``, ``"bf16"``, ``"auto"``; else a one-line TdflowError."""
    if not isinstance(amp, str) or amp not in AMP_CHOICES:
        raise TdflowError(f"amp must be 'none', 'bf16' or 'auto', got {amp!r}")
    return amp


def resolve_amp(amp: str, device: torch.device, *, announce: bool = True) -> str:
    """The precision to train in, ``"none"`` (fp32) or ``"bf16"`` (autocast), for a requested ``amp``.

    ``"auto"`` is decided once per device and process (module docstring); with ``announce`` each
    resolution of ``"auto"`` prints one line saying what it chose and why.
    """
    check_amp(amp)
    if amp != "auto":
        return amp
    forced = _forced() if device.type == "cpu" else None
    if forced is not None:
        choice, why = forced, f"forced by {PROBE_ENV}={forced}"
    else:
        key = _device_key(device)
        if key not in _AUTO:
            _AUTO[key] = _decide(device)
        choice, why = _AUTO[key]
    if announce:
        chose = "bf16" if choice == "bf16" else "fp32"
        print(f"tdflow: amp=auto -> {chose} ({why})", file=sys.stderr, flush=True)
    return choice


def trained_amp(meta: dict[str, Any]) -> str:
    """The precision a saved GHM (or training checkpoint) was trained in, from its ``meta``: the resolved
    ``amp_resolved`` of a model trained with ``amp="auto"``, else ``train_config["amp"]`` (which is what
    ran for an explicit ``"none"``/``"bf16"``, and for every model saved before ``"auto"`` existed)."""
    return str(meta.get("amp_resolved") or meta.get("train_config", {}).get("amp", "none"))


def trained_config(meta: dict[str, Any]) -> dict[str, Any]:
    """A saved model's ``train_config`` with ``amp`` as it ran (:func:`trained_amp`), for comparisons of what
    was trained (the training fingerprint): ``"auto"`` means different precisions on different machines."""
    return {**meta["train_config"], "amp": trained_amp(meta)}


def flush_denormal_enabled() -> bool:
    """Whether this thread flushes denormals to zero (``torch.set_flush_denormal`` has no getter). The mode sets
    the CPU's FTZ/DAZ flags, which Python's own float arithmetic obeys too: under it half the smallest normal
    float, a denormal, comes out as 0."""
    return not sys.float_info.min * 0.5 > 0.0


@contextlib.contextmanager
def flush_denormals() -> Iterator[None]:
    """Flush denormals to zero inside the block, then put this thread's previous mode back.

    Denormal values in tiny gradients can slow CPU matmuls many-fold, so the long-running commands train in this
    mode. Restoring it matters to a library caller: the mode also changes Python float arithmetic
    (``math.nextafter(0.0, -1.0) < 0.0`` reads False under it), and it would otherwise outlive the call.
    Also a decorator (``@flush_denormals()``, contextlib's generator managers are), entered anew on each call.
    """
    before = flush_denormal_enabled()
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(before)

