"""flush_denormals: on inside the block, the thread's previous mode after it (also after an exception)."""

from __future__ import annotations

import math

import pytest
import torch

from tdflow.training.precision import flush_denormal_enabled, flush_denormals


def _denormal_reads_as_zero() -> bool:
    return not math.nextafter(0.0, 1.0) > 0.0  # the smallest positive float, a denormal


@pytest.mark.parametrize("start", [False, True])
def test_the_block_flushes_and_the_previous_mode_comes_back(start):
    if not torch.set_flush_denormal(start):
        pytest.skip("this CPU cannot flush denormals (no SSE3)")
    try:
        assert flush_denormal_enabled() is start and _denormal_reads_as_zero() is start
        with flush_denormals():
            assert flush_denormal_enabled() and _denormal_reads_as_zero()
        assert flush_denormal_enabled() is start and _denormal_reads_as_zero() is start
        with pytest.raises(ValueError), flush_denormals():
            raise ValueError("inside")
        assert flush_denormal_enabled() is start
    finally:
        torch.set_flush_denormal(False)


def test_the_commands_leave_the_mode_as_they_found_it():
    """Every long-running entry point that trains with flush-to-zero is wrapped, so none leaks the mode."""
    from tdflow import demo
    from tdflow.bench import accuracy, ogbench
    from tdflow.data import cli as data_cli
    from tdflow.experiments import rows

    seen = []

    @flush_denormals()
    def probe(x):
        seen.append(flush_denormal_enabled())
        return x + 1

    assert probe(1) == 2 and seen == [True] and not flush_denormal_enabled()
    for fn in (demo.run, accuracy.run_recipe, ogbench.run, data_cli.run, rows.run_row):
        assert getattr(fn, "__wrapped__", None) is not None, fn.__qualname__


def test_a_command_that_fails_inside_still_restores_the_mode():
    """``tdflow collect`` refuses a bad --algo after it switched the mode on; the mode is off again after."""
    import argparse

    from tdflow.data import cli as data_cli
    from tdflow.errors import TdflowError

    args = argparse.Namespace(threads=1, domain="maze", algo="oracle-noisy")
    with pytest.raises(TdflowError, match="not for domain maze"):
        data_cli.run(args)
    assert not flush_denormal_enabled()
