"""``sbax bench``: the benchmark suite's command line (see sbax.bench.suite).

The output folder follows the output rule of the other commands (:mod:`sbax.io.outputs`),
checked before any run: ``--output-dir`` is a new folder (in a writable one), an empty folder,
or a folder of earlier ``sbax bench`` results (it holds ``results.jsonl``, ``evals.jsonl``, ``api.jsonl`` or
a ``suite-*.json``, or only the ``data/`` of a first run stopped early); a folder of other
files is refused, so that the reports never replace a file that is not theirs. The files it
writes there (and ``BENCHMARKS.md``, ``docs/bench/`` unless ``--no-benchmarks-md``) must be
regular files in writable folders. The plots and ``BENCHMARKS.md`` are written atomically
(:mod:`sbax.bench.report`).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

#: The files ``sbax bench`` writes in its output folder (besides ``convergence-*.png`` and,
#: per suite, ``suite-<name>.json``); ``data/`` holds the generated problems.
BENCH_FILES = ("results.jsonl", "report.md", "profiles.png", "evals.jsonl", "evals.md", "api.jsonl", "api.md")


def _names(text: str | None) -> list[str] | None:
    if not text:
        return None
    return [t.strip() for t in text.split(",") if t.strip()]


def add_bench_parser(sub) -> None:
    from sbax.arguments import AT_LEAST_ONE, POSITIVE

    p = sub.add_parser("bench", help="the benchmark suite (sbax against Ceres, side by side)")
    p.add_argument("--suite", default="quick", help="tiny | quick | full | evals | api (see sbax.bench.suite.SUITES)")
    p.add_argument("--output-dir", default="bench-results", help="where the runs' results, logs and reports go")
    p.add_argument("--data-dir", help="the real BAL files (default: $SBAX_BAL_DATA, else ../shared/data/bal beside the project)")
    p.add_argument("--problems", help="comma-separated problem names (default: the suite's)")
    p.add_argument("--solvers", help="comma-separated solver names (default: the suite's)")
    p.add_argument("--repeats", type=AT_LEAST_ONE, help="runs per (problem, solver) (evals: timing repeats)")
    p.add_argument("--timeout", type=POSITIVE, help="wall-clock timeout per run, seconds (default: the suite's)")
    p.add_argument("--max-iterations", type=AT_LEAST_ONE, help="override the suite's iteration limit")
    p.add_argument("--report-only", action="store_true", help="rebuild the reports from the existing results.jsonl")
    p.add_argument("--no-benchmarks-md", action="store_true", help="do not write BENCHMARKS.md / docs/bench/")
    p.add_argument("--list", action="store_true", help="list the suites, problems and solvers, and exit")
    p.set_defaults(func=cmd_bench)


def _list() -> int:
    from sbax.bench.suite import PROBLEMS, SOLVERS, SUITES, sbax_unavailable

    print("suites:")
    for s in SUITES.values():
        print(f"  {s.name:<8s} {s.description}")
        print(f"           problems: {', '.join(s.problems)}")
        print(f"           solvers:  {', '.join(s.solvers)}")
    print("  evals    residual + Jacobian evaluations per second (micro-benchmark)")
    print("  api      small problems (Rosenbrock, the pose-graph example) through the API against SciPy least_squares")
    print("problems:")
    for p in PROBLEMS.values():
        print(f"  {p.name:<22s} {p.description}")
    print("solvers:")
    for s in SOLVERS.values():
        why = sbax_unavailable(s) if s.backend == "sbax" else None
        print(f"  {s.name:<26s} {s.description}" + (f"  [unavailable: {why}]" if why else ""))
    return 0


def _is_bench_folder(folder: Path) -> bool:
    """Holds earlier results, or nothing but ``data/`` (a first run stopped before its first result)."""
    if any((folder / name).is_file() for name in ("results.jsonl", "evals.jsonl", "api.jsonl")) or any(folder.glob("suite-*.json")):
        return True
    return all(p.name == "data" and p.is_dir() for p in folder.iterdir())


def check_bench_outputs(output_dir: str, suite: str, *, report_only: bool = False, benchmarks_md: bool = True,
                        repo_root: Path | None = None) -> None:
    """Raises ValueError (one line naming the option and the path) when ``sbax bench`` could not
    write its outputs safely; see the module's docstring."""
    from sbax.io.outputs import OutputSpec, check_outputs

    specs = [OutputSpec("--output-dir", output_dir, kind="folder", writes=(*BENCH_FILES, f"suite-{suite}.json"))]
    if benchmarks_md:
        if repo_root is None:
            from sbax.bench.records import project_root

            repo_root = project_root()
        why = " (--no-benchmarks-md leaves it alone)"
        specs += [OutputSpec("BENCHMARKS.md" + why, str(repo_root / "BENCHMARKS.md")),
                  OutputSpec("docs/bench" + why, str(repo_root / "docs" / "bench"), kind="folder")]
    check_outputs(specs, [])  # also refuses an empty path
    folder = Path(os.path.realpath(output_dir))
    results = folder / {"evals": "evals.jsonl", "api": "api.jsonl"}.get(suite, "results.jsonl")
    if report_only and not results.is_file():
        raise ValueError(f"--report-only: {results} does not exist: no results to report")
    if not folder.is_dir():
        return
    data = folder / "data"
    if data.exists() and not data.is_dir():
        raise ValueError(f"--output-dir {output_dir}: {data} is not a folder (the suite keeps its generated problems there)")
    if not _is_bench_folder(folder):
        others = sorted(p.name for p in folder.iterdir())
        shown = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
        raise ValueError(f"--output-dir {output_dir} holds files that are not sbax bench results ({shown}); "
                         "choose a new or empty folder")


def cmd_bench(args) -> int:
    from sbax.bench.suite import run_suite

    if args.list:
        return _list()
    check_bench_outputs(args.output_dir, args.suite, report_only=args.report_only, benchmarks_md=not args.no_benchmarks_md)
    from sbax.bench.records import display

    command = display(list(sys.argv)) if sys.argv[1:2] == ["bench"] else None
    return run_suite(
        args.suite, args.output_dir, problems=_names(args.problems), solvers=_names(args.solvers), repeats=args.repeats,
        timeout_s=args.timeout, max_iterations=args.max_iterations, report_only=args.report_only,
        benchmarks_md=not args.no_benchmarks_md, command=command, data_dir=args.data_dir,
    )  # fmt: skip
