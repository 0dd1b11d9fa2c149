"""GPUs per worker, not per row index: a row takes the least-busy device when it starts and gives it back when it
ends, so two rows that run at the same time never share a GPU while another is idle, whatever the rows' order
and durations. No CUDA needed: the devices are names the rows only record.

(This module imports only the executors, so the spawned workers that unpickle its row function start fast.)
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tdflow.runs.executors import DeviceSlots, LocalExecutor

DEVICES = ("cuda:0", "cuda:1")


@dataclass(frozen=True)
class Key:
    row_id: str


@dataclass(frozen=True)
class Job:
    key: Key
    out: str
    wait_for: str | None = None  # a long row: runs until this file exists (the short rows are done)
    done_flag: str | None = None  # a short row: writes this file when it ends


def sleepy_row(job: Job, where: dict[str, Any]) -> dict[str, Any]:
    """A row function (module level: it is pickled) that records where and when it ran."""
    t0 = time.time()
    if job.wait_for is not None:
        deadline = t0 + 240.0
        while not Path(job.wait_for).exists() and time.time() < deadline:
            time.sleep(0.02)
    else:
        time.sleep(0.05)
    t1 = time.time()
    if job.done_flag is not None:
        Path(job.done_flag).write_text("done")
    return {"row_id": job.key.row_id, "status": "done", "device": where.get("device"), "t0": t0, "t1": t1}


def test_slots_give_the_least_busy_device_and_take_it_back() -> None:
    slots = DeviceSlots(DEVICES)
    a, b = slots.take(), slots.take()
    assert (a, b) == ("cuda:0", "cuda:1")
    assert slots.take() == "cuda:0"  # both busy: the first of the least busy, shared evenly
    slots.give("cuda:1")
    assert slots.take() == "cuda:1"  # a freed GPU is taken before a busy one, whatever its index
    with pytest.raises(ValueError, match="was not taken"):
        DeviceSlots(DEVICES).give("cuda:0")


def test_concurrent_rows_never_share_a_gpu(tmp_path: Path) -> None:
    """Row 0 runs until the short rows 1..3 are all done; by row index (i mod 2) row 2 would land on row 0's GPU
    while row 0 still runs. With slots every short row takes the GPU row 0 leaves free."""
    flag = str(tmp_path / "short-rows-done")
    jobs = [Job(Key("long"), str(tmp_path), wait_for=flag)]
    jobs += [Job(Key(f"short{i}"), str(tmp_path), done_flag=flag if i == 3 else None) for i in (1, 2, 3)]
    results = LocalExecutor(jobs=2, retries=0, devices=DEVICES).run(sleepy_row, jobs, lambda r: None)
    got = {r["row_id"]: r for r in results}
    assert set(got) == {"long", "short1", "short2", "short3"}
    assert got["long"]["device"] == "cuda:0"
    assert [got[f"short{i}"]["device"] for i in (1, 2, 3)] == ["cuda:1"] * 3
    rows = list(got.values())
    for i, a in enumerate(rows):
        for b in rows[i + 1:]:
            if a["t0"] < b["t1"] and b["t0"] < a["t1"]:  # ran at the same time
                assert a["device"] != b["device"], (a, b)


def test_inline_rows_reuse_the_first_gpu_and_no_devices_means_none(tmp_path: Path) -> None:
    jobs = [Job(Key(f"r{i}"), str(tmp_path)) for i in range(3)]
    assert [r["device"] for r in LocalExecutor(1, devices=DEVICES).run(sleepy_row, jobs, lambda r: None)] == \
        ["cuda:0"] * 3  # one row at a time: each finds the first GPU free again
    assert [r["device"] for r in LocalExecutor(1).run(sleepy_row, jobs, lambda r: None)] == [None] * 3
    assert LocalExecutor(3, 1).on_devices(DEVICES).devices == DEVICES
