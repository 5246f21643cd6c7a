#!/usr/bin/env python
"""Runs one ``sbax solve ... --executor ray`` on a 2-node Ray cluster on this machine and
reports the peak memory of every node (for BENCHMARKS.md).

    .venv/bin/python scripts/ray_two_node_run.py --cpus-per-node 1 --object-store-mb 2000 \\
        --json out.json -- PROBLEM.txt --method ddlm --max-epochs 3

The two nodes (``ray.cluster_utils.Cluster``, bound to 127.0.0.1) are started here and shut
down here, whatever happens; the solve runs as a child process with ``--address`` added. Every
second the script reads VmRSS and VmHWM of every process of each node (its raylet and the
raylet's descendants; the head node also the GCS) from /proc. Per node it reports the peak of
the summed VmRSS over the samples (shared object-store pages count once per process that maps
them, so this is an upper bound on the node's use) and the largest single-process VmHWM.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _status(pid: int) -> dict[str, int]:
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("VmRSS:", "VmHWM:")):
                    key, value = line.split(":")
                    out[key] = int(value.split()[0])  # kB
    except OSError:
        pass
    return out


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(entry))
    return kids


def _tree(root: int, kids: dict[int, list[int]]) -> list[int]:
    out, stack = [], [root]
    while stack:
        pid = stack.pop()
        out.append(pid)
        stack.extend(kids.get(pid, []))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cpus-per-node", type=int, default=1)
    ap.add_argument("--object-store-mb", type=int, default=2000)
    ap.add_argument("--json", help="write the measurements here")
    ap.add_argument("solve_args", nargs=argparse.REMAINDER, help="-- then the arguments of sbax solve")
    args = ap.parse_args()
    solve_args = args.solve_args[1:] if args.solve_args[:1] == ["--"] else args.solve_args

    sys.path.insert(0, str(REPO / "src"))
    from sbax.distributed.runtime import RAY_ENVIRONMENT

    for key, value in RAY_ENVIRONMENT.items():  # before ray is imported
        os.environ.setdefault(key, value)
    from ray.cluster_utils import Cluster

    node = dict(num_cpus=args.cpus_per_node, node_ip_address="127.0.0.1", object_store_memory=args.object_store_mb * 2**20)
    cluster = Cluster(initialize_head=True, head_node_args=dict(node, include_dashboard=False))
    peaks = {"head": {"rss_sum_kb": 0, "max_hwm_kb": 0}, "worker": {"rss_sum_kb": 0, "max_hwm_kb": 0}}
    stop = threading.Event()
    try:
        cluster.add_node(**node)
        cluster.wait_for_nodes()
        roots = {"head": [p.process.pid for key in ("raylet", "gcs_server") for p in cluster.head_node.all_processes.get(key, [])],
                 "worker": [p.process.pid for n in cluster.worker_nodes for p in n.all_processes["raylet"]]}

        def sample():
            while not stop.is_set():
                kids = _children()
                for name, rs in roots.items():
                    pids = {p for r in rs for p in _tree(r, kids)}
                    stats = [_status(p) for p in pids]
                    peaks[name]["rss_sum_kb"] = max(peaks[name]["rss_sum_kb"], sum(s.get("VmRSS", 0) for s in stats))
                    peaks[name]["max_hwm_kb"] = max([peaks[name]["max_hwm_kb"], *(s.get("VmHWM", 0) for s in stats)])
                stop.wait(1.0)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        cmd = [str(REPO / ".venv" / "bin" / "sbax"), "solve", *solve_args, "--executor", "ray", "--address", cluster.address]
        print("running:", " ".join(cmd), flush=True)
        start = time.perf_counter()
        driver = subprocess.run(["/usr/bin/time", "-v", *cmd], stderr=subprocess.PIPE, text=True)
        wall = time.perf_counter() - start
        sys.stderr.write(driver.stderr[-4000:])
        driver_kb = next((int(line.split(":")[1]) for line in driver.stderr.splitlines()
                          if "Maximum resident set size" in line), 0)
    finally:
        stop.set()
        cluster.shutdown()
    result = {"returncode": driver.returncode, "wall_s": wall, "driver_peak_rss_mb": driver_kb / 1024,
              **{f"{name}_node_peak_rss_sum_mb": p["rss_sum_kb"] / 1024 for name, p in peaks.items()},
              **{f"{name}_node_max_process_hwm_mb": p["max_hwm_kb"] / 1024 for name, p in peaks.items()},
              "command": " ".join(["sbax", "solve", *solve_args, "--executor", "ray", "--address", "<2-node cluster>"])}
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return driver.returncode


if __name__ == "__main__":
    sys.exit(main())
