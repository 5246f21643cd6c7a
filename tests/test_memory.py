"""The memory report: peaks per phase and per iteration, read and reset from the kernel's VmHWM."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from sbax.memory import MemoryMeter, give_back_freed_arrays


def test_each_phase_has_its_own_peak():
    meter = MemoryMeter()
    with meter.phase("big"):
        a = np.ones(200 << 17)  # 200 MB, touched
        del a
    with meter.phase("small"):
        b = np.ones(10 << 17)
        del b
    big, small = meter.phases["big"]["peak_rss_mb"], meter.phases["small"]["peak_rss_mb"]
    assert big >= meter.phases["start-up"]["end_rss_mb"] + 190
    if meter.exact_phases:  # Linux: the reset works, so the small phase does not inherit the big one's peak
        assert small < big - 150
    assert meter.peak_mb >= big


def test_marks_count_towards_their_phase():
    meter = MemoryMeter()
    with meter.phase("solve"):
        for size in (50, 150, 20):
            x = np.ones(size << 17)
            del x
            meter.mark()
    peaks = meter.iteration_peaks_mb
    assert len(peaks) == 3
    assert meter.phases["solve"]["peak_rss_mb"] == max(peaks) or meter.phases["solve"]["peak_rss_mb"] > max(peaks)
    if meter.exact_phases:
        assert peaks[1] > peaks[0] + 80 and peaks[2] < peaks[1] - 100


def test_freed_arrays_go_back_to_the_system():
    assert give_back_freed_arrays()  # glibc (Debian): mallopt accepts the fixed threshold
    probe = ("import numpy as np, sys\n"
             "from sbax.memory import give_back_freed_arrays, rss_mb\n"
             "if sys.argv[1] == 'fixed':\n    give_back_freed_arrays()\n"
             "x = np.ones(4 << 20)\ndel x\n"  # a freed 32 MB block: glibc's default then raises its mmap threshold
             "base = rss_mb()\n"
             "pins = []\n"
             "for i in range(20):\n"
             "    a = np.ones(1 << 20)\n"  # 8 MB
             "    pins.append(np.ones(16))\n"  # a small object allocated after it
             "    del a\n"
             "print(rss_mb() - base)\n")
    kept = {mode: float(subprocess.run([sys.executable, "-c", probe, mode], capture_output=True, text=True,
                                       check=True).stdout) for mode in ("default", "fixed")}
    assert kept["fixed"] < 1.0, kept  # the 8 MB went back to the system
    assert kept["default"] > kept["fixed"] + 4.0, kept  # and would not have without the call


def test_solve_report_has_the_breakdown(ladybug, tmp_path):
    report = tmp_path / "r.json"
    subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(ladybug), "--max-iterations", "3", "--verbose", "0",
                    "--no-progress", "--report-json", str(report)], check=True, capture_output=True)
    rep = json.loads(report.read_text())
    memory = rep["memory"]
    assert list(memory["phases"]) == ["start-up", "imports", "load", "problem", "kernels", "solve"]
    peaks = [p["peak_rss_mb"] for p in memory["phases"].values()] + memory["iteration_peak_rss_mb"]
    assert rep["peak_rss_mb"] == memory["peak_rss_mb"] == max(peaks)
    assert len(memory["iteration_peak_rss_mb"]) == len(rep["iterations"])
    phases = memory["phases"]
    assert phases["imports"]["peak_rss_mb"] > phases["start-up"]["peak_rss_mb"]  # torch and numba
    for p in phases.values():
        assert p["peak_rss_mb"] >= p["end_rss_mb"] - 1.0


_LIBRARY_PROBE = """
import json, os, sys
import numpy as np
from sbax import memory
hooked = sys.argv[1] == "hook" and memory.release_library_pages_at_torch_import()
import torch
from sbax.kernels.schur import implicit_schur_apply  # a numba kernel (loaded from the cache or compiled)
def resident(pattern):
    return sum(rss for _, _, rss in memory._clean_library_mappings(pattern)) / 1024.0
cuda_after_import = resident(memory.CUDA_LIBRARIES)
g = torch.Generator().manual_seed(3)
a = torch.randn(200, 200, dtype=torch.float64, generator=g, requires_grad=True)
def work():
    (y,) = torch.autograd.grad(((a @ a).sin() ** 2).sum(), a)
    return y.sum().item(), float(np.linalg.norm(np.cos(np.arange(1000.0))))
before = work()
released_llvm = memory.release_library_pages(memory.COMPILER_LIBRARIES)
after = work()
print(json.dumps({"hooked": hooked, "cuda_after_import": cuda_after_import, "same": before == after,
                  "released_llvm": released_llvm, "llvm_left": resident(memory.COMPILER_LIBRARIES)}))
"""


def _library_probe(mode: str, **env) -> dict:
    run = subprocess.run([sys.executable, "-c", _LIBRARY_PROBE, mode], capture_output=True, text=True, check=True,
                         env={**os.environ, **env})
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_the_cuda_libraries_pages_go_at_torch_import_and_results_stay():
    kept = _library_probe("plain", SBAX_KEEP_LIBRARY_PAGES="")
    hooked = _library_probe("hook", SBAX_KEEP_LIBRARY_PAGES="")
    assert hooked["hooked"] and not kept["hooked"]
    assert kept["same"] and hooked["same"]  # a page read back is the file's page: the same numbers
    if kept["cuda_after_import"] > 20.0:  # torch's CUDA wheel (a CPU wheel maps no CUDA library)
        assert hooked["cuda_after_import"] < 0.25 * kept["cuda_after_import"], (kept, hooked)
    assert hooked["released_llvm"] > 1.0 and hooked["llvm_left"] < 0.5 * hooked["released_llvm"], hooked
    off = _library_probe("hook", SBAX_KEEP_LIBRARY_PAGES="1")  # turned off: nothing released
    assert not off["hooked"] and off["released_llvm"] == 0.0


def test_a_solve_without_the_library_pages_is_the_same_solve_in_less_memory(ladybug_subset, tmp_path):
    reports = {}
    for keep in ("1", ""):
        report = tmp_path / f"r{keep}.json"
        subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(ladybug_subset), "--max-iterations", "3",
                        "--verbose", "0", "--no-progress", "--report-json", str(report)], check=True,
                       capture_output=True, env={**os.environ, "SBAX_KEEP_LIBRARY_PAGES": keep})
        reports[keep] = json.loads(report.read_text())
    kept, released = reports["1"], reports[""]
    # exact on purpose: the same solve, threads and machine; only which pages are resident differs
    assert released["final_cost"] == kept["final_cost"]
    assert [r["cost"] for r in released["iterations"]] == [r["cost"] for r in kept["iterations"]]
    solve_peak = {k: r["memory"]["phases"]["solve"]["peak_rss_mb"] for k, r in reports.items()}
    assert solve_peak[""] < solve_peak["1"] - 30.0, solve_peak  # at least LLVM's pages, on any wheel
