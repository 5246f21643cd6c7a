"""The memory report: peaks per phase and per iteration, read and reset from the kernel's VmHWM."""

from __future__ import annotations

import json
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
