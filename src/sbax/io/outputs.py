"""One rule for every file a command writes, checked before the command does any work.

Each output is named by the option that gives it (``--output``, ``--report-json``, ...) and is
either a file or a folder that receives known files (a COLMAP model, a checkpoint). Paths are
resolved through symbolic links first, so a link is judged by what it points at. An output

- has a folder that exists and is writable (probed with a temporary file, so a read-only
  mount or a folder owned by someone else is found whoever runs the command);
- is not a folder where a file is expected, and never a FIFO, device or socket;
- is not an input, is not inside an input folder, and an output folder is not an input
  (``may_replace`` names the options that may replace their input, e.g. ``--output`` with
  ``--overwrite``: the input is then replaced atomically);
- writes no file that another output of the same command writes.

The files themselves are written with :func:`sbax.io._text.atomic_output`: a temporary file
beside the target, renamed over it, removed on any exit the process can catch.

>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> (d / "in.txt").write_text("0 0 0")
5
>>> check_outputs([OutputSpec("--output", str(d / "in.txt"))], [str(d / "in.txt")])  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
ValueError: --output ...in.txt is the input; choose another path
"""

from __future__ import annotations

import os
import stat
import tempfile
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class OutputSpec:
    """An output of a command: ``kind`` "file", or "folder" that receives the files ``writes``."""

    flag: str
    path: str
    kind: str = "file"
    suffixes: tuple[str, ...] = ()  # the file name must end in one of these (any when empty)
    writes: tuple[str, ...] = field(default_factory=tuple)  # folder: the names written inside it

    def target(self) -> Path:
        return Path(os.path.realpath(self.path))

    def files(self) -> list[Path]:
        """The resolved files this output writes."""
        target = self.target()
        if self.kind == "file":
            return [target]
        return [Path(os.path.realpath(target / name)) for name in self.writes]


def _kind_of(mode: int) -> str:
    for test, name in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def _inside(child: Path, parent: Path) -> bool:
    return child != parent and parent in child.parents


def _same(a: Path, b: Path) -> bool:
    if a == b:
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _writable(folder: Path) -> str | None:
    """None if a file can be created in ``folder``, else why not."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".sbax-probe.", dir=folder)
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(probe)
    return None


def _check_one(spec: OutputSpec) -> None:
    shown = f"{spec.flag} {spec.path}"
    target = spec.target()
    if spec.suffixes and Path(spec.path).suffix.lower() not in spec.suffixes:
        raise ValueError(f"{shown}: the file name must end in {' or '.join(spec.suffixes)}")
    try:
        info = os.stat(target)
    except FileNotFoundError:
        info = None
    except NotADirectoryError:
        parent = next((p for p in target.parents if p.exists()), target.parent)
        raise ValueError(f"{shown}: {parent} is not a folder") from None
    except OSError as exc:
        raise ValueError(f"{shown}: cannot use this path ({exc.strerror or exc})") from None
    if spec.kind == "file":
        if info is not None and stat.S_ISDIR(info.st_mode):
            raise ValueError(f"{shown} is a folder, expected a file name")
        if info is not None and not stat.S_ISREG(info.st_mode):
            raise ValueError(f"{shown} is {_kind_of(info.st_mode)}, not a regular file: outputs are regular files")
        folder = target.parent
    else:
        if info is not None and not stat.S_ISDIR(info.st_mode):
            raise ValueError(f"{shown} exists and is not a folder")
        for path in spec.files():
            try:
                mode = os.stat(path).st_mode
            except OSError:
                continue
            if not stat.S_ISREG(mode):
                what = "a folder" if stat.S_ISDIR(mode) else _kind_of(mode)
                raise ValueError(f"{shown}: {path} is {what}, not a regular file")
        folder = target if info is not None else target.parent
    if not folder.is_dir():
        raise ValueError(f"{shown}: the folder {folder} does not exist")
    why = _writable(folder)
    if why is not None:
        raise ValueError(f"{shown}: the folder {folder} is not writable ({why})")


def check_outputs(outputs: list[OutputSpec], inputs: list[str], *, may_replace: tuple[str, ...] = (),
                  replace_hint: dict[str, str] | None = None) -> None:
    """Raises ValueError (one line naming the option) when an output breaks the rule above.

    ``may_replace``: options allowed to name their input (replaced atomically);
    ``replace_hint``: option -> what to say when one does without leave (e.g. pass --overwrite)."""
    outputs = [o for o in outputs if o.path is not None]
    for spec in outputs:
        if not spec.path.strip():
            raise ValueError(f"{spec.flag}: empty path")
    resolved_inputs = [Path(os.path.realpath(p)) for p in inputs if p]
    for spec in outputs:
        shown = f"{spec.flag} {spec.path}"
        target = spec.target()
        for source, given in zip(resolved_inputs, [p for p in inputs if p]):
            hits_input = (any(_same(path, source) for path in spec.files())
                          or (spec.kind == "folder" and _same(target, source)))
            if hits_input:
                if spec.flag in may_replace:
                    continue
                hint = (replace_hint or {}).get(spec.flag)
                raise ValueError(f"{shown} is the input" + (f": {hint}" if hint else "; choose another path"))
            if source.is_dir() and (any(_inside(path, source) for path in spec.files()) or _inside(target, source)):
                raise ValueError(f"{shown} lies inside the input folder {given}; choose another path")
    for k, a in enumerate(outputs):
        for b in outputs[k + 1:]:
            a_all = a.files() + ([a.target()] if a.kind == "folder" else [])
            b_all = b.files() + ([b.target()] if b.kind == "folder" else [])
            if any(_same(x, y) for x in a_all for y in b_all):
                raise ValueError(f"{a.flag} {a.path} and {b.flag} {b.path} name the same file; choose different paths")
    for spec in outputs:
        _check_one(spec)


__all__ = ["OutputSpec", "check_outputs"]
