"""Where rows run: one interface, two executors.

An executor takes a row function ``fn(job, where) -> result`` and the jobs, runs each job once (retrying a job
whose worker died), calls ``on_result(result)`` as each one ends and returns the results. ``fn`` must be a
module-level function (it is pickled), must never raise for a bad row (it returns ``{"status": "error", ...}``)
and writes its row into the row store itself, so a result that is lost with its process loses nothing that was
written. ``where`` tells the row where it runs (``{"executor", "node_id", "attempt"}``), and the row records it.

* :class:`LocalExecutor` (``--executor local``, the default): rows inline for one job, else one spawned
  process per row, ``jobs`` at a time. A process that dies (killed, out of memory, a crash in native code) fails
  only its own row, which is started again (``retries`` times) and resumes from its training checkpoint.
* :class:`RayExecutor` (``--executor ray``): each row is a Ray task with ``num_cpus`` / ``num_gpus`` (fractions
  allowed); Ray retries a task whose worker or node died, and the retry resumes from the row's checkpoint. The
  run folder and the cache must be on a path every node sees.

A job names its row by ``job.key.row_id`` and its run folder by ``job.out``; while a row runs, its worker keeps
``<out>/running/<row>.json`` (pid, host, node, attempt), removed when the row ends.
"""

from __future__ import annotations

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
    """This machine's cores: inline for ``jobs == 1``, else one spawned process per row, ``jobs`` at a time."""

    name = "local"

    def __init__(self, jobs: int = 1, retries: int = DEFAULT_RETRIES) -> None:
        if jobs < 1 or retries < 0:
            raise TdflowError(f"local executor: need jobs >= 1 and retries >= 0, got {jobs}, {retries}")
        self.jobs, self.retries = int(jobs), int(retries)
        self.node_id = socket.gethostname()

    def run(self, fn: RowFn, jobs: Sequence[Any], on_result: Callable[[Result], None]) -> list[Result]:
        if self.jobs == 1:
            results = []
            for j in jobs:
                results.append(call_row(fn, j, {"executor": self.name, "node_id": self.node_id, "attempt": 0}))
                on_result(results[-1])
            return results
        return self._pool(fn, list(jobs), on_result)

    def _pool(self, fn: RowFn, jobs: list[Any], on_result: Callable[[Result], None]) -> list[Result]:
        # spawn, not fork: forking a process that already runs torch/OpenMP threads can deadlock
        ctx = mp.get_context("spawn")
        queue = deque((i, 0) for i in range(len(jobs)))
        running: dict[int, tuple[int, int, Any, Connection]] = {}  # sentinel -> (job, attempt, process, conn)
        results: list[Result | None] = [None] * len(jobs)
        try:
            while queue or running:
                while queue and len(running) < self.jobs:
                    i, attempt = queue.popleft()
                    recv, send = ctx.Pipe(duplex=False)
                    where = {"executor": self.name, "node_id": self.node_id, "attempt": attempt}
                    proc = ctx.Process(target=_child, args=(fn, jobs[i], where, send), daemon=True)
                    proc.start()
                    send.close()  # the child holds the only writing end: EOF when it dies
                    running[proc.sentinel] = (i, attempt, proc, recv)
                ready = wait([*running, *(c for *_, c in running.values())])
                for sentinel in [s for s, (*_, c) in running.items() if s in ready or c in ready]:
                    i, attempt, proc, conn = running.pop(sentinel)
                    result = None
                    with contextlib.suppress(EOFError, OSError):  # EOF: it died before sending
                        result = conn.recv()
                    conn.close()
                    proc.join()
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
            for _, _, proc, conn in running.values():  # Ctrl-C or an error here: leave no worker behind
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

    ``address``: ``None`` starts a local Ray instance (or uses the one this process already started),
    ``"auto"`` joins the cluster started on this machine with ``ray start``, ``HOST:PORT`` a remote head.
    """

    name = "ray"

    def __init__(self, address: str | None = None, cpus: float = 1.0, gpus: float = 0.0,
                 retries: int = DEFAULT_RETRIES) -> None:
        if cpus <= 0 or gpus < 0 or retries < 0:
            raise TdflowError(f"ray executor: need --cpus-per-row > 0, --gpus-per-row >= 0 and retries >= 0, "
                              f"got {cpus}, {gpus}, {retries}")
        self.address, self.cpus, self.gpus, self.retries = address, float(cpus), float(gpus), int(retries)

    def _init(self) -> tuple[Any, bool]:
        """The ray module, connected; and whether this call connected it (then :meth:`run` disconnects)."""
        try:
            import ray  # optional dependency: `pip install tdflow[ray]`
        except ImportError:
            raise TdflowError("--executor ray needs Ray: pip install 'tdflow[ray]'") from None
        if ray.is_initialized():
            return ray, False
        try:
            # "local": a new instance of its own, even where `ray start` left one this process could join
            ray.init(address=self.address or "local", include_dashboard=False, log_to_driver=True,
                     logging_level=logging.WARNING, configure_logging=True)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise TdflowError(f"--executor ray: cannot reach Ray at {self.address or 'a new local instance'} "
                              f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
        return ray, True

    def run(self, fn: RowFn, jobs: Sequence[Any], on_result: Callable[[Result], None]) -> list[Result]:
        ray, connected = self._init()
        try:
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
        finally:
            if connected:  # a local instance this run started stops with it; a cluster is only left
                ray.shutdown()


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

