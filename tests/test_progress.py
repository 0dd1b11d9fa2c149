"""Progress: a tqdm bar on a terminal, else one plain line every interval (never carriage returns in a log)."""

from __future__ import annotations

import io

import numpy as np
import pytest

from tdflow.progress import StatusLine, progress_bar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_terminal_gets_a_tqdm_bar() -> None:
    from tqdm.auto import tqdm

    bar = progress_bar(range(3), file=_Terminal(), desc="x")
    assert isinstance(bar, tqdm)
    assert list(bar) == [0, 1, 2]


def test_a_log_gets_periodic_status_lines() -> None:
    log = io.StringIO()
    bar = progress_bar(range(5), file=log, desc="collect maze", unit="step", interval=0.0, mininterval=1.0)
    assert isinstance(bar, StatusLine)
    assert list(bar) == [0, 1, 2, 3, 4]
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and len(lines) == 6  # one per update at interval 0, and the last
    assert lines[0].startswith("collect maze: 1/5 step (20%), ") and "elapsed" in lines[0] and "left" in lines[0]
    assert lines[-1].startswith("collect maze: 5/5 step (100%)") and lines[-1].endswith("(done)")


def test_status_line_interval_postfix_and_disable(monkeypatch: pytest.MonkeyPatch) -> None:
    log = io.StringIO()
    monkeypatch.setenv("TDFLOW_PROGRESS_INTERVAL", "3600")
    with progress_bar(total=100, file=log, desc="td2-cfm", initial=10) as bar:
        for _ in range(90):
            bar.update(1)
        bar.set_postfix(loss="0.01", sps="5.0")
    assert log.getvalue().splitlines() == [log.getvalue().splitlines()[-1]]  # only the last line within the hour
    assert log.getvalue().startswith("td2-cfm: 100/100 it (100%)") and "loss=0.01, sps=5.0" in log.getvalue()
    quiet = io.StringIO()
    list(progress_bar(range(4), file=quiet, disable=True, interval=0.0))
    list(progress_bar(range(4), file=_Terminal(), disable=True))
    assert quiet.getvalue() == ""
    with pytest.raises(TypeError, match="unexpected arguments"):
        progress_bar(range(2), file=io.StringIO(), colour_me="red")


def test_library_loops_print_status_lines_to_a_captured_stderr(capsys: pytest.CaptureFixture[str],
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    from tdflow.eval.emd import batched_emd

    monkeypatch.setenv("TDFLOW_PROGRESS_INTERVAL", "1e-9")
    x = np.random.default_rng(0).normal(size=(3, 8, 2))
    batched_emd(x, x + 1.0, "sqeuclidean", progress=True)
    err = capsys.readouterr().err
    assert "\r" not in err and err.splitlines()[-1].startswith("emd (sqeuclidean): 3/3 it (100%)")
