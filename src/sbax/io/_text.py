"""Shared helpers for the text readers: opening compressed files, fast token parsing and
mapping a token back to its line when something is wrong."""

from __future__ import annotations

import bz2
import functools
import gzip
import io
import os
import re
import tempfile
import warnings
from pathlib import Path

import numpy as np

from sbax.errors import SbaxInputError

_TOKEN = re.compile(rb"\S+")


def read_bytes(path: str | os.PathLike) -> bytes:
    """Reads a file, decompressing ``.bz2`` and ``.gz`` by suffix."""
    path = Path(path)
    try:
        if path.suffix == ".bz2":
            with bz2.open(path, "rb") as f:
                return f.read()
        if path.suffix == ".gz":
            with gzip.open(path, "rb") as f:
                return f.read()
        return path.read_bytes()
    except FileNotFoundError:
        raise SbaxInputError(str(path), "no such file") from None
    except IsADirectoryError:
        raise SbaxInputError(str(path), "is a directory, expected a file") from None
    except (OSError, EOFError, ValueError) as exc:  # corrupt compressed stream
        raise SbaxInputError(str(path), f"cannot read: {exc}") from None


def _fromstring(text: str) -> np.ndarray | None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            return np.fromstring(text, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            return None


def parse_numbers(data: bytes) -> np.ndarray:
    """Parses all whitespace-separated numbers at C speed.

    Parsing stops before the first token that is not a number; the caller compares the count
    with what it expects and calls :func:`line_of_token` to say where it stopped.
    """
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    if not text.strip():
        return np.empty(0)
    values = _fromstring(text)
    if values is not None:
        return values
    # Error path: parse line-aligned chunks to find the first one that fails, then its tokens.
    parts, start, chunk = [], 0, 1 << 20
    while start < len(text):
        stop = text.find("\n", min(len(text), start + chunk))
        stop = len(text) if stop < 0 else stop + 1
        piece = text[start:stop]
        values = _fromstring(piece) if piece.strip() else np.empty(0)
        if values is None:
            good = []
            for token in piece.split():
                try:
                    good.append(float(token))
                except ValueError:
                    break
            parts.append(np.array(good, dtype=np.float64))
            break
        parts.append(values)
        start = stop
    return np.concatenate(parts) if parts else np.empty(0)


def line_of_token(data: bytes, token: int) -> tuple[int, str]:
    """Returns the 1-based line of token number ``token`` (0-based) and the token itself.

    Only used on the error path; if the file has fewer tokens the last line is returned
    with an empty token.
    """
    for k, match in enumerate(_TOKEN.finditer(data)):
        if k == token:
            line = data.count(b"\n", 0, match.start()) + 1
            return line, match.group().decode("latin-1")
    return data.count(b"\n") + (0 if data.endswith(b"\n") else 1), ""


def quiet_floating(reader):
    """Runs a reader with NumPy's floating-point warnings off: a corrupt file makes casts and
    products overflow or go invalid, and the reader reports what is wrong itself (one line,
    SbaxInputError) after checking the values, so the warnings would only be noise before it."""

    @functools.wraps(reader)
    def wrapper(*args, **kwargs):
        with np.errstate(all="ignore"):
            return reader(*args, **kwargs)

    return wrapper


def atomic_write_bytes(path: str | os.PathLike, payload_writer) -> None:
    """Writes through ``payload_writer(binary_file)`` into a temporary file beside ``path``,
    then renames it over ``path``: a reader never sees a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
    try:
        with os.fdopen(fd, "wb") as raw:
            if path.suffix == ".bz2":
                with bz2.open(raw, "wb") as f:
                    payload_writer(f)
            elif path.suffix == ".gz":
                with gzip.open(raw, "wb") as f:
                    payload_writer(f)
            else:
                buffered = io.BufferedWriter(raw, buffer_size=1 << 20)
                payload_writer(buffered)
                buffered.flush()
                buffered.detach()
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def format_rows(f, fmt: str, values: np.ndarray, chunk: int = 65536) -> None:
    """Writes ``values [rows, cols]`` with the printf-style row format ``fmt`` (ending in a
    newline), in chunks so that formatting runs in C and memory stays bounded."""
    values = np.asarray(values)
    for start in range(0, values.shape[0], chunk):
        block = values[start : start + chunk]
        f.write(((fmt * block.shape[0]) % tuple(block.ravel().tolist())).encode("ascii"))
