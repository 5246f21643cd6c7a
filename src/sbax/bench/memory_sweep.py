"""Peak memory against problem size (``sbax bench --suite memory``).

Each solver runs a few iterations (the peak of an LM iteration is reached by its second) on
synthetic sequential scenes of 0.1M to 3M observations and on the 2000-camera community scene
of the STBA benchmarks; each record's peak is the process's own ``VmHWM`` (sbax: the report's
``peak_rss_mb``; Ceres: the driver's). A straight line fitted by least squares to each solver's
sequential points gives its cost per observation (the slope, bytes per observation) and its
fixed cost (the intercept: the process before any data, for sbax mostly the torch import). The
runs are ordinary suite runs; this module names the problems and renders the table and plot.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from sbax.io._text import atomic_output

# (name, cameras): sequential scenes of about 1000 observations per camera (225 points per camera)
SWEEP = (("memory-seq-100", 100), ("memory-seq-300", 300), ("memory-seq-1000", 1000), ("memory-seq-3000", 3000))
EXTRA = ("community-2000-1270k",)  # the community-photo scene, 1.27M observations (not in the fit)
SOLVERS = ("sbax-lm-iterative-schur", "sbax-lm-sparse-schur", "sbax-lm-iterative-schur-f32j", "sbax-lm-sparse-schur-f32j",
           "sbax-stba", "sbax-stba-b16", "sbax-stba-f64j", "sbax-ddlm", "ceres-iterative-schur", "ceres-sparse-schur")
# The ratios: (sbax solver, its Ceres peer or sbax reference, the bound on the ratio); the
# float32-storage runs (--jacobian-dtype float32) against the same peers. STBA stores float32 by
# default where it clusters; sbax-stba-f64j (float64 storage) is there to show what that saves.
BOUNDS = (("sbax-lm-iterative-schur", "ceres-iterative-schur", 1.1),
          ("sbax-lm-sparse-schur", "ceres-sparse-schur", 1.1),
          ("sbax-lm-iterative-schur-f32j", "ceres-iterative-schur", 1.1),
          ("sbax-lm-sparse-schur-f32j", "ceres-sparse-schur", 1.1),
          ("sbax-stba", "sbax-lm-iterative-schur", 1.0), ("sbax-stba-b16", "sbax-lm-iterative-schur", 1.0))


def process_costs(sbax: list[str], ladybug: Path, env: dict, runs: int = 5) -> list[dict]:
    """Wall time (min / median / max of ``runs``, after one unmeasured warm run) and peak resident
    memory of commands that solve nothing, and of the imports a solve pays for before any data.

    The peak is GNU time's ``%M`` (the command's ``ru_maxrss``, GNU time itself a few MB): the
    ``ru_maxrss`` of a child forked straight from this process would start at this process's own
    resident size, which fork copies and exec keeps as the child's high-water mark. Without
    ``/usr/bin/time`` the peak is not measured (None)."""
    import shutil
    import subprocess
    import sys
    import tempfile
    import time

    gnu_time = shutil.which("time", path="/usr/bin:/bin")
    commands = [("sbax info ladybug-49", [*sbax, "info", str(ladybug)]), ("sbax --help", [*sbax, "--help"]),
                ("python -c 'import torch'", [sys.executable, "-c", "import torch"]),
                ("python -c 'import sbax.solver' (torch, numba, scipy)", [sys.executable, "-c", "import sbax.solver"])]
    out = []
    with tempfile.TemporaryDirectory(prefix="sbax-process-") as tmp:
        peak_file = Path(tmp) / "peak"
        for label, cmd in commands:
            walls, peaks, ok = [], [], True
            for k in range(runs + 1):
                full = [gnu_time, "-f", "%M", "-o", str(peak_file), *cmd] if gnu_time else cmd
                t0 = time.perf_counter()
                done = subprocess.run(full, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                wall = time.perf_counter() - t0
                ok = ok and done.returncode == 0
                if k:  # the first run warms the page cache
                    walls.append(wall)
                    if gnu_time:
                        peaks.append(int(peak_file.read_text().split()[-1]) / 1024.0)
            out.append({"command": label, "ok": ok, "wall_s": sorted(walls), "peak_rss_mb": max(peaks) if peaks else None})
    return out


def render_process(costs: Sequence[Mapping] | None) -> list[str]:
    if not costs:
        return []
    lines = ["**Process costs** (no solve; wall min / median / max of the runs after a warm one, peak RSS):", "",
             "| command | wall (s) | peak RSS (MB) | exit |", "|:---|---:|---:|:---|"]
    for c in costs:
        w = c["wall_s"]
        peak = "not measured (no /usr/bin/time)" if c["peak_rss_mb"] is None else f"{c['peak_rss_mb']:.0f}"
        lines.append(f"| `{c['command']}` | {w[0]:.2f} / {w[len(w) // 2]:.2f} / {w[-1]:.2f} | {peak} | "
                     f"{'0' if c['ok'] else 'failed'} |")
    return lines + [""]


def problem_args(cameras: int) -> tuple[str, ...]:
    return ("--kind", "sequential", "--cameras", str(cameras), "--points", str(225 * cameras), "--seed", "3")


def _peak(rec: Mapping | None) -> float:
    if not rec or rec.get("status") != "ok":
        return math.nan
    return float((rec.get("report") or {}).get("peak_rss_mb", math.nan))


def _observations(rec: Mapping | None) -> float:
    if not rec:
        return math.nan
    rep = rec.get("report") or {}
    value = rep.get("num_observations") or (rep.get("problem_info") or {}).get("num_observations")
    return float(value) if value else math.nan


def _by(records):
    return {(r["problem"], r["solver"]): r for r in records}


def fit(records: Sequence[Mapping], solver: str) -> tuple[float, float, int]:
    """(slope in bytes per observation, intercept in MB, points used) over the sweep's problems."""
    idx = _by(records)
    xs, ys = [], []
    for name, _ in SWEEP:
        rec = idx.get((name, solver))
        q, peak = _observations(rec), _peak(rec)
        if math.isfinite(q) and math.isfinite(peak):
            xs.append(q)
            ys.append(peak)
    if len(xs) < 2:
        return math.nan, math.nan, len(xs)
    slope, intercept = np.polyfit(np.asarray(xs), np.asarray(ys), 1)
    return float(slope) * 2**20, float(intercept), len(xs)


def render(records: Sequence[Mapping], figure_paths: Sequence[str] = (),
           process: Sequence[Mapping] | None = None) -> str:
    idx = _by(records)
    solvers = [s for s in SOLVERS if any(r["solver"] == s for r in records)]
    problems = [n for n, _ in SWEEP] + list(EXTRA)
    problems = [p for p in problems if any(r["problem"] == p for r in records)]
    lines = ["### Peak memory against observations", "",
             "| problem | observations | " + " | ".join(f"`{s}`" for s in solvers) + " |",
             "|:---|---:|" + "---:|" * len(solvers)]
    for p in problems:
        sizes = [_observations(idx.get((p, s))) for s in solvers]
        q = next((v for v in sizes if math.isfinite(v)), math.nan)
        peaks = [_peak(idx.get((p, s))) for s in solvers]
        cells = [f"{v:.0f} MB" if math.isfinite(v) else "–" for v in peaks]
        lines.append(f"| {p} | {f'{q:,.0f}' if math.isfinite(q) else '–'} | " + " | ".join(cells) + " |")
    lines += ["", "**Fitted over the sequential scenes** (peak ≈ intercept + slope × observations):", "",
              "| solver | slope (bytes / observation) | intercept (MB) | scenes |", "|:---|---:|---:|---:|"]
    for s in solvers:
        slope, intercept, n = fit(records, s)
        fitted = f"{slope:.0f} | {intercept:.0f}" if math.isfinite(slope) else "– | –"
        lines.append(f"| `{s}` | {fitted} | {n} |")
    lines += ["", "**The issue's bounds** (ratio of peaks, per scene):", "",
              "| ratio | bound | " + " | ".join(problems) + " |", "|:---|---:|" + "---:|" * len(problems)]
    for a, b, bound in BOUNDS:
        cells = []
        for p in problems:
            x, y = _peak(idx.get((p, a))), _peak(idx.get((p, b)))
            ok = math.isfinite(x) and math.isfinite(y)
            cells.append((f"{x / y:.2f}" + (" ✓" if x / y <= bound else "")) if ok else "–")
        lines.append(f"| `{a}` / `{b}` | ≤ {bound:g} | " + " | ".join(cells) + " |")
    lines += [""] + render_process(process)
    lines += [f"![{Path(f).name}]({f})" for f in figure_paths] + [""]
    return "\n".join(lines)


def plot(records: Sequence[Mapping], out_dir: str | Path) -> list[str]:
    """``memory.png``: peak resident memory against observations, each solver's fitted line and slope."""
    from sbax.bench.report import pyplot

    plt = pyplot()
    idx = _by(records)
    fig, ax = plt.subplots(figsize=(8, 5))
    for s in SOLVERS:
        pts = [(_observations(idx.get((n, s))), _peak(idx.get((n, s)))) for n, _ in SWEEP]
        pts = [(q, m) for q, m in pts if math.isfinite(q) and math.isfinite(m)]
        if not pts:
            continue
        slope, intercept, _ = fit(records, s)
        label = f"{s}: {slope:.0f} B/obs + {intercept:.0f} MB" if math.isfinite(slope) else s
        style = "--" if s.startswith("ceres") else "-"
        line, = ax.plot([q / 1e6 for q, _ in pts], [m for _, m in pts], style, marker="o", label=label)
        for p in EXTRA:
            q, m = _observations(idx.get((p, s))), _peak(idx.get((p, s)))
            if math.isfinite(q) and math.isfinite(m):
                ax.plot([q / 1e6], [m], marker="*", markersize=12, color=line.get_color(), linestyle="none")
    ax.set_xlabel("observations (millions)")
    ax.set_ylabel("peak resident memory (MB)")
    ax.set_title("peak memory against observations (lines: sequential scenes; ★: community-2000-1270k)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(out_dir) / "memory.png"
    try:
        with atomic_output(path, make_parents=False) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return [str(path)]
