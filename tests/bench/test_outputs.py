"""``sbax bench`` under the output rule: its folder and files are checked before any run, a
folder of someone else's files is refused, and the reports are written atomically.

Through the real entry point (:func:`sbax.cli.main`): the exact exit status, the one line,
and the checksums of what was there before.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from sbax.bench import report
from sbax.bench.cli import check_bench_outputs
from sbax.cli import main
from tests.bench.test_suite import _rec


def _sums(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(folder.rglob("*"))}


def _bench(args, capsys) -> tuple[int, list[str]]:
    status = main(["bench", *args])
    err = capsys.readouterr().err
    return status, err.splitlines()


def test_a_folder_of_other_files_is_refused_before_any_run(tmp_path, capsys):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "report.md").write_text("my own notes\n")  # a name the reports would take
    (user / "profiles.png").write_bytes(b"not a plot")
    before = _sums(tmp_path)
    status, lines = _bench(["--suite", "tiny", "--output-dir", str(user), "--no-benchmarks-md"], capsys)
    assert status == 2
    assert lines == [f"sbax: error: --output-dir {user} holds files that are not sbax bench results "
                     "(profiles.png, report.md); choose a new or empty folder"]
    assert _sums(tmp_path) == before


@pytest.mark.parametrize("case, message", [
    ("file", "sbax: error: --output-dir {path} exists and is not a folder"),
    ("missing-parent", "sbax: error: --output-dir {path}: the folder {parent} does not exist"),
    ("report-only-empty", "sbax: error: --report-only: {path}/results.jsonl does not exist: no results to report"),
    ("data-is-a-file",
     "sbax: error: --output-dir {path}: {path}/data is not a folder (the suite keeps its generated problems there)"),
    ("results-is-a-folder", "sbax: error: --output-dir {path}: {path}/results.jsonl is a folder, not a regular file"),
])  # fmt: skip
def test_bad_output_dirs_are_one_line_and_exit_2(tmp_path, capsys, case, message):
    path = tmp_path / "out"
    args = []
    if case == "file":
        path.write_text("x")
    elif case == "missing-parent":
        path = tmp_path / "no" / "out"
    elif case == "report-only-empty":
        args = ["--report-only"]
    elif case == "data-is-a-file":
        path.mkdir()
        (path / "results.jsonl").write_text("")
        (path / "data").write_text("x")
    elif case == "results-is-a-folder":
        (path / "results.jsonl").mkdir(parents=True)
    before = _sums(tmp_path)
    status, lines = _bench(["--suite", "tiny", "--output-dir", str(path), "--no-benchmarks-md", *args], capsys)
    assert status == 2
    assert lines == [message.format(path=path, parent=path.parent)]
    assert _sums(tmp_path) == before  # nothing created, nothing changed


@pytest.mark.parametrize("option, value, message", [
    ("--timeout", "nan", "sbax: error: bench: argument --timeout: expected a finite number, got 'nan'"),
    ("--timeout", "-1", "sbax: error: bench: argument --timeout: must be > 0, got '-1'"),
    ("--repeats", "0", "sbax: error: bench: argument --repeats: must be >= 1, got '0'"),
    ("--max-iterations", "x", "sbax: error: bench: argument --max-iterations: expected an integer, got 'x'"),
])  # fmt: skip
def test_bad_numbers_are_one_line_and_exit_2(tmp_path, capsys, option, value, message):
    status, lines = _bench(["--suite", "tiny", "--output-dir", str(tmp_path / "out"), option, value], capsys)
    assert status == 2 and lines[-1] == message and not (tmp_path / "out").exists()


def test_benchmarks_md_and_docs_bench_are_checked_first(tmp_path):
    (tmp_path / "BENCHMARKS.md").mkdir()
    with pytest.raises(ValueError,
                       match=r"^BENCHMARKS.md \(--no-benchmarks-md leaves it alone\) .* is a folder, expected a file "
                             r"name$"):
        check_bench_outputs(str(tmp_path / "out"), "tiny", repo_root=tmp_path)
    (tmp_path / "BENCHMARKS.md").rmdir()
    (tmp_path / "docs").write_text("x")
    with pytest.raises(ValueError,
                       match=r"^docs/bench \(--no-benchmarks-md leaves it alone\) .*: .*docs is not a folder$"):
        check_bench_outputs(str(tmp_path / "out"), "tiny", repo_root=tmp_path)
    check_bench_outputs(str(tmp_path / "out"), "tiny", repo_root=tmp_path, benchmarks_md=False)


def test_report_only_rebuilds_into_a_bench_folder(tmp_path, capsys):
    out = tmp_path / "bench"
    out.mkdir()
    records = [dict(_rec("p", "sbax-lm-sparse-schur"), suite="tiny"),
               dict(_rec("p", "ceres-sparse-schur"), suite="tiny")]
    (out / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    status, _ = _bench(["--suite", "tiny", "--output-dir", str(out), "--report-only", "--no-benchmarks-md"], capsys)
    assert status == 0
    assert {p.name for p in out.iterdir()} == {"results.jsonl", "report.md", "profiles.png", "convergence-p.png"}


def test_a_plot_that_fails_leaves_the_previous_one_and_no_temporary(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    records = [_rec("p", "sbax-lm-sparse-schur"), _rec("p", "ceres-sparse-schur")]
    report.write_plots(records, tmp_path, {"problems": ["p"]})
    before = _sums(tmp_path)

    def full_disk(self, *args, **kwargs):
        Path(args[0]).write_bytes(b"half a PNG")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", full_disk)
    with pytest.raises(OSError, match="No space left"):
        report.write_plots(records, tmp_path, {"problems": ["p"]})
    assert _sums(tmp_path) == before


def test_benchmarks_md_keeps_the_other_sections_and_is_replaced_atomically(tmp_path, monkeypatch):
    md = tmp_path / "BENCHMARKS.md"
    md.write_text("# Benchmarks\n\nhand-written notes\n")
    report.update_benchmarks_md(md, "tiny", "## tiny\n\none")
    text = md.read_text()
    assert "hand-written notes" in text and "one" in text

    def fail(self, *args, **kwargs):
        self.write_bytes(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_text", fail)
    with pytest.raises(OSError):
        report.update_benchmarks_md(md, "tiny", "## tiny\n\ntwo")
    monkeypatch.undo()
    assert md.read_text() == text and [p.name for p in tmp_path.iterdir()] == ["BENCHMARKS.md"]
    with pytest.raises(ValueError, match="is not a regular file"):
        report.update_benchmarks_md(tmp_path, "tiny", "x")


def test_a_first_run_stopped_early_can_be_run_again(tmp_path):
    out = tmp_path / "bench"
    (out / "data").mkdir(parents=True)  # problems prepared, no result yet
    check_bench_outputs(str(out), "tiny", benchmarks_md=False)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds files that are not sbax bench results"):
        check_bench_outputs(str(out), "tiny", benchmarks_md=False)


def test_the_ablation_plot_is_atomic(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from sbax.bench import ablation

    names = {ablation.sweep_solver(c, g) for c in ablation.CLUSTERINGS for g in ablation.GAMMAS}
    records = [_rec("p", s) for s in sorted(names | set(ablation.CORRECTION_SOLVERS + ablation.FIXED_SOLVERS))]
    [path] = ablation.plot(records, tmp_path)
    assert Path(path).name == "ablation-p.png"
    before = _sums(tmp_path)

    def full_disk(self, *args, **kwargs):
        Path(args[0]).write_bytes(b"half a PNG")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", full_disk)
    with pytest.raises(OSError, match="No space left"):
        ablation.plot(records, tmp_path)
    assert _sums(tmp_path) == before


def test_evals_report_only_rewrites_its_report_atomically(tmp_path, capsys, monkeypatch):
    out = tmp_path / "bench"
    out.mkdir()
    (out / "evals.jsonl").write_text("")
    status, _ = _bench(["--suite", "evals", "--output-dir", str(out), "--report-only", "--no-benchmarks-md"], capsys)
    assert status == 0 and (out / "evals.md").is_file()
    before = _sums(tmp_path)

    def fail(self, *args, **kwargs):
        self.write_bytes(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_text", fail)
    with pytest.raises(OSError):
        from sbax.bench.evals import run_evals

        run_evals(out, benchmarks_md=False, report_only=True, log=lambda *a: None)
    monkeypatch.undo()
    assert _sums(tmp_path) == before


def test_memory_section_publishes_its_figures(tmp_path, monkeypatch):
    """--report-only of the memory suite into a project: BENCHMARKS.md's section links the profiles,
    the convergence plots and the memory plot, each copied into docs/bench as memory-<name>."""
    from sbax.bench import memory_sweep as mem
    from sbax.bench.suite import run_suite

    project = tmp_path / "project"
    out = project / "bench-results"
    out.mkdir(parents=True)
    monkeypatch.setenv("SBAX_PROJECT_ROOT", str(project))
    records = []
    for name, cams in mem.SWEEP:
        for solver, slope in (("sbax-lm-iterative-schur", 500.0), ("ceres-iterative-schur", 800.0)):
            rec = _rec(name, solver, n=1000 * cams, peak_rss_mb=700.0 + slope * 1000 * cams / 2**20)
            records.append(dict(rec, suite="memory"))
    (out / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    assert run_suite("memory", out, report_only=True, log=lambda *a: None) == 0
    section = (project / "BENCHMARKS.md").read_text()
    assert "### Peak memory against observations" in section
    assert "| `sbax-lm-iterative-schur` | 500 | 700 | 4 |" in section
    assert (project / "docs" / "bench" / "memory-memory.png").is_file()
    assert "(docs/bench/memory-memory.png)" in section and "(docs/bench/memory-profiles.png)" in section
