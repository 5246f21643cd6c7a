"""Distributed solving: the executors, the shard arithmetic (in-process, no Ray needed) and, on a
2-node Ray cluster bound to 127.0.0.1, ddlm and STBA iteration by iteration against the local
solves, and solves that lose a worker (SIGKILL) mid-solve.

Tolerance 1e-9 relative on the cost of every iteration: the distributed runs add the same
terms in another order (per shard, then across shards), which moves the costs by ~1e-12 over
these few iterations; a wrong reduction or a lost piece of the normal equations moves them by
far more than 1e-9 (a step changes the cost by 1e-2 relative or more here).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

from sbax.ba import problem_from_scene
from sbax.clustering import ClusteringOptions, StochasticClusteringOptions
from sbax.decomposition import DecompositionOptions
from sbax.distributed.stba import (
    PartitionedStbaDriver,
    build_distributed_stba,
    camera_partition,
    make_shards,
    refine_labels,
)
from sbax.evaluator import Evaluator, EvaluatorOptions
from sbax.io.formats import load_scene
from sbax.minimizers import TrustRegionMinimizer, TrustRegionOptions
from sbax.minimizers.stba import StbaOptions
from sbax.solver import ExecutionOptions, SolverOptions, solve
from tests.conftest import LADYBUG_SUBSET, REPO, TINY, require

RTOL = 1e-9


@pytest.fixture(scope="module")
def problem():
    return problem_from_scene(load_scene(require(LADYBUG_SUBSET)))


def stba_options(max_iterations=6, model="full", **execution):
    return SolverOptions(method="stba", trust_region=TrustRegionOptions(max_num_iterations=max_iterations),
                         clustering=ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=10)),
                         # the sharded solve takes the paper's split step; float64 cluster matrices, since the
                         # shards' arithmetic is held to the local solve's to RTOL, and float32 storage turns a
                         # last-bit difference of a Jacobian entry into a float32 rounding (measured 2.7e-7 after
                         # 6 iterations; float32 itself: tests/linear_solvers/test_cluster_schur.py), and float64
                         # Jacobian storage (STBA's default where it clusters is float32) for the same reason
                         stba=StbaOptions(model=model, coarse_vectors=None, cluster_precision="float64"),
                         evaluator=EvaluatorOptions(jacobian_dtype=torch.float64),
                         execution=ExecutionOptions(**execution))


def ddlm_options(**execution):
    return SolverOptions(method="ddlm", decomposition=DecompositionOptions(num_clusters=5, max_num_epochs=3),
                         execution=ExecutionOptions(**execution))


def run_loop(problem, options, evaluator, solver, driver, callbacks=()):
    costs = []
    minimizer = TrustRegionMinimizer(problem, evaluator, solver, options.trust_region,
                                     [lambda r: costs.append(r.cost), *callbacks],
                                     driver.before_iteration, components={"clustering": driver})
    _, summary = minimizer.minimize(problem.values())
    return costs, summary


def partitioned_local_stba(problem, options, shard_of_camera):
    """The reference: local STBA (one process, the whole Jacobian) on clusterings cut at the shards."""
    driver = PartitionedStbaDriver(problem, options.clustering, options.stba, options.linear_solver, shard_of_camera)
    return run_loop(problem, options, Evaluator(problem, options.evaluator), driver.solver, driver)


def assert_same_costs(got, want):
    assert len(got) == len(want), (got, want)
    got, want = np.array(got), np.array(want)
    assert np.all(np.abs(got - want) <= RTOL * want), np.abs(got - want) / want


# -- without Ray -----------------------------------------------------------------------------
def test_core_never_imports_ray():
    code = ("import sys, sbax.solver, sbax.cli, sbax.execution, sbax.decomposition, sbax.minimizers.stba; "
            "assert 'ray' not in sys.modules, 'the core imported ray'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_missing_ray_is_a_clear_error_only_when_asked(monkeypatch):
    from sbax.plans import make_executor

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    make_executor("local", num_workers=2).close()  # no ray needed
    with pytest.raises(RuntimeError, match="needs the 'ray' package"):
        make_executor("ray", num_workers=2)


def test_camera_partition_is_balanced_and_refined_clusters_stay_inside_shards(problem):
    rg = problem.residual_groups[0]
    cam, pt = rg.indices[0].numpy(), rg.indices[1].numpy()
    m = problem.parameter_groups["cameras"].num_blocks
    shard = camera_partition(cam, pt, m, 3, seed=0)
    assert sorted(np.unique(shard).tolist()) == [0, 1, 2]
    load = np.bincount(shard[cam], minlength=3)
    assert load.max() <= 1.25 * load.mean(), load
    labels = np.random.default_rng(1).integers(0, 7, m)
    refined = refine_labels(labels, shard)
    assert refined.min() == 0 and np.unique(refined).size == refined.max() + 1
    for k in np.unique(refined):
        members = refined == k
        assert np.unique(shard[members]).size == 1  # inside one shard
        assert np.unique(labels[members]).size == 1  # inside one original cluster
    # Shards: every observation once, every camera in one shard, point ids as the observations say.
    shards, datas = make_shards(problem, shard)
    assert sum(s.num_observations for s in shards) == cam.size
    assert np.array_equal(np.sort(np.concatenate([s.cameras for s in shards])), np.arange(m))
    for s, d in zip(shards, datas):
        assert set(np.unique(s.points[d.point_index]).tolist()) == set(np.unique(pt[np.isin(cam, s.cameras)]).tolist())


@pytest.mark.parametrize("model", ["full", "split"])
def test_sharded_stba_in_process_equals_partitioned_local_stba(problem, model):
    """The shard arithmetic (no Ray): 3 in-process shards against the local solve on the same clusterings."""
    options = stba_options(max_iterations=6, model=model)
    parts = build_distributed_stba(problem, options, 3, backend="local")
    got, summary = run_loop(problem, options, parts.evaluator, parts.solver, parts.driver)
    want, _ = partitioned_local_stba(problem, options, parts.shard_of_camera)
    assert summary.num_iterations == 6
    assert got[-1] < 0.05 * got[0]
    assert_same_costs(got, want)


def test_sharded_stba_reads_float32_storage(problem):
    """With float32 Jacobian storage the shards' cluster kernels read the float32 blocks (no float64
    copy): 3 in-process shards follow the local solve on the same clusterings. To 1e-6, not RTOL: a
    last-bit difference of a shard's float64 Jacobian entry can round to the other float32 neighbour."""
    from dataclasses import replace

    options = replace(stba_options(max_iterations=4), evaluator=EvaluatorOptions(jacobian_dtype=torch.float32))
    parts = build_distributed_stba(problem, options, 3, backend="local")
    got, summary = run_loop(problem, options, parts.evaluator, parts.solver, parts.driver)
    want, _ = partitioned_local_stba(problem, options, parts.shard_of_camera)
    assert summary.num_iterations == 4 and got[-1] < 0.05 * got[0]
    assert len(got) == len(want)
    assert np.all(np.abs(np.array(got) - np.array(want)) <= 1e-6 * np.array(want)), (got, want)


def test_one_shard_is_local_stba(problem):
    options = stba_options(max_iterations=5)
    parts = build_distributed_stba(problem, options, 1, backend="local")
    got, _ = run_loop(problem, options, parts.evaluator, parts.solver, parts.driver)
    want = []
    solve(problem, options, callbacks=[lambda r: want.append(r.cost)])
    assert_same_costs(got, want)


def test_sharded_stba_refuses_dogleg(problem):
    options = stba_options()
    from dataclasses import replace

    options = replace(options, trust_region=replace(options.trust_region, strategy="dogleg"))
    with pytest.raises(ValueError, match="Levenberg"):
        build_distributed_stba(problem, options, 2, backend="local")


# -- Ray --------------------------------------------------------------------------------------
def import_ray_or_skip():
    """``ray`` with sbax's Ray environment set first (Ray reads it on import: 127.0.0.1 stays loopback)."""
    from sbax.distributed.runtime import RAY_ENVIRONMENT, import_ray

    for key, value in RAY_ENVIRONMENT.items():
        os.environ.setdefault(key, value)
    pytest.importorskip("ray")
    return import_ray()  # also when another test module imported ray before the variables were set


@pytest.mark.ray
def test_executor_without_address_starts_and_stops_its_own_local_ray():
    """--executor ray without --address: a Ray of num_workers CPUs on 127.0.0.1, gone after close()."""
    from sbax.distributed import RayExecutor

    ray = import_ray_or_skip()
    assert not ray.is_initialized()
    with RayExecutor(num_workers=2) as ex:
        assert ex.num_workers == 2
        assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.1"]
        assert ex.map(abs, [-3, 2, -1]) == [3, 2, 1]
    assert not ray.is_initialized()


# -- on a 2-node Ray cluster -----------------------------------------------------------------
@pytest.fixture(scope="module")
def cluster():
    """Two Ray nodes of one CPU each on 127.0.0.1, shut down after the module's tests."""
    ray = import_ray_or_skip()
    from ray.cluster_utils import Cluster

    node = dict(num_cpus=1, node_ip_address="127.0.0.1", object_store_memory=200 * 2**20)
    c = Cluster(initialize_head=True, head_node_args=dict(node, include_dashboard=False))
    try:
        c.add_node(**node)
        c.wait_for_nodes()
        assert c.address.startswith("127.0.0.1:"), c.address
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()


@pytest.fixture(scope="module")
def connected(cluster):
    """This process connected to the cluster once for the tests below, so that they share its
    worker processes (a new connection is a new job with new workers)."""
    import ray

    from sbax.distributed.runtime import connect

    assert connect(cluster.address)
    try:
        yield cluster
    finally:
        ray.shutdown()


def raylet_pids(cluster) -> set[int]:
    nodes = [cluster.head_node, *cluster.worker_nodes]
    return {info.process.pid for n in nodes for info in n.all_processes["raylet"]}


def _parent(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def workers_running(title: str, raylets: set[int]) -> list[int]:
    """Pids of this cluster's worker processes whose title (cmdline) starts with ``title``."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                if not f.read().startswith(title.encode()):
                    continue
            pid, hops = int(entry), 0
            while pid > 1 and hops < 4 and pid not in raylets:
                pid, hops = _parent(pid), hops + 1
            if pid in raylets:
                out.append(int(entry))
        except (OSError, ValueError):
            continue
    return out


@pytest.mark.ray
def test_ray_executor_maps_in_order_and_stops_only_what_it_started(cluster):
    import ray

    from sbax.distributed import RayExecutor

    tasks = [torch.arange(k, dtype=torch.float64) for k in range(1, 7)]
    with RayExecutor(address=cluster.address) as ex:
        assert ex.num_workers == 2  # the cluster's CPUs
        out = ex.map(torch.sum, tasks)
        assert [float(o) for o in out] == [k * (k - 1) / 2 for k in range(1, 7)]
        assert all(isinstance(o, torch.Tensor) for o in out)
    assert not ray.is_initialized()  # it connected, so it disconnected


@pytest.mark.ray
def test_ddlm_on_ray_equals_local(connected, problem):
    want = []
    solve(problem, ddlm_options(), callbacks=[lambda r: want.append(r.cost)])
    got = []
    _, summary = solve(problem, ddlm_options(executor="ray", address=connected.address),
                       callbacks=[lambda r: got.append(r.cost)])
    assert summary.num_iterations == 3
    assert got[-1] < 0.05 * got[0]
    assert_same_costs(got, want)
    import ray

    assert ray.is_initialized()  # the executor did not connect, so it left the connection alone


@pytest.mark.ray
def test_stba_on_ray_equals_partitioned_local_stba(connected, problem):
    """solve(method="stba", executor="ray"): the observations on one shard actor per node."""
    options = stba_options(max_iterations=6, executor="ray", address=connected.address)
    got = []
    _, summary = solve(problem, options, callbacks=[lambda r: got.append(r.cost)])
    assert summary.options_used["num_shards"] == 2 and summary.options_used["executor"] == "ray"
    assert summary.num_iterations == 6
    rg = problem.residual_groups[0]
    shard_of_camera = camera_partition(rg.indices[0].numpy(), rg.indices[1].numpy(),
                                       problem.parameter_groups["cameras"].num_blocks, 2, seed=options.seed)
    want, _ = partitioned_local_stba(problem, options, shard_of_camera)
    assert_same_costs(got, want)


@pytest.mark.ray
def test_stba_survives_a_killed_shard_actor(connected, problem):
    """SIGKILL one shard actor after iteration 2: Ray restarts it, it re-linearises from the
    values the call carries, and every later iteration has the cost of the undisturbed solve."""
    from sbax.distributed import RayExecutor

    options = stba_options(max_iterations=6, executor="ray", address=connected.address)
    killed = []
    with RayExecutor(address=connected.address) as ex:
        parts = build_distributed_stba(problem, options, ex.num_workers)
        try:
            assert len(set(parts.backend.nodes())) == 2  # one shard actor on each node
            before = parts.backend.pids()

            def kill(record):
                if record.iteration == 2:
                    os.kill(before[1], signal.SIGKILL)
                    killed.append(before[1])

            got, summary = run_loop(problem, options, parts.evaluator, parts.solver, parts.driver, [kill])
            after = parts.backend.pids()
        finally:
            parts.close()
    assert killed and after[1] != before[1] and after[0] == before[0]  # replaced; the other untouched
    assert summary.num_iterations == 6
    want, _ = partitioned_local_stba(problem, options, parts.shard_of_camera)
    assert_same_costs(got, want)


@pytest.mark.ray
def test_ddlm_survives_a_worker_killed_mid_task(connected, problem):
    """A watcher SIGKILLs the first worker it finds running a sub-problem (``ray::_run_task``):
    Ray runs that task again on a new worker and the solve ends as the undisturbed one."""
    want = []
    solve(problem, ddlm_options(), callbacks=[lambda r: want.append(r.cost)])
    raylets = raylet_pids(connected)
    killed, stop = [], threading.Event()

    def watch():
        while not stop.is_set() and not killed:
            for pid in workers_running("ray::_run_task", raylets):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                break
            time.sleep(0.001)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    got = []
    try:
        _, summary = solve(problem, ddlm_options(executor="ray", address=connected.address),
                           callbacks=[lambda r: got.append(r.cost)])
    finally:
        stop.set()
        watcher.join()
    assert killed, "the watcher found no running sub-problem to kill"
    assert summary.num_iterations == 3
    assert_same_costs(got, want)


# -- nothing hangs: workers that never start, tasks that never end, workers that die ----------
def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sbax(args, cwd, env=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "sbax.cli", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def _error_lines(stderr: str) -> list[str]:
    """sbax's own lines of stderr (Ray's native log lines start with '[' and its INFO lines with a date)."""
    return [line for line in stderr.splitlines() if line.startswith("sbax: error")]


def test_unreachable_ray_address_is_one_line_not_a_hang(tmp_path):
    """ray.init retries an address that does not answer for ever; sbax checks it first."""
    pytest.importorskip("ray")
    scene = require(TINY[0] if TINY else LADYBUG_SUBSET)
    port = _free_port()
    started = time.perf_counter()
    proc = _sbax(["solve", str(scene), "--method", "ddlm", "--executor", "ray", "--address", f"127.0.0.1:{port}",
                  "--start-timeout", "5", "--output", "out.txt"], tmp_path)
    assert time.perf_counter() - started < 60
    assert proc.returncode == 1, proc.stderr
    assert _error_lines(proc.stderr) == [
        f"sbax: error: --address 127.0.0.1:{port}: no Ray cluster answers there "
        "(Connection refused, --start-timeout 5 s); start one with 'ray start --head' or drop --address"], proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "out.txt").exists()


@pytest.mark.ray
def test_ray_workers_that_die_at_start_are_one_line_not_a_hang(tmp_path):
    """Every Ray worker process exits as it starts (a sitecustomize that sees Ray's worker
    script): ``sbax solve --executor ray`` ends after --start-timeout with one line, status 1,
    and writes nothing; its local Ray is gone."""
    import_ray_or_skip()
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text("import os, sys\n"
                                           "if any('default_worker' in a for a in sys.argv):\n    os._exit(3)\n")
    env = {**os.environ,
           "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    scene = require(TINY[0] if TINY else LADYBUG_SUBSET)
    started = time.perf_counter()
    proc = _sbax(["solve", str(scene), "--method", "ddlm", "--executor", "ray", "--workers", "1", "--start-timeout",
                  "8", "--output", "out.txt"], tmp_path, env=env)
    assert time.perf_counter() - started < 90
    assert proc.returncode == 1, proc.stderr
    lines = _error_lines(proc.stderr)
    assert len(lines) == 1 and lines[0].startswith(
        "sbax: error: --executor ray: no Ray worker started within 8 s (--start-timeout): "
        "their processes die at start"), proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "out.txt").exists()


@pytest.mark.ray
def test_ray_task_past_its_timeout_and_a_worker_that_dies_are_clear_errors(connected):
    """A task that sleeps past task_timeout_s, and one that kills its own worker (os._exit) on
    every try: an ExecutionError each, naming what happened, instead of ray.get waiting for ever."""
    from sbax.distributed import RayExecutor
    from sbax.errors import ExecutionError

    ray = import_ray_or_skip()
    with RayExecutor(address=connected.address, max_retries=1, task_timeout_s=2.0) as ex:
        started = time.perf_counter()
        with pytest.raises(ExecutionError,
                           match=r"^--executor ray: a task of sleep: 1 of 1 tasks did not finish within 2 s "
                                 r"\(--task-timeout\)"):
            ex.map(time.sleep, [60.0])
        assert time.perf_counter() - started < 20
        ex.task_timeout_s = 60.0
        with pytest.raises(ExecutionError,
                           match=r"^--executor ray: a task of _exit failed: its Ray worker died .*, also on its 1 "
                                 r"retry \("):
            ex.map(os._exit, [3])
        assert ex.map(abs, [-2]) == [2]  # the executor still works after both
    assert ray.is_initialized()  # it did not connect, so it left the connection alone


def test_timeouts_are_validated():
    with pytest.raises(ValueError, match="start_timeout_s must be finite and > 0"):
        ExecutionOptions(start_timeout_s=float("nan")).validate()
    with pytest.raises(ValueError, match="task_timeout_s must be finite and > 0"):
        ExecutionOptions(task_timeout_s=0.0).validate()
    ExecutionOptions(task_timeout_s=None).validate()
