"""A 2-node Ray cluster on this machine (a head and a worker node, each ``ray start`` with 1 CPU): a tiny sweep
through ``--address`` runs its rows on both nodes, as the node id recorded in each row shows.

Slow (the nodes take ~25 s to start on 2 busy cores); ``make test-slow`` runs it. The cluster's processes are
found by its own temporary folder and port, and only those are stopped.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tdflow.cli import main

pytest.importorskip("ray")
pytestmark = pytest.mark.slow
RAY = str(Path(sys.executable).with_name("ray"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cluster_pids(temp_dir: str, port: int) -> list[int]:
    """Processes of this cluster only: those whose command line names its temporary folder or its port, and
    their descendants (Ray's agents rename themselves)."""
    parent, mine = {}, set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            parent[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        if temp_dir in cmd or f":{port} " in cmd or cmd.endswith(f":{port}"):
            mine.add(int(entry.name))
    grew = True
    while grew:
        kids = {p for p, pp in parent.items() if pp in mine} - mine
        mine |= kids
        grew = bool(kids)
    return sorted(mine)


def _started(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None


@pytest.fixture()
def two_nodes() -> Iterator[str]:
    temp_dir = tempfile.mkdtemp(prefix="tdray", dir="/tmp")  # short: Ray's socket paths have a length limit
    port = _free_port()
    address = f"127.0.0.1:{port}"
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    try:
        subprocess.run([RAY, "start", "--head", "--num-cpus", "1", "--port", str(port), "--temp-dir", temp_dir,
                        "--include-dashboard=false", "--disable-usage-stats"], check=True, env=env,
                       capture_output=True, timeout=180)
        subprocess.run([RAY, "start", "--address", address, "--num-cpus", "1", "--disable-usage-stats"],
                       check=True, env=env, capture_output=True, timeout=180)
        yield address
    finally:
        # found once, while the tree still links the agents to their raylets; a pid is signalled only while it
        # is still the same process (its start time unchanged)
        pids = {pid: _started(pid) for pid in _cluster_pids(temp_dir, port)}
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pid, started in pids.items():
                if started is not None and _started(pid) == started:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, sig)
            time.sleep(3)


def test_a_sweep_through_address_runs_rows_on_both_nodes(two_nodes: str, tmp_path: Path) -> None:
    import ray

    out = tmp_path / "run"
    t0 = time.monotonic()
    assert main(["run", "table1", "--preset", "tiny", "--tasks", "maze-loop", "--methods", "td-cfm,gan", "--seeds",
                 "1", "--episodes", "1", "--cache", str(tmp_path / "cache"), "--out", str(out),
                 "--executor", "ray", "--address", two_nodes, "--cpus-per-row", "1"]) == 0
    wall = time.monotonic() - t0
    ray.init(address=two_nodes, logging_level="ERROR")
    try:
        nodes = {n["NodeID"] for n in ray.nodes() if n["Alive"]}
    finally:
        ray.shutdown()
    rows = [json.loads(p.read_text()) for p in sorted((out / "rows").glob("*.json"))]
    ran_on = {r["executor"]["node_id"] for r in rows}
    print(f"2-node sweep: {len(rows)} rows in {wall:.1f} s wall, on nodes {sorted(n[:8] for n in ran_on)}")
    assert len(rows) == 2 and len(nodes) == 2 and ran_on == nodes  # one row on each 1-CPU node
