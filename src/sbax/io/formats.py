"""Reading and writing a scene in whichever format its path names.

``load_scene``: a directory is a COLMAP model (text when ``cameras.txt`` exists, else binary),
``.out`` is Bundler, a ``.bin`` file starting with ``v``/``V`` is a libmv problem, anything
else (``.txt``, ``.bz2``, ``.gz``, ...) is BAL. ``save_scene``: a directory (an existing one,
or a path without a suffix) is COLMAP text, or binary with ``binary=True``; ``.out`` is Bundler,
``.ply`` a point cloud, anything else BAL (SNAVELY scenes only). ``like`` names the format
instead ("bal", "bundler", "colmap", "colmap-binary", "ply"), or is a path whose format, as
``load_scene`` would detect it, is copied.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from sbax.io.bal import read_bal, write_bal
from sbax.io.bundler import read_bundler, write_bundler
from sbax.io.colmap import SUPPORTED_MODELS, read_colmap, write_colmap
from sbax.io.libmv import read_libmv
from sbax.io.ply import write_ply
from sbax.io.scene import CameraModel, Scene

FORMATS = ("bal", "bundler", "colmap", "colmap-binary", "libmv", "ply")


def detect_format(path: str | os.PathLike) -> str:
    """The format ``load_scene`` reads ``path`` as (one of ``FORMATS``)."""
    path = Path(path)
    if path.is_dir():
        return "colmap" if (path / "cameras.txt").exists() or not (path / "cameras.bin").exists() else "colmap-binary"
    if path.suffix == ".out":
        return "bundler"
    if path.suffix == ".bin" and path.is_file():  # never opens a FIFO (the reader refuses it)
        try:
            with open(path, "rb") as f:
                if f.read(1) in (b"v", b"V"):
                    return "libmv"
        except OSError:
            pass
    return "bal"


def load_scene(path: str | os.PathLike) -> Scene:
    """Reads a scene, choosing the reader from the path (see the module docstring)."""
    fmt = detect_format(path)
    if fmt in ("colmap", "colmap-binary"):
        return read_colmap(path)
    if fmt == "bundler":
        return read_bundler(path)
    if fmt == "libmv":
        return read_libmv(path)
    return read_bal(path)


def save_format(path: str | os.PathLike, like: str | os.PathLike | None = None, *, binary: bool = False) -> str:
    """The format ``save_scene(path, scene, like, binary=binary)`` writes (one of ``FORMATS``
    but libmv); ValueError when none can be written there."""
    fmt = _save_format(Path(path), like, binary)
    if fmt == "libmv":
        raise ValueError(f"{path}: writing libmv problems is not supported")
    return fmt


_STORES = {"bal": ("SNAVELY",), "bundler": ("SNAVELY",), "colmap": SUPPORTED_MODELS, "colmap-binary": SUPPORTED_MODELS}


def check_camera_model(path: str | os.PathLike, fmt: str, camera_model: CameraModel | str) -> None:
    """ValueError when the format ``fmt`` cannot hold cameras of ``camera_model``."""
    model = str(camera_model)
    stores = _STORES.get(fmt)
    if stores is not None and model not in stores:
        name = {"bal": "BAL", "bundler": "Bundler"}.get(fmt, "COLMAP")
        instead = ("save it as a COLMAP folder or .ply instead" if fmt in ("bal", "bundler")
                   else "save it as .ply instead")
        raise ValueError(f"{path}: {name} stores {', '.join(stores)} cameras, this scene has {model}; {instead}")


def check_storable(path: str | os.PathLike, fmt: str, scene: Scene) -> None:
    """ValueError when the format ``fmt`` cannot hold ``scene`` (its camera model, or numbers
    that are not finite: every reader refuses those)."""
    check_camera_model(path, fmt, scene.camera_model)
    for name in ("rotations", "translations", "intrinsics", "points", "observations"):
        values = getattr(scene, name)
        if values.size and not np.all(np.isfinite(values)):
            raise ValueError(f"{path}: the scene's {name} are not all finite; not writing a file no reader accepts")


def _save_format(path: Path, like: str | os.PathLike | None, binary: bool) -> str:
    if like is not None:
        if isinstance(like, str) and like in FORMATS:
            return like
        if not Path(like).exists():
            raise ValueError(f"like={like!r} is neither a format ({', '.join(FORMATS)}) nor an existing path")
        return detect_format(like)
    if path.is_dir() or path.suffix == "":
        return "colmap-binary" if binary else "colmap"
    if path.suffix == ".out":
        return "bundler"
    if path.suffix == ".ply":
        return "ply"
    if path.suffix == ".bin":
        raise ValueError(f"{path}: writing libmv problems is not supported")
    return "bal"


def save_scene(path: str | os.PathLike, scene: Scene, like: str | os.PathLike | None = None, *,
               binary: bool = False) -> None:
    """Writes ``scene`` in the format named by ``path`` (or by ``like``); see the module docstring."""
    path = Path(path)
    fmt = save_format(path, like, binary=binary)
    check_storable(path, fmt, scene)
    if fmt in ("colmap", "colmap-binary"):
        write_colmap(path, scene, binary=fmt == "colmap-binary" or binary)
    elif fmt == "bundler":
        write_bundler(path, scene)
    elif fmt == "ply":
        write_ply(path, scene)
    elif fmt == "libmv":
        raise ValueError(f"{path}: writing libmv problems is not supported")
    else:
        if scene.camera_model != CameraModel.SNAVELY:
            raise ValueError(f"{path}: BAL stores SNAVELY cameras, this scene has {scene.camera_model}; "
                             "save it as a COLMAP folder or .ply instead")
        write_bal(path, scene)


__all__ = ["FORMATS", "check_camera_model", "check_storable", "detect_format", "load_scene", "save_format",
           "save_scene"]
