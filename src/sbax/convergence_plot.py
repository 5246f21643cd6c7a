"""``sbax plot``: convergence curves of one or more solver reports (``--report-json`` files).

Two panels: the cost against the cumulative solver time and the cost against the iteration,
both on a log cost axis, one curve per report. The cost of an iteration is the cost at its
end (the best so far; the loop is monotone), so unsuccessful steps show as flat segments.
Drawn with matplotlib's Agg backend into a PNG; no display is needed.

>>> import json, tempfile, os
>>> d = tempfile.mkdtemp()
>>> report = {"iterations": [{"iteration": 0, "cost": 10.0, "time_s": 0.1},
...                            {"iteration": 1, "cost": 2.0, "time_s": 0.3}]}
>>> _ = open(os.path.join(d, "r.json"), "w").write(json.dumps(report))
>>> plot_reports([os.path.join(d, "r.json")], os.path.join(d, "curves.png")).name
'curves.png'
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from sbax.errors import SbaxInputError
from sbax.io._text import atomic_write_bytes


@dataclass
class Curve:
    label: str
    iterations: list[int]
    times_s: list[float]
    costs: list[float]


def _number(value) -> float:
    """A cost or time from a report: floats, or the strings the report writes for non-finite values."""
    if isinstance(value, bool):
        raise TypeError("a boolean is not a number")
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        return float(value)  # "inf", "nan"
    raise TypeError(f"expected a number, found {type(value).__name__}")


def _default_label(report: dict, path: str) -> str:
    """``input method linear-solver (file)``, the method and linear solver the solve *used*
    (``options_used``; a fallback or an automatic choice differs from the one given, which is
    then named too), the given ones for a report without ``options_used``."""
    given = report.get("options_given") if isinstance(report.get("options_given"), dict) else {}
    used = report.get("options_used") if isinstance(report.get("options_used"), dict) else {}
    source = Path(str(report.get("input", ""))).name or Path(path).stem
    parts = [source]
    for key in ("method", "linear_solver"):
        value, asked = str(used.get(key) or given.get(key) or ""), str(given.get(key) or "")
        if value and value != "-":
            parts.append(value if not asked or asked in (value, "-") else f"{value} (given {asked})")
    label = " ".join(p for p in parts if p) or Path(path).stem
    return f"{label} ({Path(path).name})"


def read_curve(path: str | os.PathLike, label: str | None = None) -> Curve:
    """The iterations of a report; :class:`SbaxInputError` when it is not a usable report."""
    path = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SbaxInputError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SbaxInputError(path, f"cannot read: {exc}") from None
    try:
        report = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SbaxInputError(path, f"not JSON: {exc.msg}", line=exc.lineno) from None
    if not isinstance(report, dict) or not isinstance(report.get("iterations"), list):
        raise SbaxInputError(path,
                             "not a solver report: expected an object with an 'iterations' list "
                             "(sbax solve --report-json)")
    iterations, times, costs = [], [], []
    for k, it in enumerate(report["iterations"]):
        try:
            i, t, c = int(it["iteration"]), _number(it["time_s"]), _number(it["cost"])
        except (KeyError, TypeError, ValueError) as exc:
            raise SbaxInputError(path, f"iterations[{k}]: expected iteration, time_s and cost "
                                       f"({type(exc).__name__}: {exc})") from None
        if math.isfinite(c) and c > 0 and math.isfinite(t):
            iterations.append(i)
            times.append(t)
            costs.append(c)
    if not costs:
        raise SbaxInputError(path, "no iteration with a finite, positive cost to plot")
    if label is None:
        label = _default_label(report, path)
    return Curve(label, iterations, times, costs)


def plot_reports(paths: list[str | os.PathLike], output: str | os.PathLike, *, labels: list[str] | None = None,
                 title: str | None = None, dpi: int = 120) -> Path:
    """Draws the curves of ``paths`` into the PNG ``output`` (written atomically); returns its path."""
    if not paths:
        raise ValueError("no reports to plot")
    if labels is not None and len(labels) != len(paths):
        raise ValueError(f"{len(labels)} labels for {len(paths)} reports")
    curves = [read_curve(p, labels[k] if labels else None) for k, p in enumerate(paths)]

    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2), dpi=dpi)
    FigureCanvasAgg(fig)
    ax_time, ax_iter = fig.subplots(1, 2)
    for c in curves:
        ax_time.plot(c.times_s, c.costs, marker=".", linewidth=1.5, label=c.label)
        ax_iter.plot(c.iterations, c.costs, marker=".", linewidth=1.5, label=c.label)
    ax_time.set_xlabel("time (s, cumulative)")
    ax_iter.set_xlabel("iteration")
    for ax in (ax_time, ax_iter):
        ax.set_yscale("log")
        ax.set_ylabel("cost  ½ Σ ρ(‖r‖²)")
        ax.grid(True, which="both", alpha=0.3)
    ax_iter.legend(fontsize=8, loc="upper right")
    fig.suptitle(title or "convergence")
    fig.tight_layout()
    output = Path(output)

    def payload(f):
        fig.savefig(f, format="png")

    atomic_write_bytes(output, payload)
    return output
