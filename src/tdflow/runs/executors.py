"""Where rows run: one interface, two executors.

An executor takes a row function ``fn(job, where) -> result`` and the jobs, runs each job once (retrying a job
whose worker died), calls ``on_result(result)`` as each one ends and returns the results. ``fn`` must be a
module-level function (it is pickled), must never raise for a bad row (it returns ``{"status": "error", ...}``)
and writes its row into the row store itself, so a result that is lost with its process loses nothing that was
written. ``where`` tells the row where it runs (``{"executor", "node_id", "attempt"}``), and the row records it.

* :class:`LocalExecutor` (``--executor local``, the default): rows inline for one job, else one spawned
  process per row, ``jobs`` at a time. A process that dies (killed, out of memory, a crash in native code) fails
  only its own row, which is started again (``retries`` times) and resumes from its training checkpoint. Given
  ``devices`` (the GPUs, :class:`DeviceSlots`), a row takes the least-busy one when it starts and gives it back
  when it ends, and ``where["device"]`` tells the row which: whatever the rows' order and durations, two rows
  share a GPU only when every GPU is busy.
* :class:`RayExecutor` (``--executor ray``): each row is a Ray task with ``num_cpus`` / ``num_gpus`` (fractions
  allowed); Ray retries a task whose worker or node died, and the retry resumes from the row's checkpoint. The
  run folder and the cache must be on a path every node sees.

A job names its row by ``job.key.row_id`` and its run folder by ``job.out``; while a row runs, its worker keeps
``<out>/running/<row>.json`` (pid, host, node, attempt), removed when the row ends.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import multiprocessing as mp
import os
import signal
import socket
import time
from collections import deque
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any, Protocol

from tdflow.errors import TdflowError
from tdflow.runs.jsonio import atomic_write_json, read_json

Result = dict[str, Any]
RowFn = Callable[[Any, dict[str, Any]], Result]
EXECUTORS = ("local", "ray")
DEFAULT_RETRIES = 2


class Executor(Protocol):
    """Runs row jobs; see the module docstring for the contract of ``fn`` and ``on_result``."""

    name: str

    def run(self, fn: RowFn, jobs: Sequence[Any], on_result: Callable[[Result], None]) -> list[Result]:
        ...


def running_marker(job: Any) -> Path:
    return Path(job.out) / "running" / f"{job.key.row_id}.json"


def call_row(fn: RowFn, job: Any, where: dict[str, Any]) -> Result:
    """Run ``fn(job, where)`` in a worker, keeping the row's running marker meanwhile."""
    marker = running_marker(job)
    atomic_write_json(marker, {**where, "pid": os.getpid(), "host": socket.gethostname(),
                               "row_id": job.key.row_id, "since": time.time()})
    try:
        return fn(job, where)
    finally:
        marker.unlink(missing_ok=True)


def _died(job: Any, how: str) -> Result:
    return {"row_id": job.key.row_id, "status": "error", "error": f"its worker died ({how})"}


# ---------------------------------------------------------------------------------------------- local
class DeviceSlots:
    """The devices rows run on, and how many rows run on each now: a starting row takes the least-busy device
    (the first in order among equals), an ending row gives it back.

    Why not row ``i`` on device ``i mod n``: rows end at different times, so by index a new row can land on a
    GPU still busy with a long row while another GPU is idle.
    """

    def __init__(self, devices: Sequence[str]) -> None:
        if not devices:
            raise TdflowError("device slots: need at least one device")
        self.busy: dict[str, int] = dict.fromkeys(devices, 0)  # insertion order: the devices' order

    def take(self) -> str:
        device = min(self.busy, key=self.busy.__getitem__)  # min keeps the first of equals
        self.busy[device] += 1
        return device

    def give(self, device: str) -> None:
        if self.busy.get(device, 0) < 1:
            raise ValueError(f"device slots: {device!r} was not taken")
        self.busy[device] -= 1


def _child(fn: RowFn, job: Any, where: dict[str, Any], conn: Connection) -> None:
    conn.send(call_row(fn, job, where))
    conn.close()


def _exit_reason(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


class LocalExecutor:
    """This machine's cores: inline for ``jobs == 1``, else one spawned process per row, ``jobs`` at a time.

    ``devices``: the GPUs the rows share (e.g. ``("cuda:0", "cuda:1")``); each row runs on the least-busy one at
    its start (:class:`DeviceSlots`), named in its ``where["device"]``. Empty: no ``where["device"]``, the rows
    use their own device.
    """

    name = "local"

    def __init__(self, jobs: int = 1, retries: int = DEFAULT_RETRIES, devices: Sequence[str] = ()) -> None:
        if jobs < 1 or retries < 0:
            raise TdflowError(f"local executor: need jobs >= 1 and retries >= 0, got {jobs}, {retries}")
        self.jobs, self.retries, self.devices = int(jobs), int(retries), tuple(devices)
        self.node_id = socket.gethostname()

    def on_devices(self, devices: Sequence[str]) -> LocalExecutor:
        """The same executor (jobs, retries) with its rows spread over ``devices``."""
        return LocalExecutor(self.jobs, self.retries, devices)

    def _where(self, attempt: int, device: str | None) -> dict[str, Any]:
        where: dict[str, Any] = {"executor": self.name, "node_id": self.node_id, "attempt": attempt}
        if device is not None:
            where["device"] = device
        return where

    def run(self, fn: RowFn, jobs: Sequence[Any], on_result: Callable[[Result], None]) -> list[Result]:
        slots = DeviceSlots(self.devices) if self.devices else None
        if self.jobs == 1:
            results = []
            for j in jobs:
                device = slots.take() if slots else None
                try:
                    results.append(call_row(fn, j, self._where(0, device)))
                finally:
                    if slots and device is not None:
                        slots.give(device)
                on_result(results[-1])
            return results
        return self._pool(fn, list(jobs), on_result, slots)

    def _pool(self, fn: RowFn, jobs: list[Any], on_result: Callable[[Result], None],
              slots: DeviceSlots | None) -> list[Result]:
        # spawn, not fork: forking a process that already runs torch/OpenMP threads can deadlock
        ctx = mp.get_context("spawn")
        queue = deque((i, 0) for i in range(len(jobs)))
        # sentinel -> (job, attempt, process, conn, its device slot or None)
        running: dict[int, tuple[int, int, Any, Connection, str | None]] = {}
        results: list[Result | None] = [None] * len(jobs)
        try:
            while queue or running:
                while queue and len(running) < self.jobs:
                    i, attempt = queue.popleft()
                    device = slots.take() if slots else None
                    recv, send = ctx.Pipe(duplex=False)
                    proc = ctx.Process(target=_child, args=(fn, jobs[i], self._where(attempt, device), send),
                                       daemon=True)
                    proc.start()
                    send.close()  # the child holds the only writing end: EOF when it dies
                    running[proc.sentinel] = (i, attempt, proc, recv, device)
                ready = wait([*running, *(v[3] for v in running.values())])
                for sentinel in [s for s, v in running.items() if s in ready or v[3] in ready]:
                    i, attempt, proc, conn, device = running.pop(sentinel)
                    result = None
                    with contextlib.suppress(EOFError, OSError):  # EOF: it died before sending
                        result = conn.recv()
                    conn.close()
                    proc.join()
                    if slots and device is not None:  # the process is gone: its GPU is free for the next row
                        slots.give(device)
                    if result is None:  # the process died before it could send its result
                        how = _exit_reason(proc.exitcode)
                        if attempt < self.retries:
                            print(f"[retry] {jobs[i].key.row_id}: its worker died ({how}); running it again "
                                  f"(attempt {attempt + 2} of {self.retries + 1}), from its checkpoint", flush=True)
                            running_marker(jobs[i]).unlink(missing_ok=True)
                            queue.append((i, attempt + 1))
                            continue
                        running_marker(jobs[i]).unlink(missing_ok=True)
                        result = _died(jobs[i], f"{how}, {attempt + 1} attempts")
                    results[i] = result
                    on_result(result)
        finally:
            for _, _, proc, conn, _ in running.values():  # Ctrl-C or an error here: leave no worker behind
                proc.kill()
                proc.join()
                conn.close()
        return [r for r in results if r is not None]


# ---------------------------------------------------------------------------------------------- ray
def _ray_row(fn: RowFn, job: Any) -> Result:
    import ray  # optional dependency (the `ray` extra), imported only where Ray runs

    # Ray gives a task no attempt number; a start that finds the running marker of an earlier start of the
    # same row (a worker that died keeps its marker) is a retry of it.
    attempt = int(read_json(running_marker(job)).get("attempt", -1)) + 1
    return call_row(fn, job, {"executor": "ray", "node_id": ray.get_runtime_context().get_node_id(),
                              "attempt": attempt})


class RayExecutor:
    """Each row a Ray task with ``cpus``/``gpus`` per row (fractions allowed) and ``retries`` on worker death.

    ``address``: ``None`` starts a local Ray instance (or uses the one this process is connected to),
    ``"auto"`` joins the cluster started on this machine with ``ray start``, ``HOST:PORT`` a remote head.
    """

    name = "ray"

    def __init__(self, address: str | None = None, cpus: float = 1.0, gpus: float = 0.0,
                 retries: int = DEFAULT_RETRIES) -> None:
        if cpus <= 0 or gpus < 0 or retries < 0:
            raise TdflowError(f"ray executor: need --cpus-per-row > 0, --gpus-per-row >= 0 and retries >= 0, "
                              f"got {cpus}, {gpus}, {retries}")
        self.address, self.cpus, self.gpus, self.retries = address, float(cpus), float(gpus), int(retries)

    def _init(self) -> Any:
        """The ray module, connected. The first :meth:`run` that finds Ray unconnected connects this executor
        to :attr:`address`, and the connection lasts until :meth:`close` (the CLI calls
        :func:`close_executors` as a command ends; failing that, at exit), so a command that runs several
        stages on one executor (``gpi-study``: models, then GHMs, then planner rows) starts a local instance
        once, not once per stage. A connection the caller made (its own ``ray.init``) is used as it is."""
        try:
            import ray  # optional dependency: `pip install tdflow[ray]`
        except ImportError:
            raise TdflowError("--executor ray needs Ray: pip install 'tdflow[ray]'") from None
        if ray.is_initialized():
            return ray
        if self.address is None:
            # Ray runs its workers at niceness 15 by default, so the rows of a local instance (this command's
            # whole work) would yield to everything else on the machine, even to the driver waiting on them.
            # They run at the driver's priority instead, unless the user set RAY_worker_niceness.
            os.environ.setdefault(RAY_NICENESS, str(os.nice(0)))
        try:
            # "local": a new instance of its own, even where `ray start` left one this process could join
            ray.init(address=self.address or "local", include_dashboard=False, log_to_driver=True,
                     logging_level=logging.WARNING, configure_logging=True)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise TdflowError(f"--executor ray: cannot reach Ray at {self.address or 'a new local instance'} "
                              f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
        if not _CONNECTED:
            atexit.register(close_executors)
        _CONNECTED.append(self)
        return ray

    def close(self) -> None:
        """Stop the local instance this executor started (or leave the cluster it joined); nothing if it
        connected nothing. The next :meth:`run` connects again."""
        if self in _CONNECTED:
            _CONNECTED.remove(self)
            import ray  # optional dependency: present, since this executor connected through it

            if ray.is_initialized():
                ray.shutdown()

    def run(self, fn: RowFn, jobs: Sequence[Any], on_result: Callable[[Result], None]) -> list[Result]:
        ray = self._init()
        task = ray.remote(num_cpus=self.cpus, num_gpus=self.gpus, max_retries=self.retries,
                          retry_exceptions=False)(_ray_row)
        refs = {task.remote(fn, j): j for j in jobs}
        results = []
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            job = refs.pop(done[0])
            try:
                result = ray.get(done[0])
            except ray.exceptions.RayError as e:  # retries used up: the worker or its node kept dying
                running_marker(job).unlink(missing_ok=True)
                result = _died(job, f"{type(e).__name__}, {self.retries + 1} attempts")
            results.append(result)
            on_result(result)
        return results


# Ray's variable for its workers' niceness (spelt as Ray's config names are, in lower case).
RAY_NICENESS = "RAY_worker_niceness"

# The Ray executors whose connection is open (at most one: Ray connects a process once).
_CONNECTED: list[RayExecutor] = []


def close_executors() -> None:
    """Close every executor's Ray connection (a command's end; registered at exit too)."""
    for executor in list(_CONNECTED):
        executor.close()


def make_executor(name: str, jobs: int = 1, address: str | None = None, cpus_per_row: float = 1.0,
                  gpus_per_row: float = 0.0, retries: int = DEFAULT_RETRIES) -> LocalExecutor | RayExecutor:
    """The executor ``name`` (``local`` or ``ray``); a Ray flag given to ``local`` is refused (one line)."""
    if name == "local":
        if address is not None or gpus_per_row:
            raise TdflowError("--address and --gpus-per-row need --executor ray")
        return LocalExecutor(jobs, retries)
    if name == "ray":
        return RayExecutor(address, cpus_per_row, gpus_per_row, retries)
    raise TdflowError(f"unknown executor {name!r}; choose from {', '.join(EXECUTORS)}")

