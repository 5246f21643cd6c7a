"""Benchmark reports: Markdown tables (DeepLM Tables 2–4 style) and matplotlib figures.

* :func:`render_report` — problems, final MSE, time to τ, total time and iterations, median
  per-iteration time, peak memory (problem × solver), the sbax/Ceres ratios for the same
  linear solver, a performance-profile summary, and every run that did not finish ``ok``
  with its error. Cells of failed, diverged, timed-out and unavailable runs say so; runs
  stopped by the iteration or time limit are marked.
* :func:`write_plots` — ``profiles.png`` (Dolan–Moré profiles for τ = 0.1, 0.01, 0.001, one
  panel each, STBA Fig. 5 style) and ``convergence-<problem>.png`` (cost against time on
  log-log axes, STBA Fig. 6 style).
* :func:`update_benchmarks_md` — replaces one suite's section of ``BENCHMARKS.md``, keeping
  the other sections.

Every file is written as the other commands write theirs (:mod:`sbax.io.outputs`): into a
temporary file beside it, renamed over it, so an interrupted report leaves the previous one.
"""

from __future__ import annotations

import math
import re
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path

from sbax.bench.metrics import (
    TAUS,
    as_float,
    current_costs,
    finite,
    performance_profile,
    problem_metrics,
)
from sbax.io._text import atomic_output

__all__ = [
    "latest_records", "render_report", "write_plots", "plot_profiles", "plot_convergence", "update_benchmarks_md",
    "cell", "solver_columns", "repeat_spread",
]  # fmt: skip


# --------------------------------------------------------------------------------------------
# Which records a report shows


def latest_records(records: Sequence[Mapping], suite: str | None = None) -> list[dict]:
    """For each (problem, solver): the records of the newest ``run_id`` that ran the pair.

    Repeats of that pair within the run are reduced to one record: among the ``ok`` ones the
    one with the median total time (its ``repeat_times_s`` lists them all, and
    ``repeat_iterations`` every repeat's iterations, from which the times to τ are medians over
    the repeats); otherwise the last.
    """
    chosen: dict[tuple, list[dict]] = {}
    newest: dict[tuple, str] = {}
    for r in records:
        if suite is not None and r.get("suite", suite) != suite:
            continue
        key = (r.get("problem"), r.get("solver"))
        rid = str(r.get("run_id", ""))
        if key not in newest or rid > newest[key]:
            newest[key] = rid
            chosen[key] = [dict(r)]
        elif rid == newest[key]:
            chosen[key].append(dict(r))
    out = []
    for key, group in chosen.items():
        if len(group) == 1:
            out.append(group[0])
            continue
        ok = [g for g in group if g.get("status") == "ok" and g.get("report")]
        if ok:
            ok.sort(key=lambda g: as_float(g["report"].get("total_time_s")))
            pick = dict(ok[(len(ok) - 1) // 2])
            pick["repeat_times_s"] = [as_float(g["report"].get("total_time_s")) for g in ok]
            pick["repeat_iterations"] = [g["report"].get("iterations") or [] for g in ok]
        else:
            pick = dict(group[-1])
        pick["num_repeats"] = len(group)
        out.append(pick)
    return out


def solver_columns(records: Sequence[Mapping]) -> tuple[list[str], dict[str, str]]:
    """Solvers with at least one run that was not ``unavailable`` (in first-seen order), and
    the solvers that were unavailable everywhere with the reason."""
    order, status = [], {}
    for r in records:
        s = r.get("solver")
        if s not in status:
            order.append(s)
            status[s] = []
        status[s].append(r)
    shown = [s for s in order if any(r.get("status") != "unavailable" for r in status[s])]
    missing = {s: (status[s][0].get("error") or "unavailable") for s in order if s not in shown}
    return shown, missing


# --------------------------------------------------------------------------------------------
# Cells


def fmt(x: float, digits: int = 4) -> str:
    if x is None or not isinstance(x, (int, float)) or math.isnan(x):
        return "–"
    if math.isinf(x):
        return "∞" if x > 0 else "-∞"
    if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-3):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def _limit_mark(record: Mapping) -> str:
    rep = record.get("report") or {}
    if rep.get("termination_type") != "NO_CONVERGENCE":
        return ""
    msg = str(rep.get("message", "")).lower()
    if "time" in msg:
        return " ⏱"
    if "iteration" in msg:
        return " †"
    return " (no conv.)"


def cell(record: Mapping | None, value: float | None, digits: int = 4, *, show_limit: bool = True, unit: str = "") -> str:
    """A table cell: the value for ``ok`` runs; the status (and the value where it is known)
    for the others; ``–`` when the pair was not run."""
    if record is None:
        return "–"
    status = record.get("status")
    if status == "ok":
        text = fmt(value, digits) + unit
        return text + (_limit_mark(record) if show_limit else "")
    if status == "diverged":
        return f"**diverged** ({fmt(value, digits)}{unit})" if value is not None and not (isinstance(value, float) and math.isnan(value)) else "**diverged**"
    if status == "failed" and value is not None and isinstance(value, float) and math.isfinite(value):
        return f"**failed** ({fmt(value, digits)}{unit})"
    return f"**{status}**"


def table(header: Sequence[str], rows: Sequence[Sequence[str]], left: int = 1) -> str:
    """A Markdown table; the first ``left`` columns are left-aligned, the rest right-aligned."""
    lines = ["| " + " | ".join(header) + " |"]
    lines.append("|" + "|".join([":---" if i < left else "---:" for i in range(len(header))]) + "|")
    for row in rows:
        lines.append("| " + " | ".join(str(c).replace("|", "\\|").replace("\n", " ") for c in row) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# The report


def _problems_in_order(records: Sequence[Mapping], meta: Mapping) -> list[str]:
    order = [p for p in meta.get("problems", []) if any(r.get("problem") == p for r in records)]
    for r in records:
        if r.get("problem") not in order:
            order.append(r.get("problem"))
    return order


def _index(records):
    return {(r.get("problem"), r.get("solver")): r for r in records}


def render_report(
    records: Sequence[Mapping],
    meta: Mapping,
    pngs: Sequence[str],
    ratio_pairs: Sequence[tuple[str, str]] = (),
    *,
    heading_level: int = 1,
    for_benchmarks_md: bool = False,
) -> str:
    """The Markdown report of one suite's records. ``pngs`` are link targets (profiles first)."""
    h = "#" * heading_level
    hh = h + "#"
    suite = meta.get("suite", "?")
    problems = _problems_in_order(records, meta)
    solvers, unavailable = solver_columns(records)
    refs, metrics = problem_metrics(records)
    idx = _index(records)
    out: list[str] = []
    out.append(f"{h} Benchmark suite `{suite}`" + (f": {meta['description']}" if meta.get("description") else ""))
    out.append("")
    out.extend(header_lines(meta, records))
    out.append("")

    # Problems
    out.append(f"{hh} Problems")
    out.append("")
    rows = []
    for p in problems:
        any_rec = next((r for r in records if r.get("problem") == p and r.get("report")), None)
        rep = (any_rec or {}).get("report") or {}
        info = next((r.get("problem_info") for r in records if r.get("problem") == p and r.get("problem_info")), {}) or {}
        n = rep.get("num_observations") or info.get("num_observations")
        ref = refs.get(p)
        f0 = ref["f0"] if ref else as_float(rep.get("initial_cost"))
        rows.append([
            p, info.get("description", info.get("source", "")), rep.get("num_cameras") or info.get("num_cameras") or "–",
            rep.get("num_points") or info.get("num_points") or "–", n or "–",
            fmt(2 * f0 / n) if n else "–", fmt(as_float(info.get("truth_mse"))) if info.get("truth_mse") is not None else "–",
            fmt(2 * ref["fstar"] / n) if (ref and n) else "–", f"`{ref['solver']}`" if ref else "**none finished**",
        ])  # fmt: skip
    out.append(table(["problem", "what", "cameras", "points", "observations", "initial MSE", "ground-truth MSE",
                       "best MSE (F*)", "reference solver for F*"], rows, left=2))  # fmt: skip
    skipped = meta.get("skipped_problems") or {}
    if skipped:
        out.append("")
        out.append("Skipped problems: " + "; ".join(f"`{k}` ({v})" for k, v in skipped.items()) + ".")
    out.append("")
    out.append(
        "MSE = Σ‖r‖² / observations = 2 · cost / observations (px²). F* is the lowest final cost any run "
        "reached on the problem (runs that failed, diverged or timed out never set it); the reference solver is the "
        "run that reached it. The ground-truth MSE is that of the unperturbed synthetic scene (pixel noise only)."
    )
    out.append("")
    if unavailable:
        out.append("Solvers not available in this checkout (no runs; listed so that they are not silently dropped):")
        out.append("")
        for s, why in unavailable.items():
            out.append(f"* `{s}`: {why}")
        out.append("")

    def grid(title, value_of, digits=4, note=None, show_limit=True, unit=""):
        out.append(f"{hh} {title}")
        out.append("")
        rows = []
        for p in problems:
            row = [p]
            for s in solvers:
                r = idx.get((p, s))
                m = metrics.get((p, s))
                row.append(cell(r, value_of(m, p) if m else None, digits, show_limit=show_limit, unit=unit) if r else "–")
            rows.append(row)
        out.append(table(["problem", *[f"`{s}`" for s in solvers]], rows))
        out.append("")
        if note:
            out.append(note)
            out.append("")

    grid("Final MSE (px²)", lambda m, p: m["mse"], 5,
         "⏱: stopped by the solver time limit; †: stopped by the iteration limit (NO_CONVERGENCE); "
         "**failed** / **diverged** show the last cost where the run reported one.")  # fmt: skip
    def over_fstar(m, p):
        ref = refs.get(p)
        return m["final_cost"] / ref["fstar"] if ref and finite(m["final_cost"]) and ref["fstar"] > 0 else None

    grid("Final cost / F*", over_fstar, 6)
    qref = meta.get("quality_reference")
    if qref:
        out.append(f"{hh} Final cost / `{qref}`'s final cost")
        out.append("")
        rows = []
        for p in problems:
            mq = metrics.get((p, qref))
            row = [p]
            for s in solvers:
                r, m = idx.get((p, s)), metrics.get((p, s))
                ok = r is not None and m is not None and mq is not None and finite(m["final_cost"]) and finite(mq["final_cost"])
                row.append(cell(r, m["final_cost"] / mq["final_cost"], 5) if ok and mq["final_cost"] > 0 else "–")
            rows.append(row)
        medians = ["median"]
        for s in solvers:
            vals = [metrics[(p, s)]["final_cost"] / metrics[(p, qref)]["final_cost"] for p in problems
                    if (p, s) in metrics and (p, qref) in metrics and finite(metrics[(p, s)]["final_cost"])
                    and finite(metrics[(p, qref)]["final_cost"]) and metrics[(p, qref)]["final_cost"] > 0]
            medians.append(fmt(statistics.median(vals), 5) if vals else "–")
        rows.append(medians)
        out.append(table(["problem", *[f"`{s}`" for s in solvers]], rows))
        out.append("")
    for target, peers in meta.get("speedups") or ():
        out.append(f"{hh} `{target}` against the fastest of " + ", ".join(f"`{q}`" for q in peers))
        out.append("")
        rows = []
        for p in problems:
            mt = metrics.get((p, target))
            for tau in TAUS[1:]:
                peer_t = {q: metrics[(p, q)]["time_to_tau"][tau] for q in peers if (p, q) in metrics}
                best = min(peer_t, key=peer_t.get) if peer_t else None
                tt = mt["time_to_tau"][tau] if mt else math.inf
                bt = peer_t[best] if best else math.inf
                rows.append([p, f"τ = {tau:g}", fmt(tt, 3), f"`{best}`" if best else "–", fmt(bt, 3),
                             fmt(bt / tt, 3) + "×" if (finite(tt) and finite(bt) and tt > 0) else "–"])
        out.append(table(["problem", "τ", f"`{target}` (s)", "fastest peer", "its time (s)", "speed-up"], rows, left=2))
        out.append("")
        out.append("Speed-up = the fastest peer's time to τ / the target's (medians over the repeats); above 1: the target is faster.")
        out.append("")
    grid("Time to reach τ = 0.01 (s)", lambda m, p: m["time_to_tau"][0.01], 3,
         "Time to τ: the first cumulative solver time at which cost ≤ F* + τ (F₀ − F*); ∞: never reached "
         "(and for every run that is not ok). Solver-reported times: process start and reading the file are excluded.",
         show_limit=False)  # fmt: skip

    out.append(f"{hh} Time to τ = 0.1 / 0.01 / 0.001 (s)")
    out.append("")
    rows = []
    for p in problems:
        row = [p]
        for s in solvers:
            r, m = idx.get((p, s)), metrics.get((p, s))
            if r is None:
                row.append("–")
            elif r.get("status") != "ok":
                row.append(f"**{r.get('status')}**")
            else:
                row.append(" / ".join(fmt(m["time_to_tau"][t], 3) for t in TAUS))
        rows.append(row)
    out.append(table(["problem", *[f"`{s}`" for s in solvers]], rows))
    out.append("")

    out.append(f"{hh} Total solver time (s) [iterations]")
    out.append("")
    rows = []
    for p in problems:
        row = [p]
        for s in solvers:
            r, m = idx.get((p, s)), metrics.get((p, s))
            if r is None:
                row.append("–")
                continue
            base = cell(r, m["total_time_s"], 3, show_limit=True)
            if r.get("report"):
                base += f" [{m['num_iterations']}]"
            if r.get("status") == "timeout":
                base = f"**timeout** (> {fmt(as_float((r.get('settings') or {}).get('timeout_s')), 3)} s wall)"
            row.append(base)
        rows.append(row)
    out.append(table(["problem", *[f"`{s}`" for s in solvers]], rows))
    out.append("")
    out.append(
        "Iterations are the steps after iteration 0 for both solvers (Ceres's own count, which includes iteration 0, "
        "is one more). sbax also lists the step that met the function tolerance (as unsuccessful), which Ceres does not, "
        "so for the same run sbax's count can be one more."
    )
    out.append("")

    grid("Median per-iteration time (s)", lambda m, p: m["median_iteration_time_s"], 3,
         "Median of the per-iteration times of iterations ≥ 1 (iteration 0, the initial evaluation, excluded).",
         show_limit=False)  # fmt: skip
    grid("Peak memory (MB)", lambda m, p: m["peak_rss_mb"], 4,
         "Peak resident set size (VmHWM) of the solver's own process: for sbax that includes the Python interpreter, "
         "torch and numba (a few hundred MB before any data); for Ceres the driver binary.", show_limit=False)  # fmt: skip

    # Ratios sbax / Ceres
    if ratio_pairs:
        out.append(f"{hh} sbax / Ceres with the same linear solver")
        out.append("")
        rows = []
        for p in problems:
            for a, b in ratio_pairs:
                ra, rb = idx.get((p, a)), idx.get((p, b))
                if ra is None or rb is None:  # a pair the suite does not run (a failed run still has its record)
                    continue
                ma, mb = metrics.get((p, a)), metrics.get((p, b))

                def val(r, m, key):
                    return m[key] if (r is not None and r.get("report")) else math.nan

                ta, tb = val(ra, ma, "median_iteration_time_s"), val(rb, mb, "median_iteration_time_s")
                ma_, mb_ = val(ra, ma, "peak_rss_mb"), val(rb, mb, "peak_rss_mb")

                def side(r, v, digits=3):
                    if r is None:
                        return "–"
                    if r.get("status") in ("timeout", "unavailable") or not r.get("report"):
                        return f"**{r.get('status')}**"
                    return fmt(v, digits) + ("" if r.get("status") == "ok" else f" ({r.get('status')})")

                def ratio(x, y):
                    return fmt(x / y, 3) + "×" if (finite(x) and finite(y) and y > 0) else "–"

                rows.append([p, f"`{a}` / `{b}`", side(ra, ta), side(rb, tb), ratio(ta, tb), side(ra, ma_, 4), side(rb, mb_, 4), ratio(ma_, mb_)])
        out.append(table(["problem", "pair", "sbax s/iter", "Ceres s/iter", "ratio", "sbax MB", "Ceres MB", "ratio"], rows, left=2))
        out.append("")
        out.append("Per-iteration time: the median over iterations ≥ 1 of each run. A ratio above 1 means sbax is slower / larger.")
        out.append("")

    # Performance profiles summary
    times = _tau_times(records, metrics, solvers, problems)
    if problems and solvers:
        out.append(f"{hh} Performance profiles")
        out.append("")
        alphas = (1.0, 2.0, 4.0, 10.0)
        rows = []
        for tau in TAUS:
            prof = performance_profile(times[tau], alphas)
            for s in solvers:
                rows.append([f"τ = {tau:g}", f"`{s}`", *[f"{v:.2f}" for v in prof.get(s, [0.0] * len(alphas))]])
        out.append(table(["τ", "solver", *[f"ρ(α = {a:g})" for a in alphas]], rows, left=2))
        out.append("")
        out.append(
            f"Dolan–Moré: ρ_s(α) = fraction of the {len(problems)} problems on which solver s reaches τ within α times the "
            "fastest solver's time (ρ(1): the fraction it is fastest on). Runs that never reach τ count as unsolved."
        )
        out.append("")

    if pngs:
        out.append(f"{hh} Figures")
        out.append("")
        for p in pngs:
            name = Path(p).name
            out.append(f"![{name}]({p})")
            out.append("")

    bad = [r for r in records if r.get("status") != "ok"]
    out.append(f"{hh} Runs that did not finish ok")
    out.append("")
    if bad:
        for r in bad:
            if r.get("status") == "unavailable" and r.get("solver") in unavailable:
                continue
            out.append(f"* `{r.get('problem')}` × `{r.get('solver')}`: **{r.get('status')}** — {r.get('error') or ''}".rstrip(" —"))
        if unavailable:
            out.append(f"* unavailable everywhere: {', '.join(f'`{s}`' for s in unavailable)} (see above)")
    else:
        out.append("None.")
    out.append("")
    limited = [r for r in records if r.get("status") == "ok" and _limit_mark(r)]
    if limited:
        out.append("Runs stopped by a limit (status ok, NO_CONVERGENCE): "
                   + "; ".join(f"`{r['problem']}` × `{r['solver']}` ({(r.get('report') or {}).get('message', '')})" for r in limited))  # fmt: skip
        out.append("")

    if not for_benchmarks_md:
        cmds = [(r.get("problem"), r.get("solver"), r.get("command_str")) for r in records if r.get("command_str")]
        if cmds:
            out.append(f"{hh} Command lines")
            out.append("")
            for p, s, c in cmds:
                out.append(f"* `{p}` × `{s}`: `{c}`")
            out.append("")
    return "\n".join(out).rstrip() + "\n"


def header_lines(meta: Mapping, records: Sequence[Mapping]) -> list[str]:
    machine = meta.get("machine") or next((r.get("machine") for r in records if r.get("machine")), {}) or {}
    git = meta.get("git") or next((r.get("git") for r in records if r.get("git")), {}) or {}
    settings = meta.get("settings") or next((r.get("settings") for r in records if r.get("settings")), {}) or {}
    v = machine.get("versions", {})
    blas = machine.get("blas", {})
    lines = []
    if meta.get("started"):
        lines.append(f"* Date: {meta['started']} (UTC)" + (f"; the suite took {meta['elapsed_s']:.0f} s including data generation and the Ceres build"
                                                            if meta.get("elapsed_s") is not None else ""))  # fmt: skip
    if meta.get("command"):
        lines.append(f"* Command: `{meta['command']}`")
    if git:
        lines.append(f"* Commit: `{git.get('commit')}`" + (" (work tree has uncommitted changes)" if git.get("dirty") else ""))
    if machine:
        lines.append(f"* Machine: {machine.get('cpu_model')}, {machine.get('cores_available')} cores available "
                     f"({machine.get('logical_cores')} logical), {machine.get('memory_gb', '?')} GB; {machine.get('platform')}")  # fmt: skip
        lines.append("* Versions: " + ", ".join(f"{k} {val}" for k, val in v.items() if val) + f", Python {machine.get('python')}")
        parts = []
        for k in ("numpy", "scipy", "torch"):
            if blas.get(k):
                parts.append(f"{k}: {blas[k]}")
        if blas.get("cholmod_extension"):
            parts.append("CHOLMOD (scikit-sparse): " + ", ".join(blas["cholmod_extension"]))
        if blas.get("ceres_driver"):
            parts.append("Ceres driver: " + ", ".join(blas["ceres_driver"]))
        if blas.get("ceres_driver_ld_preload"):
            parts.append(f"Ceres driver run with LD_PRELOAD={blas['ceres_driver_ld_preload']}, so its CHOLMOD calls "
                         "OpenBLAS (not the ATLAS libf77blas that Debian's libceres links first), the same BLAS as sbax's")
        lines.append("* BLAS: " + "; ".join(parts))
        la, la_end = machine.get("load_average"), meta.get("load_average_end")
        if la or la_end:
            loads = lambda v: " / ".join(f"{x:g}" for x in v) if v else "?"  # noqa: E731
            lines.append(f"* Load average (1 / 5 / 15 min) at the start: {loads(la)}; at the end: {loads(la_end)} "
                         f"(on a shared {machine.get('cores_available')}-core machine other work makes the timings noisy)")  # fmt: skip
        te = machine.get("thread_env") or {}
        if te:
            lines.append("* Thread variables in the runs: " + ", ".join(f"{k}={val}" for k, val in te.items() if val))
    if settings:
        lines.append(
            f"* Settings (every solver): loss {settings.get('loss')}, max {settings.get('max_iterations')} iterations, "
            f"function / gradient / parameter tolerance {settings.get('function_tolerance'):g} / "
            f"{settings.get('gradient_tolerance'):g} / {settings.get('parameter_tolerance'):g} (Ceres defaults), "
            f"{settings.get('threads')} threads, solver time limit {as_float(settings.get('max_solver_time_s')):g} s, "
            f"wall-clock timeout {as_float(settings.get('timeout_s')):g} s per run"
        )  # fmt: skip
    if meta.get("repeats", 1) and meta.get("repeats", 1) > 1:
        lines.append(f"* Repeats: {meta['repeats']} per pair; the times to τ are the medians over the repeats, the other "
                     "columns and the curves show the run with the median total time")
    return lines


def _tau_times(records, metrics, solvers, problems) -> dict[float, dict[str, dict[str, float]]]:
    out = {tau: {p: {} for p in problems} for tau in TAUS}
    for (p, s), m in metrics.items():
        if s not in solvers or p not in problems:
            continue
        for tau in TAUS:
            out[tau][p][s] = m["time_to_tau"][tau]
    return out


# --------------------------------------------------------------------------------------------
# Figures


def _save_figure(fig, path: Path) -> None:
    """``fig`` as a PNG at ``path``, atomically (a temporary ``.png`` beside it, renamed); closed."""
    plt = pyplot()
    try:
        with atomic_output(path, make_parents=False) as tmp:
            fig.savefig(tmp, dpi=90, format="png")
    finally:
        plt.close(fig)


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(name))


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _styles(solvers):
    """Colour per solver; Ceres dashed, sbax solid."""
    colours = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"]
    return {s: (colours[i % len(colours)], "--" if str(s).startswith("ceres") else "-") for i, s in enumerate(solvers)}


def plot_profiles(records: Sequence[Mapping], path: str | Path, problems: Sequence[str] | None = None) -> Path:
    """Dolan–Moré performance profiles, one panel per τ (0.1, 0.01, 0.001)."""
    plt = pyplot()
    import numpy as np

    _, metrics = problem_metrics(records)
    solvers, _ = solver_columns(records)
    problems = list(problems) if problems else sorted({r.get("problem") for r in records})
    times = _tau_times(records, metrics, solvers, problems)
    styles = _styles(solvers)
    fig, axes = plt.subplots(1, len(TAUS), figsize=(12.5, 3.8), sharey=True)
    for ax, tau in zip(np.atleast_1d(axes), TAUS):
        from sbax.bench.metrics import profile_ratios

        ratios = profile_ratios(times[tau])
        finite_r = [r for row in ratios.values() for r in row.values() if math.isfinite(r)]
        amax = max(2.0, 1.2 * max(finite_r)) if finite_r else 2.0
        alphas = np.unique(np.concatenate([np.geomspace(1.0, amax, 200), np.array(finite_r or [1.0])]))
        prof = performance_profile(times[tau], alphas)
        for s in solvers:
            c, ls = styles[s]
            ax.step(alphas, prof[s], where="post", color=c, linestyle=ls, linewidth=1.8, label=s)
        ax.set_xscale("log", base=2)
        ax.set_xlim(1.0, amax)
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"τ = {tau:g}")
        ax.set_xlabel("α (time / fastest time)")
        ax.grid(True, which="both", alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel(f"ρ(α): fraction of {len(problems)} problems")
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(5, max(1, len(labels))), fontsize=8, frameon=False)
    fig.suptitle("Performance profiles (time to reach F* + τ (F₀ − F*))", fontsize=11)
    fig.tight_layout(rect=(0, 0.1, 1, 0.95))
    path = Path(path)
    _save_figure(fig, path)
    return path


def plot_convergence(records: Sequence[Mapping], problem: str, path: str | Path) -> Path | None:
    """Cost against cumulative solver time (log-log) of every run on ``problem`` that reported iterations."""
    plt = pyplot()
    runs = [r for r in records if r.get("problem") == problem and (r.get("report") or {}).get("iterations")]
    solvers, _ = solver_columns(records)
    styles = _styles(solvers)
    refs, _ = problem_metrics(records)
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for r in runs:
        its = r["report"]["iterations"]
        t = [as_float(it.get("time_s")) for it in its]
        c = current_costs(its)  # rejected steps: the current cost, not the candidate's
        pts = [(a, b) for a, b in zip(t, c) if math.isfinite(a) and math.isfinite(b) and a > 0 and b > 0]
        if not pts:
            continue
        colour, ls = styles.get(r["solver"], ("k", "-"))
        label = r["solver"] + ("" if r.get("status") == "ok" else f" ({r.get('status')})")
        ax.plot([p[0] for p in pts], [p[1] for p in pts], color=colour, linestyle=ls, marker="o", markersize=2.5, linewidth=1.5, label=label)
    ref = refs.get(problem)
    if ref and ref["fstar"] > 0:
        ax.axhline(ref["fstar"], color="0.4", linewidth=0.8, linestyle=":", label=f"F* ({ref['solver']})")
    if not runs:
        ax.text(0.5, 0.5, "no run reported iterations", transform=ax.transAxes, ha="center")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("cost ½Σ‖r‖²")
    ax.set_title(f"{problem}: cost against time")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    _save_figure(fig, path)
    return path


def write_plots(records: Sequence[Mapping], out_dir: str | Path, meta: Mapping | None = None) -> list[str]:
    """``profiles.png`` and ``convergence-<problem>.png`` into ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    if not records:
        return []
    problems = _problems_in_order(records, meta or {})
    paths = [str(plot_profiles(records, out_dir / "profiles.png", problems))]
    for p in problems:
        q = plot_convergence(records, p, out_dir / f"convergence-{safe_name(p)}.png")
        if q is not None:
            paths.append(str(q))
    return paths


# --------------------------------------------------------------------------------------------
# BENCHMARKS.md

_INTRO = """# Benchmarks

sbax against Ceres Solver on the same problems, machine and settings. Each section below is
written by `sbax bench --suite NAME` (see `src/sbax/bench/suite.py`); rerunning a suite
replaces its own section only. Raw results (`results.jsonl`) stay in the bench output folder.
"""


def update_benchmarks_md(path: str | Path, section: str, content: str) -> Path:
    """Replaces (or appends) the ``section`` of ``path`` between its begin/end markers; the rest
    of the file is kept as it is, and the file is replaced atomically. A ``path`` that exists and
    is not a regular file is a ValueError."""
    path = Path(path)
    begin, end = f"<!-- sbax-bench:{section}:begin -->", f"<!-- sbax-bench:{section}:end -->"
    block = f"{begin}\n{content.rstrip()}\n{end}\n"
    if path.exists() and not path.is_file():
        raise ValueError(f"{path} is not a regular file: cannot update its benchmark section")
    text = path.read_text() if path.is_file() else _INTRO
    if begin in text and end in text:
        pre, rest = text.split(begin, 1)
        _, post = rest.split(end, 1)
        text = pre + block + post.lstrip("\n")
    else:
        text = text.rstrip() + "\n\n" + block
    with atomic_output(path, make_parents=False) as tmp:
        tmp.write_text(text)
    return path


def repeat_spread(record: Mapping) -> str:
    times = record.get("repeat_times_s") or []
    if len(times) < 2:
        return ""
    return f"{min(times):.3g}–{max(times):.3g} s over {len(times)} repeats (median {statistics.median(times):.3g})"


