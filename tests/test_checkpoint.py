"""Checkpoint and resume: the loop continued from a saved TrustRegionState ends where the
unbroken solve ends (bit for bit on CPU), through the file format too; a solve killed with
SIGKILL and resumed from its checkpoint matches the unbroken run; Ctrl-C keeps the best point."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from sbax.ba import problem_from_scene
from sbax.checkpoint import Checkpointer, problem_fingerprint, read_checkpoint, write_checkpoint
from sbax.errors import SbaxInputError
from sbax.minimizers import TrustRegionOptions
from sbax.minimizers.state import TrustRegionState
from sbax.solver import SolverOptions, solve
from sbax.summary import TerminationType
from sbax.synth import SceneKind, SynthSpec, generate_scene, perturb_scene
from tests.conftest import LADYBUG_SUBSET, require


@pytest.fixture(scope="module")
def scene():
    truth = generate_scene(SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=30, num_points=1500, seed=3,
                                     num_landmarks=3))
    return perturb_scene(truth, point_sigma=0.05, camera_sigma=0.05, rotation_sigma=0.002, seed=1)


def _options(method: str) -> SolverOptions:
    return SolverOptions(method=method,
                         trust_region=TrustRegionOptions(max_num_iterations=10, function_tolerance=1e-12))


def _copy(state: TrustRegionState) -> TrustRegionState:
    return TrustRegionState.from_dict(state.to_dict())


@pytest.mark.parametrize("method", ["lm", "dogleg", "stba"])
def test_resume_from_a_saved_state_gives_the_unbroken_result(scene, method, tmp_path):
    """Resumed from the state at the top of several iterations (through write/read_checkpoint
    for one of them), every solve ends with the same values, cost and iteration records."""
    states: list[TrustRegionState] = []
    opts = _options(method)
    values, summary = solve(problem_from_scene(scene), opts, state_callbacks=[lambda s: states.append(_copy(s))])
    assert summary.num_iterations >= 6 and summary.usable
    assert [s.iteration for s in states] == list(range(len(states)))
    picks = {1, len(states) // 2, len(states) - 1}
    if method == "dogleg":  # a state right after a rejected step: the Gauss–Newton step is reused
        reused = [s.iteration for s in states if s.strategy["reuse"]]
        assert reused, "the dog-leg run should reject a step"
        picks.add(reused[0])
    if method == "stba":
        assert states[-1].components["clustering"]["labels"] is not None
    problem = problem_from_scene(scene)
    fingerprint = problem_fingerprint(problem, opts.given())
    for k in sorted(picks):
        state = states[k]
        if k == len(states) // 2:
            write_checkpoint(tmp_path / "ck", state, fingerprint)
            state = read_checkpoint(tmp_path / "ck", fingerprint)
        resumed, rsummary = solve(problem_from_scene(scene), opts, resume=state)
        assert rsummary.final_cost == summary.final_cost, (method, k)
        assert all(torch.equal(resumed[n], values[n]) for n in values), (method, k)
        assert rsummary.termination_type == summary.termination_type
        assert [it.cost for it in rsummary.iterations] == [it.cost for it in summary.iterations]
        assert rsummary.initial_cost == summary.initial_cost


def test_checkpointer_writes_every_n_and_the_last_state(scene, tmp_path):
    opts = _options("lm")
    problem = problem_from_scene(scene)
    fp = problem_fingerprint(problem, opts.given())
    seen: list[int] = []
    ck = Checkpointer(tmp_path / "ck", fp, every=3)
    _, summary = solve(problem, opts, state_callbacks=[ck, lambda s: seen.append(s.iteration)])
    ck.close()
    assert ck.num_written == len([i for i in seen if i % 3 == 0]) + (0 if seen[-1] % 3 == 0 else 1)
    state = read_checkpoint(tmp_path / "ck", fp)
    assert state.iteration == seen[-1]
    info = json.loads((tmp_path / "ck" / "checkpoint.json").read_text())
    assert info["iteration"] == seen[-1] and info["cost"] == state.cost
    assert not [p for p in (tmp_path / "ck").iterdir() if p.name.endswith(".tmp")], "no temporary file is left"


def test_checkpoint_of_another_solve_or_a_damaged_file_is_refused(scene, tmp_path):
    opts = _options("lm")
    problem = problem_from_scene(scene)
    fp = problem_fingerprint(problem, opts.given())
    states = []
    solve(problem, replace_iterations(opts, 1), state_callbacks=[states.append])
    write_checkpoint(tmp_path / "ck", states[-1], fp)
    from dataclasses import replace

    other = problem_fingerprint(problem,
                                replace(opts, trust_region=replace(opts.trust_region, function_tolerance=1e-6)).given())
    with pytest.raises(SbaxInputError,
                       match="belongs to another solve: option.function_tolerance was '1e-12', now '1e-06'$"):
        read_checkpoint(tmp_path / "ck", other)
    moved = perturb_scene(scene, point_sigma=0.01, camera_sigma=0.0, seed=9)
    with pytest.raises(SbaxInputError, match="group.points"):
        read_checkpoint(tmp_path / "ck", problem_fingerprint(problem_from_scene(moved), opts.given()))
    # The iteration limit may change on resume.
    assert read_checkpoint(tmp_path / "ck",
                           problem_fingerprint(problem, replace_iterations(opts, 99).given())).iteration == 1
    (tmp_path / "ck" / "state.pt").write_bytes(b"PK\x03\x04 not a checkpoint")
    with pytest.raises(SbaxInputError, match="not a readable sbax checkpoint") as err:
        read_checkpoint(tmp_path / "ck", fp)
    assert "\n" not in str(err.value)
    with pytest.raises(SbaxInputError, match="no such checkpoint folder"):
        read_checkpoint(tmp_path / "missing", fp)


def replace_iterations(opts: SolverOptions, n: int) -> SolverOptions:
    from dataclasses import replace

    return replace(opts, trust_region=replace(opts.trust_region, max_num_iterations=n))


def test_ctrl_c_in_the_loop_keeps_the_best_point(scene):
    """A KeyboardInterrupt raised inside iteration 4 ends the solve with USER_INTERRUPT, the
    point after iteration 3 and a state at the top of iteration 4 that resumes exactly."""
    opts = _options("lm")
    full_values, full = solve(problem_from_scene(scene), opts)

    def interrupt_in_iteration_4(iteration, state, radius):
        if iteration == 4:
            raise KeyboardInterrupt

    from sbax.evaluator import Evaluator
    from sbax.linear_solvers import make_linear_solver
    from sbax.minimizers.trust_region import TrustRegionMinimizer

    problem = problem_from_scene(scene)
    minimizer = TrustRegionMinimizer(problem, Evaluator(problem), make_linear_solver(problem, opts.linear_solver),
                                     opts.trust_region, before_iteration=interrupt_in_iteration_4)
    values, summary = minimizer.minimize(problem.values())
    assert summary.termination_type == TerminationType.USER_INTERRUPT
    assert summary.usable and summary.num_iterations == 3
    assert summary.final_cost == full.iterations[3].cost
    assert float(Evaluator(problem).cost(values)) == summary.final_cost
    state = minimizer.state
    assert state.iteration == 3 and state.cost == summary.final_cost
    resumed, rsummary = solve(problem_from_scene(scene), opts, resume=_copy(state))
    assert rsummary.final_cost == full.final_cost
    assert all(torch.equal(resumed[n], full_values[n]) for n in full_values)


# --------------------------------------------------------------------------------------------
# The command line: SIGKILL mid-run, resume; SIGINT.
# --------------------------------------------------------------------------------------------

SOLVE_ARGS = ["--max-iterations", "10", "--function-tolerance", "1e-14", "--verbose", "0", "--no-progress"]


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _sbax(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "sbax.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _wait_for_checkpoint(proc, folder: Path, min_iteration: int, timeout: float = 240.0, poll_s: float = 0.05) -> int:
    info = folder / "checkpoint.json"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the solve ended before checkpoint {min_iteration}: rc={proc.returncode} {err}")
        if info.exists():
            try:
                iteration = json.loads(info.read_text())["iteration"]
            except (json.JSONDecodeError, KeyError):  # cannot happen with atomic writes; keep polling
                iteration = -1
            if iteration >= min_iteration:
                return iteration
        time.sleep(poll_s)
    proc.kill()
    pytest.fail("no checkpoint appeared in time")


@pytest.fixture(scope="module")
def unbroken(tmp_path_factory):
    path = require(LADYBUG_SUBSET)
    out = tmp_path_factory.mktemp("unbroken")
    proc = _sbax("solve", path, *SOLVE_ARGS, "--report-json", out / "r.json")
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    return json.loads((out / "r.json").read_text())


def test_sigkill_mid_run_then_resume_matches_the_unbroken_solve(unbroken, tmp_path):
    path = require(LADYBUG_SUBSET)
    ck = tmp_path / "ck"
    proc = _sbax("solve", path, *SOLVE_ARGS, "--checkpoint", ck, "--checkpoint-every", "2", "--report-json",
                 tmp_path / "killed.json")
    at = _wait_for_checkpoint(proc, ck, 4)
    assert proc.poll() is None, "the solve must still be running when it is killed"
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    assert not (tmp_path / "killed.json").exists()
    assert at < unbroken["num_iterations"]
    resumed = _sbax("solve", path, *SOLVE_ARGS, "--resume", ck, "--report-json", tmp_path / "resumed.json")
    _, err = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, err
    assert "resuming" in err
    report = json.loads((tmp_path / "resumed.json").read_text())
    assert report["resumed_from"]["iteration"] >= 4
    assert report["final_cost"] == pytest.approx(unbroken["final_cost"], rel=1e-12, abs=0)
    assert report["num_iterations"] == unbroken["num_iterations"]
    assert report["initial_cost"] == unbroken["initial_cost"]
    assert [it["cost"] for it in report["iterations"]] == pytest.approx([it["cost"] for it in unbroken["iterations"]],
                                                                        rel=1e-12)
    times = [it["time_s"] for it in report["iterations"]]
    assert times == sorted(times), "cumulative time continues across the resume"


def test_sigint_ends_cleanly_and_keeps_the_best_point(unbroken, tmp_path):
    path = require(LADYBUG_SUBSET)
    ck = tmp_path / "ck"
    out = tmp_path / "out.txt"
    # SIGINT at its default in the child: a test run started in the background by a shell without job
    # control inherits it ignored, and sbax rightly leaves an ignored Ctrl-C ignored
    proc = _sbax("solve", path, *SOLVE_ARGS, "--checkpoint", ck, "--report-json", tmp_path / "r.json", "--output", out,
                 preexec_fn=_default_sigint)
    _wait_for_checkpoint(proc, ck, 3, poll_s=0.005)
    # Stopped first, so the signal lands while the loop runs: iterations of ~30 ms would otherwise
    # often finish the solve before it (the test skipped itself then).
    proc.send_signal(signal.SIGSTOP)
    iteration = json.loads((ck / "checkpoint.json").read_text())["iteration"]
    assert proc.poll() is None and iteration < 9, iteration  # the loop still has iterations to run
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["termination_type"] == "USER_INTERRUPT"
    assert report["usable"] is True
    costs = [it["cost"] for it in unbroken["iterations"]]
    assert report["final_cost"] in costs[3:], "the point kept is one the unbroken solve passed through"
    info = subprocess.run([sys.executable, "-m", "sbax.cli", "info", out, "--json"], capture_output=True, text=True)
    assert json.loads(info.stdout)["initial_cost"] == pytest.approx(report["final_cost"], rel=1e-12)
    # That the checkpoint left by Ctrl-C resumes exactly is test_ctrl_c_in_the_loop_keeps_the_best_point's.
    assert (ck / "state.pt").exists()


def test_resume_with_other_options_is_refused(tmp_path, capsys):
    from sbax.cli import main

    path = require(LADYBUG_SUBSET)
    ck = tmp_path / "ck"
    assert main(["solve", str(path), "--max-iterations", "0", "--verbose", "0", "--checkpoint", str(ck)]) == 0
    capsys.readouterr()
    code = main(["solve", str(path), "--max-iterations", "3", "--verbose", "0", "--loss", "cauchy:2", "--resume",
                 str(ck)])
    assert code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert "state.pt" in line and "belongs to another solve" in line and "loss" in line
    assert (ck / "state.pt").exists()
