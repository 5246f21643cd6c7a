"""What the benchmark records and where: the project's folders, JSON lines, machine and git facts.

Where things are is :mod:`sbax.bench.paths`.
"""

from __future__ import annotations

import contextlib
import glob
import json
import math
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from sbax.bench.paths import project_root


def display(cmd: list[str]) -> str:
    """A command line for people: paths inside the repository are shown relative to it."""
    out = []
    for a in cmd:
        try:
            p = Path(a)
            if p.is_absolute() and p.resolve().is_relative_to(project_root()):
                a = str(p.resolve().relative_to(project_root()))
        except (OSError, ValueError):
            pass
        out.append(a)
    return shlex.join(out)


def clean(obj):
    """JSON-safe copy: non-finite floats become the strings "nan", "inf", "-inf"."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def to_float(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def load_results(path: str | os.PathLike) -> list[dict]:
    """The records of a ``results.jsonl`` (lines that do not parse are skipped)."""
    out = []
    p = Path(path)
    if not p.is_file():
        return out
    for line in p.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def append_jsonl(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(clean(record), allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _ldd_blas(path: str | os.PathLike) -> list[str]:
    """BLAS/LAPACK libraries a binary loads (by ``ldd``), symlinks resolved."""
    if not path or not Path(path).exists() or shutil.which("ldd") is None:
        return []
    try:
        out = subprocess.run(["ldd", str(path)], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    libs = []
    for line in out.splitlines():
        m = re.match(r"\s*(\S+)\s+=>\s+(\S+)", line)
        if m and re.search(r"blas|lapack|atlas|mkl|cholmod", m.group(1), re.I):
            real = os.path.realpath(m.group(2))
            libs.append(m.group(1) if real == m.group(2) else f"{m.group(1)} -> {real}")
    return libs


def _ceres_header_version() -> str | None:
    try:
        text = Path("/usr/include/ceres/version.h").read_text()
    except OSError:
        return None
    parts = [re.search(rf"#define CERES_VERSION_{k}\s+(\d+)", text) for k in ("MAJOR", "MINOR", "REVISION")]
    return ".".join(m.group(1) for m in parts) if all(parts) else None


def machine_info(ceres_binary: str | os.PathLike | None = None) -> dict:
    """CPU, cores, memory, library versions and which BLAS each component uses."""
    info: dict = {
        "cpu_model": _cpu_model(),
        "logical_cores": os.cpu_count(),
        "cores_available": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
    }
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                info["memory_gb"] = round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    versions = {}
    for mod, dist in (("torch", "torch"), ("numpy", "numpy"), ("scipy", "scipy"), ("numba", "numba"),
                      ("sksparse", "scikit-sparse"), ("matplotlib", "matplotlib")):  # fmt: skip
        versions[dist] = _version(dist)
    try:
        import torch

        versions["torch"] = torch.__version__
    except ImportError:
        pass
    versions["ceres"] = _ceres_header_version()
    info["versions"] = versions
    blas: dict = {}
    try:
        import numpy

        dep = numpy.show_config(mode="dicts").get("Build Dependencies", {}).get("blas", {})
        blas["numpy"] = f"{dep.get('name')} {dep.get('version')}".strip()
    except Exception:  # noqa: BLE001 - older numpy: no dict mode
        blas["numpy"] = None
    try:
        import scipy

        dep = scipy.show_config(mode="dicts").get("Build Dependencies", {}).get("blas", {})
        blas["scipy"] = f"{dep.get('name')} {dep.get('version')}".strip()
    except Exception:  # noqa: BLE001
        blas["scipy"] = None
    try:
        import torch

        m = re.search(r"BLAS_INFO=(\w+)", torch.__config__.show())
        blas["torch"] = m.group(1) if m else None
    except Exception:  # noqa: BLE001
        blas["torch"] = None
    try:
        import threadpoolctl  # optional

        blas["threadpoolctl"] = [
            {k: d.get(k) for k in ("internal_api", "version", "num_threads", "filepath")} for d in threadpoolctl.threadpool_info()
        ]
    except ImportError:
        pass
    try:
        import sksparse

        so = sorted(glob.glob(os.path.join(os.path.dirname(sksparse.__file__), "cholmod*.so")))
        blas["cholmod_extension"] = _ldd_blas(so[0]) if so else []
    except ImportError:
        blas["cholmod_extension"] = None
    blas["ceres_driver"] = _ldd_blas(ceres_binary) if ceres_binary else []
    from sbax.bench.ceres import ceres_environment

    blas["ceres_driver_ld_preload"] = ceres_environment().get("LD_PRELOAD", "")
    info["blas"] = blas
    with contextlib.suppress(OSError, AttributeError):
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    info["thread_env"] = {k: os.environ.get(k) for k in (*THREAD_VARS, "NUMBA_NUM_THREADS", "OMP_WAIT_POLICY")}
    return info


def loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (OSError, AttributeError):
        return None


def git_info() -> dict:
    """The commit of the repository and whether the work tree differs from it (read-only)."""

    def git(*args):
        try:
            p = subprocess.run(["git", "--no-optional-locks", "-C", str(project_root()), *args], capture_output=True, text=True, timeout=30)
            return p.stdout.strip() if p.returncode == 0 else None
        except (OSError, subprocess.SubprocessError):
            return None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": bool(status) if status is not None else None}


THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def thread_variables(threads: int) -> dict[str, str]:
    """The variables every run of a suite gets, sbax's and Ceres's alike (both use OpenMP: numba's and
    torch's kernels, Debian's libceres): ``threads`` for the BLAS / OpenMP pools, and OpenMP threads
    that sleep at a barrier instead of spinning (``OMP_WAIT_POLICY=PASSIVE``, sbax's command line's
    default too), so that a run on a shared machine is not slowed by its own threads' spinning."""
    return {**{k: str(threads) for k in THREAD_VARS}, "OMP_WAIT_POLICY": "PASSIVE"}


@contextlib.contextmanager
def thread_env(threads: int):
    """Sets the BLAS / OpenMP thread variables of this process (and so of its children) for a while."""
    wanted = thread_variables(threads)
    saved = {k: os.environ.get(k) for k in wanted}
    os.environ.update(wanted)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def sbax_command() -> list[str]:
    """How to run this checkout's ``sbax``: the console script next to the interpreter if there is one."""
    script = Path(sys.executable).with_name("sbax")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "sbax.cli"]


def tail(text: str, n: int = 1500) -> str:
    text = (text or "").strip()
    return text[-n:]


def write_text(path: Path, text: str) -> None:
    """Writes ``text`` to ``path`` atomically (the output rule: a reader never sees half a file)."""
    from sbax.io._text import atomic_output

    with atomic_output(path) as tmp:
        Path(tmp).write_text(text)
