"""The ``sbax`` command line (the contract is in DESIGN.md)."""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

from sbax.arguments import (
    AT_LEAST_ONE,
    COUNT,
    MAX_SEED,
    NON_NEGATIVE,
    PATH_HELP,
    POSITIVE,
    SEED,
    THREADS,
    ArgumentParser,
    HelpFormatter,
    add_solve_options,
    ba_options_from_args,
    float_in,
    int_in,
    options_from_args,
    solve_arguments,
    values,
)
from sbax.diagnostics import require_observations, scene_statistics
from sbax.enums import RotationUpdate
from sbax.errors import ExecutionError, SbaxInputError
from sbax.synth import SceneKind

log = logging.getLogger("sbax")


def _print_table_callback(verbose: int, progress=None):
    from sbax.summary import TABLE_HEADER, format_iteration

    if verbose < 2:
        return []
    show = progress.print if progress is not None else (lambda text: print(text, flush=True))
    show(TABLE_HEADER)

    def cb(it):
        show(format_iteration(it))

    return [cb]


def _write_csv(path: str, summary) -> None:
    from sbax.io._text import atomic_write_bytes

    rows = [it.to_dict() for it in summary.iterations]
    fields = list(rows[0].keys()) if rows else ["iteration"]

    def payload(f):
        import io

        text = io.StringIO()
        w = csv.DictWriter(text, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow(r)
        f.write(text.getvalue().encode())

    atomic_write_bytes(path, payload)


def _report(summary) -> dict:
    """The summary as JSON, with what ran it (version, commit, command line)."""
    from sbax.version import provenance

    return {**summary.to_dict(), **provenance()}


def _write_json(path: str, obj) -> None:
    from sbax.io._text import atomic_write_bytes

    atomic_write_bytes(path, lambda f: f.write(json.dumps(obj, indent=1).encode()))


def _checkpoint_fingerprint(problem, options, args) -> dict[str, str]:
    from sbax.checkpoint import problem_fingerprint

    extra = {"seed": args.seed, "loss": args.loss, "rotation_update": args.rotation_update, "dtype": args.dtype,
             "fix_intrinsics": args.fix_intrinsics, "refine_principal_point": args.refine_principal_point}
    return problem_fingerprint(problem, options.given(), extra)


def run_solve(scene, args, *, input_path: str | None, progress=None, meter=None):
    """Solves a scene with the CLI options (checkpointing and resuming as they say), its memory
    by phase into ``meter`` (a :class:`sbax.memory.MemoryMeter`) when given.
    Returns (refined scene, summary)."""
    import torch

    from sbax.ba import problem_from_scene, scene_with_values
    from sbax.solver import solve

    phase = meter.phase if meter is not None else (lambda name: contextlib.nullcontext())

    torch.manual_seed(args.seed)
    problem_options = ba_options_from_args(args)
    with phase("problem"):
        problem = problem_from_scene(scene, problem_options)
    options = options_from_args(args)
    callbacks = _print_table_callback(args.verbose, progress)
    if meter is not None:
        callbacks.append(meter.mark)
    if progress is not None:
        callbacks.append(progress.iteration_callback())
    checkpoint_dir = getattr(args, "checkpoint", None) or getattr(args, "resume", None)
    checkpointer, resume = None, None
    if checkpoint_dir and str(args.method) not in ("lm", "dogleg", "stba"):
        raise ValueError("--checkpoint/--resume: the trust-region methods (lm, dogleg, stba) checkpoint, --method "
                         f"{args.method} does not")
    if checkpoint_dir:
        from sbax.checkpoint import Checkpointer, read_checkpoint

        fingerprint = _checkpoint_fingerprint(problem, options, args)
        if args.resume:
            resume = read_checkpoint(args.resume, fingerprint, problem=problem, options=options.trust_region)
            print(f"sbax: resuming {args.resume} at iteration {resume.iteration}, cost {resume.cost:.9e} (verified)",
                  file=sys.stderr)
            if args.verbose >= 2:
                from sbax.summary import format_iteration

                for record in resume.records:
                    (progress.print if progress is not None else print)(format_iteration(record))
        checkpointer = Checkpointer(checkpoint_dir, fingerprint, every=args.checkpoint_every)
    from sbax.cameras import RigReprojectionError
    from sbax.warmup import warm_up_rig_kernel, warm_up_solve

    with phase("kernels"):
        warm_up_solve(options, problem_options, scene)  # this solve's kernels compiled or loaded, before its clock
        if any(isinstance(rg.function, RigReprojectionError) for rg in problem.residual_groups):
            warm_up_rig_kernel()
    from sbax.memory import COMPILER_LIBRARIES, release_library_pages

    release_library_pages(COMPILER_LIBRARIES)  # the compiler's pages: the solve runs loaded kernels only
    try:
        with phase("solve"):
            values, summary = solve(problem, options, callbacks=callbacks,
                                    state_callbacks=[checkpointer] if checkpointer is not None else None, resume=resume)
    finally:
        if checkpointer is not None:
            checkpointer.close()  # the last state reached, also after Ctrl-C
    summary.problem_info = {"num_cameras": scene.num_cameras, "num_points": scene.num_points,
                            "num_observations": scene.num_observations}
    if input_path is not None:
        summary.problem_info["input"] = str(input_path)
    if resume is not None:
        summary.problem_info["resumed_from"] = {"checkpoint": str(args.resume), "iteration": resume.iteration}
    if checkpointer is not None and checkpointer.error is not None:
        summary.problem_info["checkpoint_error"] = f"{checkpointer.directory}: {checkpointer.error}"
    refined = scene_with_values(scene, values)
    return refined, summary


# --------------------------------------------------------------------------------------------
# Inputs and outputs: checked before any work (sbax.io.outputs has the rule).
# --------------------------------------------------------------------------------------------


def _require_input(path: str) -> None:
    """The input exists (a file or a COLMAP folder); the reader checks the rest."""
    if not path or not os.path.lexists(path):
        raise SbaxInputError(path or "''", "no such file or folder")
    if not os.path.exists(path):
        raise SbaxInputError(path, "a symbolic link to nothing")


def _require_regular(path: str) -> None:
    """A file to read is a regular file (a FIFO would hang the read, a device never end)."""
    from sbax.io._text import read_bytes

    _require_input(path)
    if not os.path.isfile(path):
        read_bytes(path)  # raises the reader's one line: a folder, a FIFO, a device


SCENE_OUTPUTS = ("a BAL file (.txt, .bz2, .gz), a Bundler .out, a .ply point cloud, or an existing folder "
                 "for a COLMAP model")


def _scene_output(flag: str, path: str, like_input: str | None = None, fmt: str | None = None):
    """(OutputSpec, format) of a scene output: ``fmt`` when given, else an existing folder's model
    format (an empty folder: the input's COLMAP format, else text), else the suffix's. A path
    without a suffix that is no folder is refused, unless the input is a COLMAP model (then it is
    a new folder in the input's format) or ``fmt`` names the format: it never silently becomes BAL."""
    from sbax.io.formats import save_format
    from sbax.io.outputs import OutputSpec

    if not path.strip():
        raise ValueError(f"{flag}: empty path")
    target = Path(path)
    input_is_model = like_input is not None and Path(like_input).is_dir()
    if fmt is not None:
        like = fmt
    elif target.is_dir():
        # a model folder is replaced in its own format (else the old one shadows it), a new one in the input's
        holds_model = any((target / name).exists() for name in ("cameras.txt", "cameras.bin"))
        like = str(target) if holds_model else (like_input if input_is_model else None)
    elif not target.suffix:
        if not input_is_model:
            raise ValueError(f"{flag} {path}: no suffix and no such folder; name {SCENE_OUTPUTS}")
        like = like_input
    else:
        like = None
    try:
        fmt = save_format(path, like=like)
    except ValueError as exc:
        raise ValueError(f"{flag} {path}: {str(exc).removeprefix(str(path) + ': ')}") from None
    if fmt in ("colmap", "colmap-binary"):
        from sbax.io.colmap import model_file_names

        return OutputSpec(flag, path, kind="folder", writes=model_file_names(binary=fmt == "colmap-binary")), fmt
    return OutputSpec(flag, path), fmt


def _check_model(flag: str, path: str, fmt: str, camera_model) -> None:
    """The format can hold the scene's cameras (checked right after loading, before the work)."""
    from sbax.io.formats import check_camera_model

    try:
        check_camera_model(path, fmt, camera_model)
    except ValueError as exc:
        raise ValueError(f"{flag} {exc}") from None


def _solve_outputs(args):
    """The outputs of ``sbax solve`` in the order they are written, and the --output format."""
    from sbax.checkpoint import INFO_FILE, STATE_FILE
    from sbax.io.outputs import OutputSpec

    specs, fmt = [], None
    if args.output is not None:
        spec, fmt = _scene_output("--output", args.output, args.path)
        specs.append(spec)
    if args.report_json is not None:
        specs.append(OutputSpec("--report-json", args.report_json))
    if args.log_csv is not None:
        specs.append(OutputSpec("--log-csv", args.log_csv))
    folder = args.checkpoint if args.checkpoint is not None else args.resume
    if folder is not None:
        specs.append(OutputSpec("--checkpoint" if args.checkpoint else "--resume", folder, kind="folder",
                                writes=(STATE_FILE, INFO_FILE)))
    return specs, fmt


def _check_outputs(args):
    """Nothing is written over the input unless asked: --output only with --overwrite, the
    report, log and checkpoint never; every output checked before the scene is even read."""
    from sbax.io.outputs import check_outputs

    specs, fmt = _solve_outputs(args)
    check_outputs(specs, [args.path], may_replace=("--output",) if args.overwrite else (),
                  replace_hint={"--output": "pass --overwrite to replace it (atomically)"})
    if args.resume and args.checkpoint and os.path.realpath(args.resume) != os.path.realpath(args.checkpoint):
        log.warning("--resume %s and --checkpoint %s differ: new checkpoints go to %s", args.resume, args.checkpoint,
                    args.checkpoint)
    return fmt


def _validate_solve_options(args) -> None:
    """Builds and validates the options the solve will use, so a bad combination fails before any work."""
    ba_options_from_args(args)
    options_from_args(args).validate()


def _write_outputs(writes) -> list[str]:
    """Runs each ``(flag, path, write)`` in order, also after one fails; returns the failures as lines."""
    failures = []
    for flag, path, write in writes:
        try:
            write()
        except (OSError, ValueError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            failures.append(f"cannot write {flag} {path}: {why}")
    return failures


def cmd_solve(args) -> int:
    from sbax.error_measures import solve_error_table, solve_errors
    from sbax.io.formats import load_scene, save_scene
    from sbax.memory import MemoryMeter, give_back_freed_arrays, release_library_pages
    from sbax.progress import Progress
    from sbax.summary import TerminationType

    give_back_freed_arrays()
    meter = MemoryMeter()
    _require_input(args.path)
    with meter.phase("imports"):  # the solver's modules (torch, numba) and the options they check
        import sbax.ba  # noqa: F401
        import sbax.solver  # noqa: F401

        release_library_pages()  # what loaded outside the hook at torch's import (sbax.memory)
        _validate_solve_options(args)
    fmt = _check_outputs(args)
    with Progress(enabled=False if args.no_progress else None, max_num_iterations=args.max_iterations) as progress:
        with progress.phase(f"loading {args.path}"), meter.phase("load"):
            scene = load_scene(args.path)
        require_observations(scene, args.path, "solve")
        if args.output:
            _check_model("--output", args.output, fmt, scene.camera_model)
        if args.verbose >= 1:
            for warning in _scene_warnings(scene):
                progress.print(f"sbax: warning: {warning}", sys.stderr)
        with progress.phase("solving"):
            refined, summary = run_solve(scene, args, input_path=args.path, progress=progress, meter=meter)
        errors = solve_errors(scene, refined, fmt) if (args.verbose >= 1 or args.report_json) and summary.usable else {}
        if args.verbose >= 1:
            progress.print(summary.full_report())
            if errors:
                progress.print(solve_error_table(errors, scene.num_observations))
        writes, code = [], 0
        if args.output:  # the refined solution first: a failing report never costs it
            if summary.usable:
                writes.append(("--output", args.output, lambda: save_scene(args.output, refined, like=fmt)))
            else:
                progress.print(f"sbax: not writing {args.output}: the solution is not usable ({summary.message})",
                               sys.stderr)
                code = 1
        if args.report_json:
            report = _report(summary)
            report.update(errors)
            report["peak_rss_mb"] = meter.peak_mb  # the process's peak up to the report (its writing excluded)
            report["memory"] = meter.to_dict()
            writes.append(("--report-json", args.report_json, lambda: _write_json(args.report_json, report)))
        if args.log_csv:
            writes.append(("--log-csv", args.log_csv, lambda: _write_csv(args.log_csv, summary)))
        with progress.phase("writing the outputs"):
            failures = _write_outputs(writes)
    if "checkpoint_error" in summary.problem_info:
        failures.append(f"cannot write the checkpoint {summary.problem_info['checkpoint_error']}")
    for line in failures:
        print(f"sbax: error: {line}", file=sys.stderr)
    if summary.termination_type == TerminationType.USER_INTERRUPT:
        name, status = _interrupt_status(summary.message)
        kept = [p for p in (args.output, args.report_json, args.checkpoint or args.resume) if p]
        print(f"sbax: interrupted ({name}); the best point reached is kept{' in ' + ', '.join(kept) if kept else ''}",
              file=sys.stderr)
        return status
    if failures:
        return 2
    return code if code else (0 if summary.termination_type != TerminationType.FAILURE else 1)


def _scene_warnings(scene) -> list[str]:
    """The diagnostics that need no residuals (cheap; printed before a solve)."""
    from sbax.diagnostics import scene_diagnostics

    return [w.message for w in scene_diagnostics(scene)]


def cmd_info(args) -> int:
    from sbax.error_measures import info_error_lines
    from sbax.io.formats import load_scene

    _require_input(args.path)
    scene = load_scene(args.path)
    require_observations(scene, args.path, "report")
    stats = scene_statistics(scene)
    if args.json:
        print(json.dumps(stats, indent=1))
        return 0
    print(f"{args.path}")
    models = stats.get("colmap_camera_models")
    held = f"; COLMAP models {', '.join(f'{n} {k}' for k, n in models.items())}" if models else ""
    print(f"  camera model        {stats['camera_model']} ({stats['num_intrinsics_groups']} intrinsics groups{held})")
    print(f"  cameras             {stats['num_cameras']}")
    print(f"  points              {stats['num_points']}")
    print(f"  observations        {stats['num_observations']}")
    t, c = stats["track_length"], stats["observations_per_camera"]
    if t:
        print(f"  track length        min {t['min']}  median {t['median']:g}  mean {t['mean']:.2f}  max {t['max']}")
    if c:
        print(f"  obs per camera      min {c['min']}  median {c['median']:g}  mean {c['mean']:.1f}  max {c['max']}")
    print(f"  initial cost        {stats['initial_cost']:.9e}")
    for line in info_error_lines(stats):
        print(f"  {line}")
    for w in stats["warnings"]:
        print(f"  warning: {w}")
    return 0


def cmd_plot(args) -> int:
    from sbax.convergence_plot import plot_reports
    from sbax.io.outputs import OutputSpec, check_outputs

    check_outputs([OutputSpec("--output", args.output, suffixes=(".png",))], args.reports)
    for report in args.reports:
        _require_regular(report)
    out = plot_reports(args.reports, args.output, labels=args.label, title=args.title)
    print(f"sbax: {len(args.reports)} convergence curve{'s' if len(args.reports) != 1 else ''} -> {out}")
    return 0


def cmd_check_jacobians(args) -> int:
    from sbax.ba import BundleAdjustmentOptions, problem_from_scene
    from sbax.io.formats import load_scene
    from sbax.jacobian_check import compare_jacobians

    _require_input(args.path)
    scene = load_scene(args.path)
    require_observations(scene, args.path, "check")
    problem = problem_from_scene(scene, BundleAdjustmentOptions(rotation_update=args.rotation_update))
    rows = compare_jacobians(problem, max_residuals=args.max_residuals, seed=args.seed)
    ok = True
    print(f"{'group':<14s}{'argument':<12s}{'analytic/autodiff':>20s}{'analytic/FD':>16s}{'autodiff/FD':>16s}")
    for r in rows:
        print(f"{r.group:<14s}{r.argument:<12s}{r.analytic_vs_autodiff:>20.3e}"
              f"{r.analytic_vs_finite_differences:>16.3e}{r.autodiff_vs_finite_differences:>16.3e}")
        ok = ok and r.analytic_vs_autodiff <= 1e-10 and r.analytic_vs_finite_differences <= args.fd_tolerance
    print("OK" if ok else "MISMATCH")
    return 0 if ok else 1


def _spec_from_args(args):
    from sbax.synth import NAMED_SPECS, SynthSpec

    if args.spec:
        if args.spec not in NAMED_SPECS:
            raise ValueError(f"unknown --spec {args.spec!r}; named specs: {', '.join(NAMED_SPECS)}")
        spec = NAMED_SPECS[args.spec]
        changes = {k: v for k, v in (("seed", args.seed_override),) if v is not None}
        return replace(spec, **changes) if changes else spec
    return SynthSpec(
        kind=args.kind, num_cameras=args.cameras, num_points=args.points, seed=args.seed_override or 0,
        pixel_noise=args.pixel_noise, outlier_fraction=args.outlier_fraction,
    )


def cmd_synth(args) -> int:
    from sbax.io.formats import save_scene
    from sbax.io.outputs import check_outputs
    from sbax.io.scene import CameraModel
    from sbax.synth import generate_scene

    spec_out, fmt = _scene_output("--output", args.output)
    check_outputs([spec_out], [])
    _check_model("--output", args.output, fmt, CameraModel.SNAVELY)  # what synth generates
    spec = _spec_from_args(args)
    t0 = time.perf_counter()
    scene = generate_scene(spec)
    save_scene(args.output, scene, like=fmt)
    print(f"{spec.name}: {scene.num_cameras} cameras, {scene.num_points} points, {scene.num_observations} observations "
          f"-> {args.output} ({time.perf_counter() - t0:.1f} s)")
    return 0


def cmd_perturb(args) -> int:
    from sbax.io.formats import load_scene, save_scene
    from sbax.io.outputs import check_outputs
    from sbax.synth import perturb_scene

    _require_input(args.path)
    spec_out, fmt = _scene_output("--output", args.output, args.path)
    check_outputs([spec_out], [args.path], replace_hint={"--output": "perturb never overwrites its input"})
    scene = load_scene(args.path)
    _check_model("--output", args.output, fmt, scene.camera_model)
    out = perturb_scene(scene, point_sigma=args.point_sigma, camera_sigma=args.camera_sigma,
                        rotation_sigma=args.rotation_sigma, seed=args.seed)
    save_scene(args.output, out, like=fmt)
    print(f"perturbed {args.path} -> {args.output}")
    return 0


def cmd_convert(args) -> int:
    """Reads IN, changes the camera model where OUT's format needs it (exactly, or refused in one
    line), and writes OUT under the output rule; what the conversion gives up in one warning line."""
    from sbax.io.convert import convert_for_format
    from sbax.io.formats import detect_format, load_scene, save_scene
    from sbax.io.outputs import check_outputs

    _require_input(args.input)
    spec, fmt = _scene_output("OUT", args.output, args.input, None if args.format == "auto" else args.format)
    check_outputs([spec], [args.input], replace_hint={"OUT": "convert never replaces its input; choose another path"})
    existing = [p for p in spec.files() if p.exists()]
    if existing and not args.overwrite:
        shown = args.output if spec.kind == "file" else f"{args.output} (holds {existing[0].name})"
        raise ValueError(f"OUT {shown} exists; pass --overwrite to replace it (atomically)")
    source = detect_format(args.input)
    scene = load_scene(args.input)
    try:
        converted, notes = convert_for_format(scene, fmt)
    except ValueError as exc:
        raise ValueError(f"cannot convert {args.input} ({source}) to {fmt}: {exc}") from None
    if notes:
        print(f"sbax: warning: {args.input} -> {args.output}: {'; '.join(notes)}", file=sys.stderr)
    save_scene(args.output, converted, like=fmt)
    print(f"{args.input} ({source}, {scene.camera_model}) -> {args.output} ({fmt}, {converted.camera_model}): "
          f"{converted.num_cameras} cameras, {converted.num_points} points, {converted.num_observations} observations")
    return 0


def cmd_demo(args) -> int:
    """The embedded default: a seeded synthetic scene, perturbed, solved, and compared."""
    from sbax.io.outputs import OutputSpec, check_outputs
    from sbax.synth import SynthSpec, generate_scene, perturb_scene

    if args.report_json:
        check_outputs([OutputSpec("--report-json", args.report_json)], [])

    spec = SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=args.cameras, num_points=args.points, seed=args.seed,
                     num_landmarks=4)
    truth = generate_scene(spec)
    scene = perturb_scene(truth, point_sigma=0.05, camera_sigma=0.05, rotation_sigma=0.002, seed=args.seed + 1)
    print(f"sbax demo: {spec.name}: {scene.num_cameras} cameras, {scene.num_points} points, "
          f"{scene.num_observations} observations,")
    print("perturbed (points and camera centres sigma 0.05, rotations 0.002 rad); solving with LM + sparse Schur:\n")
    solve_args = solve_arguments(max_iterations=args.max_iterations, threads=args.threads)
    refined, summary = run_solve(scene, solve_args, input_path=None)
    print(summary.full_report())
    truth_stats = scene_statistics(truth)
    final_mse = 2.0 * summary.final_cost / scene.num_observations
    print(f"\nMSE: perturbed {2.0 * summary.initial_cost / scene.num_observations:.4e} -> solved {final_mse:.4e}"
          f" (ground truth with pixel noise {spec.pixel_noise}: {truth_stats['mean_squared_error']:.4e})")
    if args.report_json:
        _write_json(args.report_json, _report(summary))
    return 0 if summary.usable else 1


def cmd_warm_up(args) -> int:
    from sbax.kernels import HAVE_NUMBA
    from sbax.warmup import warm_up_all

    if not HAVE_NUMBA:
        print("sbax warm-up: numba is not available (or SBAX_NO_NUMBA is set): nothing to compile")
        return 0
    print("sbax warm-up: compiling the CPU kernels for this CPU (or loading them from numba's cache)")
    seconds = warm_up_all(report=print if args.verbose else (lambda line: None))
    print(f"sbax warm-up: done in {seconds:.1f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from sbax.version import version_line

    parser = ArgumentParser(prog="sbax", description="Large-scale bundle adjustment and nonlinear least squares.",
                                     formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=version_line(),
                        help="print the version (and commit) and exit")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="sizes, camera model, initial cost, track-length statistics")
    p.add_argument("path", help=PATH_HELP)
    p.add_argument("--json", action="store_true", help="print the statistics as JSON")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("solve", help="solve a problem")
    p.add_argument("path", help=PATH_HELP)
    add_solve_options(p)
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("plot", help="convergence curves (cost against time and iteration) of solver reports, as PNG")
    p.add_argument("reports", nargs="+", metavar="REPORT.json", help="files written by sbax solve --report-json")
    p.add_argument("--output", required=True, help="the PNG to write")
    p.add_argument("--label", action="append",
                   help="a legend label per report, in order (default: input, method, solver)")
    p.add_argument("--title", help="the figure's title")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("check-jacobians", help="analytic vs autodiff vs finite differences")
    p.add_argument("path", help=PATH_HELP)
    p.add_argument("--max-residuals", type=AT_LEAST_ONE, default=2000,
                   help="compare on a seeded sample of this many residuals")
    p.add_argument("--rotation-update", default="additive", choices=values(RotationUpdate), help="as in sbax solve")
    p.add_argument("--fd-tolerance", type=POSITIVE, default=1e-5,
                   help="largest relative difference to finite differences that passes")
    p.add_argument("--seed", type=SEED, default=0, help="seed of the residual sample")
    p.set_defaults(func=cmd_check_jacobians)

    p = sub.add_parser("synth", help="write a seeded synthetic scene (BAL)")
    p.add_argument("--spec", help="a named spec (see sbax.synth.NAMED_SPECS)")
    p.add_argument("--kind", default="community", choices=values(SceneKind),
                   help="sequential: a street or corridor; community: landmarks seen by a community of photographers")
    p.add_argument("--cameras", type=AT_LEAST_ONE, default=100, help="cameras generated")
    p.add_argument("--points", type=AT_LEAST_ONE, default=10000, help="points generated")
    p.add_argument("--pixel-noise", type=NON_NEGATIVE, default=0.5,
                   help="standard deviation of the observation noise, pixels")
    p.add_argument("--outlier-fraction", type=float_in(0.0, 1.0), default=0.0,
                   help="fraction of observations made gross outliers")
    p.add_argument("--seed", dest="seed_override", type=SEED, default=None,
                   help="the generator's seed (default: the spec's, or 0)")
    p.add_argument("--output", required=True, help="the BAL file to write")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("perturb", help="Gaussian noise on points and camera centres")
    p.add_argument("path", help=PATH_HELP)
    p.add_argument("--point-sigma", type=NON_NEGATIVE, required=True, help="standard deviation of the noise on points")
    p.add_argument("--camera-sigma", type=NON_NEGATIVE, required=True,
                   help="standard deviation of the noise on camera centres")
    p.add_argument("--rotation-sigma", type=NON_NEGATIVE, default=0.0,
                   help="standard deviation of the noise on rotations, radians")
    p.add_argument("--seed", type=SEED, default=0, help="the noise's seed")
    p.add_argument("--output", required=True, help="the file to write (never the input)")
    p.set_defaults(func=cmd_perturb)

    p = sub.add_parser("convert", help="convert a scene between BAL, Bundler, COLMAP (text or binary) and PLY")
    p.add_argument("input", metavar="IN", help=PATH_HELP)
    p.add_argument("output", metavar="OUT",
                   help=f"the scene to write: {SCENE_OUTPUTS} (or a new one with --format colmap)")
    p.add_argument("--format", default="auto", choices=["auto", "bal", "bundler", "colmap", "colmap-binary", "ply"],
                   help="OUT's format; auto: from OUT (an existing folder's model, else the suffix)")
    p.add_argument("--overwrite", action="store_true", help="allow replacing an existing OUT (atomically; never IN)")
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("demo", help="the embedded default: a synthetic scene, perturbed and solved")
    p.add_argument("--cameras", type=AT_LEAST_ONE, default=60, help="cameras of the synthetic scene")
    p.add_argument("--points", type=AT_LEAST_ONE, default=6000, help="points of the synthetic scene")
    p.add_argument("--seed", type=int_in(0, MAX_SEED - 1), default=0,
                   help="the scene's seed (the perturbation uses seed + 1)")
    p.add_argument("--max-iterations", type=COUNT, default=50, help="max_num_iterations of the solve")
    p.add_argument("--threads", type=THREADS, default=2, help="threads of the solve")
    p.add_argument("--report-json", help="write the solver summary as JSON")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("warm-up",
                       help="compile every CPU kernel into numba's cache "
                            "(the set-up runs it), printing how long it took")
    p.add_argument("--verbose", type=int, default=1, choices=[0, 1], help="1: one line per solver plan compiled")
    p.set_defaults(func=cmd_warm_up)

    from sbax.bench.cli import add_bench_parser

    add_bench_parser(sub)

    from sbax.viz.cli import add_viz_parsers

    add_viz_parsers(sub)
    for command in sub.choices.values():
        command.formatter_class = HelpFormatter
    return parser


class _TerminationAsInterrupt:
    """SIGTERM and SIGHUP handled as Ctrl-C while a command runs (a batch scheduler's way to
    stop a job): KeyboardInterrupt, so that temporary files are removed and, in a solve, the
    trust-region loop ends at the top of the next iteration with the best point written
    (it defers handlers marked ``acts_as_interrupt``). The exit status is 128 + the signal."""

    acts_as_interrupt = True

    def __init__(self):
        self.received: int | None = None
        self._previous: dict[int, object] = {}

    def __call__(self, signum, frame):
        self.received = signum
        raise KeyboardInterrupt

    def __enter__(self):
        self.received = None
        if threading.current_thread() is threading.main_thread():
            for name in ("SIGTERM", "SIGHUP"):
                signum = getattr(signal, name, None)
                if signum is not None:
                    self._previous[signum] = signal.signal(signum, self)
        return self

    def __exit__(self, *exc):
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        self._previous = {}
        return False


_TERMINATION = _TerminationAsInterrupt()


def _interrupt_status(message: str = "") -> tuple[str, int]:
    """The signal that stopped the command and its exit status (128 + signal number)."""
    for name in ("SIGTERM", "SIGHUP"):
        if f"({name})" in message:
            return name, 128 + int(getattr(signal, name))
    if _TERMINATION.received is not None:
        return signal.Signals(_TERMINATION.received).name, 128 + int(_TERMINATION.received)
    return "SIGINT", 128 + int(signal.SIGINT)


def _one_line(exc: BaseException) -> str:
    text = " ".join(part.strip() for part in str(exc).splitlines() if part.strip())
    return text or type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    from sbax.memory import release_library_pages_at_torch_import
    from sbax.pipes import pipe_safe_stdio

    release_library_pages_at_torch_import()  # the CUDA libraries torch maps, which a CPU command never runs
    # OpenMP threads (numba's and torch's kernels) that sleep at a barrier instead of spinning: on a
    # machine that other work shares, spinning threads take the cores from the ones with work (an LM
    # iteration of 95k observations 0.6 s instead of 0.1 s at a load of 2); set before any OpenMP
    # runtime starts, and never over the user's own setting
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    with pipe_safe_stdio(), _TERMINATION:  # a reader that goes away (| head) never aborts the work
        logging.basicConfig(level=logging.WARNING, format="sbax: %(levelname)s: %(message)s")
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help, --version, or a usage error already printed in one line
            return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
        try:
            return int(args.func(args) or 0)
        except SbaxInputError as exc:
            print(f"sbax: error: {_one_line(exc)}", file=sys.stderr)
            return 2
        except (ValueError, FileNotFoundError) as exc:
            print(f"sbax: error: {_one_line(exc)}", file=sys.stderr)
            return 2
        except ExecutionError as exc:  # Ray workers that did not start or died, a task past --task-timeout
            print(f"sbax: error: {_one_line(exc)}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            name, status = _interrupt_status()
            print(f"sbax: interrupted ({name})", file=sys.stderr)
            return status
        except Exception as exc:  # never a traceback on the terminal; SBAX_TRACEBACK=1 shows it
            if os.environ.get("SBAX_TRACEBACK"):
                raise
            print(f"sbax: error: internal error ({type(exc).__name__}: {_one_line(exc)[:300]}); "
                  "SBAX_TRACEBACK=1 shows where", file=sys.stderr)
            return 1


if __name__ == "__main__":
    sys.exit(main())
